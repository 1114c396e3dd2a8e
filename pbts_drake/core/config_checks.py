"""Checks that the typed configs (station, servo) share, and the YAML reading they rely on.

Every config type's ``validate`` refuses a bad field with a ValueError naming it: ``check_typed``
first walks a config's whole tree (dataclass fields, the ``__fields__`` of Drake's config structs,
lists, dicts) and refuses any value not of its declared type and any non-finite number; each
type's own ``validate`` then checks its ranges and choices with ``require`` and ``positive``, and
``within`` puts the field's dotted path in front of the message.
"""

import dataclasses
import functools
import ipaddress
import math
import types
import typing
from contextlib import contextmanager
from numbers import Integral, Real
from typing import Union
from urllib.parse import parse_qsl, urlsplit

import yaml

from pbts_drake.core.object_files import CheckModelFile
from pbts_drake.core.pose import as_pose6

LCM_URL_FORMS = "udpm://GROUP:PORT[?ttl=N] (GROUP an IPv4 multicast address) or memq://"
_UDPM_OPTIONS = {"ttl": 255, "recv_buf_size": 2**31 - 1}  # the options LCM's udpm provider reads, and their maxima


@contextmanager
def within(prefix: str):
    """Puts ``prefix`` (the path of the field being checked) in front of a ValueError raised inside."""
    try:
        yield
    except ValueError as e:
        raise ValueError(f"{prefix}{e}") from None


def require(ok: bool, name: str, requirement: str, value) -> None:
    """Raises ValueError ``"<name> must be <requirement>, got <value>"`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {requirement}, got {value!r}")


def positive(config, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        require(value > 0, name, "a finite positive number", value)  # (finite: checked by check_typed)


def check_pose(name: str, pose) -> None:
    with within(f"{name}: "):
        as_pose6(pose)


def check_model_file(file: str, is_object: bool = True) -> None:
    """Refuses a model path or URI that names no file, or a broken one (object_files.CheckModelFile)."""
    try:
        CheckModelFile(file, is_object=is_object)
    except ValueError as e:
        raise ValueError(f"cannot load {file!r}: {e}") from None


@functools.cache
def _field_types(cls) -> list[tuple[str, object]]:
    """(name, declared type) of the fields of a dataclass or of a Drake config struct."""
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls)
        return [(f.name, hints[f.name]) for f in dataclasses.fields(cls)]
    return [(f.name, f.type) for f in cls.__fields__]


def FieldTypesChanged() -> None:
    """Forgets the field types read so far: a registered type has joined a config's union."""
    _field_types.cache_clear()


def _is_a(value, hint) -> bool:
    """Whether ``value`` has the (non-union) type ``hint``; bools are not numbers here."""
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, Real) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, Integral) and not isinstance(value, bool)
    origin = typing.get_origin(hint)
    return isinstance(value, origin if origin is not None else hint)


def _describe(hint) -> str:
    if typing.get_origin(hint) in (Union, types.UnionType):
        return " or ".join(_describe(arg) for arg in typing.get_args(hint))
    names = {type(None): "null", float: "a number", int: "an integer", bool: "true or false", str: "a string",
             list: "a list", dict: "a mapping"}
    hint = typing.get_origin(hint) or hint
    return names.get(hint, f"!{getattr(hint, '__name__', hint)}")


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def check_typed(value, hint, path: str = "") -> None:
    """Refuses, naming its dotted path, the first value under ``value`` that is not of its declared
    type, and any non-finite number: the generic check run before each type's own ``validate``."""
    if typing.get_origin(hint) in (Union, types.UnionType):
        for arg in typing.get_args(hint):
            if _is_a(value, arg):
                return check_typed(value, arg, path)
        raise ValueError(f"{path} must be {_describe(hint)}, got {value!r}")
    if not _is_a(value, hint):
        raise ValueError(f"{path or 'the scenario'} must be {_describe(hint)}, got {value!r}")
    if hint is float and not math.isfinite(value):
        raise ValueError(f"{path} must be finite, got {value!r}")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        for i, item in enumerate(value):
            check_typed(item, args[0], f"{path}[{i}]")
    elif origin is dict:
        for key, item in value.items():
            check_typed(key, args[0], f"{path} key {key!r}")
            check_typed(item, args[1], f"{path}[{key!r}]")
    elif dataclasses.is_dataclass(hint) or hasattr(hint, "__fields__"):
        for name, field_hint in _field_types(hint):
            check_typed(getattr(value, name), field_hint, _join(path, name))


def check_lcm_url(url: str) -> str:
    """Returns ``url`` if DrakeLcm can open it (``LCM_URL_FORMS``); raises ValueError naming it otherwise."""
    scheme, separator, rest = url.partition("://")
    if not separator:
        raise ValueError(f"{url!r} is not an LCM URL; expected {LCM_URL_FORMS}")
    if scheme == "memq":
        require(rest == "", "a memq:// URL", "just 'memq://' (it takes no address)", url)
        return url
    if scheme != "udpm":
        raise ValueError(f"{url!r}: DrakeLcm has no {scheme!r} transport; expected {LCM_URL_FORMS}")
    parts = urlsplit(url)
    try:
        group = ipaddress.IPv4Address(parts.hostname or "")
    except ValueError:
        group = None
    if group is None or not group.is_multicast or parts.username is not None:
        raise ValueError(f"{url!r}: {parts.hostname!r} is not an IPv4 multicast group (224.0.0.0/4); "
                         f"expected {LCM_URL_FORMS}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not port or parts.path or parts.fragment:
        raise ValueError(f"{url!r}: expected {LCM_URL_FORMS}, with a PORT in [1, 65535] and nothing after it "
                         "but options")
    for option, value in parse_qsl(parts.query, keep_blank_values=True):
        if option not in _UDPM_OPTIONS:
            raise ValueError(f"{url!r}: unknown udpm option {option!r} (LCM reads {sorted(_UDPM_OPTIONS)})")
        if not (value.isdigit() and int(value) <= _UDPM_OPTIONS[option]):
            raise ValueError(f"{url!r}: {option} must be an integer in [0, {_UDPM_OPTIONS[option]}], got {value!r}")
    return url


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses a mapping giving a key twice, and takes any ``!Tag``."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
            continue  # "<<: *anchor" merges a mapping, whose keys its own entries may override
        key = key_node.value
        if key in seen:
            raise ValueError(f"line {key_node.start_mark.line + 1}: the key {key!r} is given twice (one would "
                             "silently replace the other)")
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


def _tagged(loader: yaml.SafeLoader, suffix: str, node: yaml.Node):
    if isinstance(node, yaml.MappingNode):
        return _unique_mapping(loader, node)
    return loader.construct_sequence(node) if isinstance(node, yaml.SequenceNode) else loader.construct_scalar(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)
_UniqueKeyLoader.add_multi_constructor("!", _tagged)


def RefuseDuplicateKeys(text: str) -> None:
    """Raises ValueError naming the line of a key that a YAML mapping gives twice: Drake's reader
    keeps the last, so a typo'd copy would change a scenario unseen."""
    yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: it constructs plain data only
