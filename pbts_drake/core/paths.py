"""Where the shipped models live, in a source checkout and in an installed package alike.

The top-level ``sdf/`` and ``models/`` folders are installed as the sub-packages
``pbts_drake.sdf`` and ``pbts_drake.models`` (see pyproject.toml).

A model file is named by a plain path or a URI: ``package://PACKAGE/...`` (resolved with a Drake
``PackageMap``; ``pbts_drake`` is :func:`sdf_dir`) or ``file:///ABSOLUTE/PATH``. A trained network's
folder (:func:`ResolveNetworkFolder`) is a path, a shipped network's name (``edge``) or
``package://pbts_drake/models/NAME``. Drake is imported only where a package map is needed, so the
command line can check paths before it loads it.
"""

from __future__ import annotations

import functools
import os
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING, Union
from urllib.parse import urlsplit

if TYPE_CHECKING:
    from pydrake.multibody.parsing import PackageMap, Parser
    from pydrake.multibody.tree import ModelInstanceIndex

PACKAGE_SCHEME = "package://"
FILE_SCHEME = "file://"
#: Packages of Drake's default package map that Drake downloads on first use: refused, so that
#: checking or loading a model never reaches the internet.
REMOTE_PACKAGES = frozenset({"drake_models"})


def sdf_dir() -> Path:
    """The folder holding ``package.xml`` of the ``pbts_drake`` model package."""
    return Path(str(files("pbts_drake.sdf")))


def models_dir() -> Path:
    """The folder of shipped trained networks."""
    return Path(str(files("pbts_drake.models")))


def add_package(package_map: "PackageMap") -> None:
    """Registers ``package://pbts_drake/...`` with a parser's package map (idempotent)."""
    if not package_map.Contains("pbts_drake"):
        package_map.Add("pbts_drake", str(sdf_dir()))


def scenarios_file() -> Path:
    """The shipped file of the paper's named scenarios."""
    return Path(str(files("pbts_drake.scenarios") / "paper.yaml"))


#: The URI prefix of the shipped networks (``models/``), beside the ``pbts_drake`` model package.
SHIPPED_NETWORKS_URI = "package://pbts_drake/models/"


def shipped_networks() -> list[str]:
    """The names of the shipped trained networks (the folders of :func:`models_dir` with a meta.json)."""
    return sorted(p.name for p in models_dir().iterdir() if (p / "meta.json").is_file())


def ResolveNetworkFolder(name: Union[str, Path], base: Union[str, Path, None] = None) -> Path:
    """The folder of a trained network named by ``name``: ``package://pbts_drake/models/NAME`` or a
    shipped network's bare name (``edge``; a folder of that name in ``base`` comes first), else a
    path, relative to ``base`` (default: the current folder). Raises ValueError naming ``name``
    and what exists when it names no folder."""
    text = str(name).strip()
    if not text:
        raise ValueError("a network folder is a path or a shipped network's name, got ''")
    if text.startswith(SHIPPED_NETWORKS_URI):
        inside = text[len(SHIPPED_NETWORKS_URI):].strip("/")
        path = models_dir() / inside
        if not inside or "/" in inside or inside in (".", "..") or not path.is_dir():
            raise ValueError(f"{text!r} names no shipped network; they are {shipped_networks()}")
        return path
    if "://" in text:
        raise ValueError(f"{text!r}: a network folder is a path, a shipped network's name ({', '.join(shipped_networks())}) "
                         f"or {SHIPPED_NETWORKS_URI}NAME")
    path = Path(text).expanduser()
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    if path.is_dir():
        return path
    if "/" not in text and (models_dir() / text).is_dir():
        return models_dir() / text
    raise ValueError(f"no network folder {text!r}: {path.absolute()} does not exist or is not a folder; give a "
                     f"trained model's folder or a shipped network's name ({', '.join(shipped_networks())})")


@functools.cache
def _default_package_map() -> "PackageMap":
    from pydrake.multibody.parsing import PackageMap

    package_map = PackageMap()
    add_package(package_map)
    return package_map


def resolve_model_file(file: str, package_map: "PackageMap | None" = None) -> Path:
    """The file that a model path or URI names (it need not exist).

    A ``package://`` URI must name a package of ``package_map`` (default: Drake's packages and
    ``pbts_drake``) other than a remote one (``REMOTE_PACKAGES``: Drake would download it) and
    resolve, symbolic links followed, inside that package's folder, so that ``..`` cannot reach
    files outside it. Raises ValueError naming ``file`` otherwise.
    """
    if not isinstance(file, str) or not file:
        raise ValueError(f"a model file is a path or a package:// URI, got {file!r}")
    if file.startswith(PACKAGE_SCHEME):
        package, _, inside = file[len(PACKAGE_SCHEME):].partition("/")
        if package in REMOTE_PACKAGES:
            raise ValueError(f"{file!r} names Drake's remote package {package!r}, which Drake would download from "
                             "the internet; copy the model into a folder of yours and name it by its path")
        package_map = _default_package_map() if package_map is None else package_map
        if not package or not package_map.Contains(package):
            raise ValueError(f"{file!r} names the package {package!r}, which is not one of "
                             f"{sorted(package_map.GetPackageNames())}")
        try:
            root = os.path.realpath(package_map.GetPath(package))
        except RuntimeError as e:
            raise ValueError(f"cannot find the package of {file!r}: {e}") from None
        path = os.path.realpath(os.path.join(root, inside))
        if os.path.commonpath([root, path]) != root:
            raise ValueError(f"{file!r} resolves to {path}, outside the package {package!r} ({root})")
        return Path(path)
    if file.startswith(FILE_SCHEME):
        parts = urlsplit(file)
        if parts.netloc not in ("", "localhost") or not parts.path.startswith("/"):
            raise ValueError(f"{file!r}: a file:// URI needs an absolute path (file:///...)")
        return Path(parts.path)
    if "://" in file:
        raise ValueError(f"{file!r}: a model URI is package://PACKAGE/PATH or file:///PATH")
    return Path(file)


def AddModelsFrom(parser: "Parser", file: str, what: str) -> "list[ModelInstanceIndex]":
    """Loads the models of an SDF file or URI; a failure names ``what`` and the file.

    The file is resolved with the parser's package map by :func:`resolve_model_file` before
    Drake reads it, so a ``package://`` URI that leaves its package is refused; then it and the
    files it names are checked by ``object_files.CheckModelFile`` (an object's, ``what`` starting
    with ``object``, with the object rules too), raising ``ObjectFileError`` before Drake reads it.
    """
    from pbts_drake.core.object_files import CheckModelFile, ObjectFileError

    add_package(parser.package_map())
    try:
        path = resolve_model_file(file, parser.package_map())
    except ValueError as e:
        raise ValueError(f"cannot load the {what} model: {e}") from None
    if not path.is_file():
        raise ValueError(f"cannot load the {what} model {file!r}: no such file {path}")
    try:
        CheckModelFile(file, parser.package_map(), is_object=what.startswith("object"))
    except ObjectFileError as e:
        raise ObjectFileError(f"cannot load the {what} model {file!r}: {e}") from None
    try:
        if "://" in file:
            return parser.AddModels(url=file)
        return parser.AddModels(file_name=file)
    except RuntimeError as e:
        raise ValueError(f"cannot load the {what} model {file!r}: {e}") from None
