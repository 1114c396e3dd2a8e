"""A trained PoseNet folder, read safely: ``model.pt`` (the weights) and ``meta.json`` (the rest).

:func:`~pbts_drake.posenet.train.train` writes the folder; the predictor and fine-tuning read it
through :func:`load_model`. The weights are read with ``torch.load(weights_only=True)``, so a model
file cannot run code when loaded. :func:`check_model_meta` is the one check of a model's
meta.json. Anything else than a meta.json that describes a network and a state dict of finite
tensors that fits that network exactly is refused with a ValueError naming the file and the
field or tensor at fault.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from pbts_drake.posenet import META_FILE, MODEL_FILE  # noqa: F401  (re-exported)
from pbts_drake.posenet.dataset import REQUIRED_META_KEYS, LabelScaler, check_meta, read_json_object
from pbts_drake.posenet.model import PoseNet, PoseNetConfig

#: Version of the model folder format (meta.json "format").
MODEL_FORMAT = 1
#: The keys a model's meta.json must have.
MODEL_META_KEYS: tuple[str, ...] = REQUIRED_META_KEYS + ("config",)
#: How errors about a model's meta.json start.
_WHAT = "PoseNet model"


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A model folder read by :func:`load_model`: its meta.json, training config, label scaler,
    the network with the weights loaded (CPU, train mode as constructed) and the weights."""

    path: Path
    meta: dict
    config: PoseNetConfig
    scaler: LabelScaler
    network: PoseNet
    state: dict[str, torch.Tensor]


def check_model_meta(meta: dict, path: Path) -> tuple[dict, PoseNetConfig, LabelScaler]:
    """Checks a model's meta.json (parsed from ``path``) and returns it, its config and its scaler.

    The fields a dataset's meta.json shares (:func:`~pbts_drake.posenet.dataset.check_meta`), then
    ``format``, the training ``config`` (:meth:`PoseNetConfig.validate`), a label range of some
    width for each predicted component, and an ``image_size`` the network's pooling leaves
    something of. Each ValueError names ``path`` and the field."""
    meta = check_meta(meta, path, _WHAT, MODEL_META_KEYS)
    where = f"{_WHAT}: {path}"
    if "format" in meta and meta["format"] != MODEL_FORMAT:
        raise ValueError(f"{where}: format {meta['format']!r} is not {MODEL_FORMAT}, the one this version reads")
    if not isinstance(meta["config"], dict):
        raise ValueError(f"{where}: config must be an object, got {meta['config']!r}")
    try:
        config = PoseNetConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: config: {e}") from e
    for c in meta["components"]:
        lo, hi = meta["label_ranges"][c]
        if not hi > lo:
            raise ValueError(f"{where}: label_ranges[{c!r}] = {[lo, hi]} is empty, but the model predicts {c}")
    size = meta["image_size"]
    try:
        config.feature_side(size)
    except ValueError as e:
        raise ValueError(f"{where}: image_size {size} does not fit the config: {e}") from None
    return meta, config, LabelScaler(meta["components"], meta["label_ranges"])


def _load_failure(error: Exception) -> str:
    """torch.load's reason for refusing a file, without its advice to retry with
    ``weights_only=False`` (which would let the file run code)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    reasons = [line for line in lines if not any(word in line for word in ("weights_only", "Weights only", "torch.load"))]
    if not reasons:
        return "empty or truncated" if isinstance(error, EOFError) else type(error).__name__
    return reasons[0].split(". ")[0].rstrip(".")


def load_state_dict(path: str | Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Reads a state dict of tensors with ``weights_only=True``; ValueError naming ``path`` on anything else."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"missing model weights file {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. notes on a pickle protocol: the refusal below says enough
            state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # UnpicklingError for objects, RuntimeError for broken archives, EOFError, ...
        raise ValueError(f"{path} is not a PoseNet weights file ({_load_failure(e)})") from e
    if not isinstance(state, dict) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ValueError(f"{path} is not a PoseNet weights file (it holds a {type(state).__name__}, "
                         "not a dict of named tensors)")
    return state


def fitted_network(config: PoseNetConfig, n_outputs: int, image_size: int, state: dict[str, torch.Tensor],
                   weights: Path, meta_path: Path) -> PoseNet:
    """The network of ``config`` with ``state`` loaded; ValueError unless ``state`` holds exactly
    its tensors, of its shapes, floating point and finite. The shapes are compared on torch's meta
    device first, so that a meta.json cannot make a network larger than its weights."""
    with torch.device("meta"):
        expected = PoseNet(config, n_outputs, image_size).state_dict()
    problems = [f"{k} is missing" for k in expected if k not in state]
    problems += [f"{k} is not the network's" for k in state if k not in expected]
    problems += [f"{k} is {tuple(state[k].shape)}, the network's {tuple(v.shape)}"
                 for k, v in expected.items() if k in state and state[k].shape != v.shape]
    problems += [f"{k} is {v.dtype}, not floating point" for k, v in state.items() if not v.is_floating_point()]
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise ValueError(f"model weights {weights} do not fit the network of {meta_path}: "
                         + "; ".join(problems[:3]) + more)
    bad = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"model weights {weights} hold non-finite values (in {bad[0]})")
    network = PoseNet(config, n_outputs, image_size)
    network.load_state_dict(state, strict=True)
    return network


def load_model(model_dir: str | Path) -> LoadedModel:
    """Reads a model folder (see the module docstring); ValueError naming the file and what is wrong."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ValueError(f"model folder {model_dir} " + ("is not a folder" if model_dir.exists() else "does not exist"))
    meta_path = model_dir / META_FILE
    meta, config, scaler = check_model_meta(read_json_object(meta_path, _WHAT), meta_path)
    weights = model_dir / MODEL_FILE
    state = load_state_dict(weights)
    network = fitted_network(config, scaler.n_outputs, meta["image_size"], state, weights, meta_path)
    return LoadedModel(model_dir, meta, config, scaler, network, state)
