"""A trained PoseNet as a function from tactile images to paper pose 6-vectors.

:class:`PosePredictor` loads a model folder written by :func:`~pbts_drake.posenet.train.train`
(``model.pt`` + ``meta.json``) through :func:`~pbts_drake.posenet.model_folder.load_model`: the
weights are read with ``torch.load(weights_only=True)``, so a model file cannot run code when
loaded, and anything but a valid meta.json and weights that fit its network is refused with
``ValueError``.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch

from pbts_drake.posenet import COMPONENTS, as_mirror_average
from pbts_drake.posenet.augment import mirror_group
from pbts_drake.posenet.binary_input import BinaryInputPoseNet, is_binary, window_codes
from pbts_drake.posenet.model import PRECISIONS, resolve_device
from pbts_drake.posenet.model_folder import load_model


def mirror_subset(feature: str, mirror_average: "bool | str") -> list[tuple[tuple[int, ...], np.ndarray]]:
    """The mirrors (image dims reversed, signs) an estimate averages over, identity first:
    ``False`` the identity alone; ``"pair"`` it and the mirror through all the feature's mirrors at
    once (for a surface its 180 degree rotation); ``True`` every composition of its mirrors."""
    group = mirror_group(feature)
    if mirror_average is True:
        return group
    if mirror_average == "pair":
        every = max(group, key=lambda mirror: len(mirror[0]))  # the composition of all the mirrors
        return group[:1] + [every] if len(group) > 1 else group
    return group[:1]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b if isinstance(a, bool) and isinstance(b, bool) else False
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return set(a) == set(b) and all(_same(a[k], b[k]) for k in a)
    return a == b


def sensor_mismatches(expected: Mapping, actual: Mapping, prefix: str = "") -> list[str]:
    """Keys of ``actual`` whose values differ from (or are missing in) ``expected``."""
    out = []
    for key, value in actual.items():
        name = f"{prefix}{key}"
        if key not in expected:
            out.append(f"sensor.{name} = {value!r} (the model's training data did not record it)")
        elif isinstance(value, Mapping) and isinstance(expected[key], Mapping):
            out += sensor_mismatches(expected[key], value, name + ".")
        elif not _same(expected[key], value):
            out.append(f"sensor.{name} = {value!r}, the model was trained with {expected[key]!r}")
    return out


class PosePredictor:
    """Loads a trained PoseNet folder and predicts paper 6-vectors from tactile images.

    ``mirror_average`` (test-time mirroring, the estimate averaged over the image and mirrors of
    it, signs undone): ``False`` one image; ``"pair"`` the image and its mirror through all the
    feature's mirrors (a surface: its 180 degree rotation; an edge: its one mirror); ``True`` every
    composition of the mirrors (a surface: four images). The default, None, is ``"pair"`` for a
    network trained with mirror augmentation, else ``False`` (the accuracy of each:
    docs/posenet.md).

    ``precision``: ``"float32"`` (default: the same numbers on any CPU) or ``"bfloat16"`` (the
    conv layers autocast, whatever precision the network was trained in; faster only where the
    hardware computes bfloat16 natively).

    Binary images (0/255, as the tactile image pipeline makes them) may skip the first
    convolution, looked up in a table instead (:mod:`~pbts_drake.posenet.binary_input`, the same
    outputs to float rounding). Which is faster depends on the CPU, so a float32 predictor on a
    CPU times both on an estimate of a blank tactile image when it loads, and keeps the faster
    (``first_layer``: ``"table"`` or ``"convolution"``); ``first_layer=`` fixes the choice.

    Attributes: ``feature``, ``components`` (the predicted ones), ``label_ranges``,
    ``image_size``, ``sensor`` (the sensor parameters of the training data), ``meta`` (the whole
    meta.json), ``config`` (:class:`~pbts_drake.posenet.model.PoseNetConfig`), ``model`` (the torch module, eval mode),
    ``precision`` (the one predictions run in), ``first_layer``.
    """

    def __init__(self, model_dir: str | Path, device: str = "cpu", batch_size: int = 256,
                 mirror_average: bool | str | None = None, precision: str = "float32",
                 first_layer: Optional[str] = None):
        self.model_dir = Path(model_dir)
        loaded = load_model(self.model_dir)
        meta = loaded.meta
        self.meta = meta
        self.feature: str = meta["feature"]
        self.components = tuple(meta["components"])
        self.label_ranges = {c: (lo, hi) for c, (lo, hi) in meta["label_ranges"].items()}
        self.image_size: int = meta["image_size"]
        self.sensor: dict = dict(meta.get("sensor") or {})
        self.scaler = loaded.scaler
        self.device = resolve_device(device)
        self.config = loaded.config.replace(device=str(self.device) if device != "auto" else "auto")
        self.batch_size = int(batch_size)
        self.model = loaded.network
        self.model.to(self.device).eval()
        # Test-time mirroring: by default a pair where the network was trained with mirror augmentation.
        mirror_average = as_mirror_average(mirror_average)
        if mirror_average is None:
            mirror_average = "pair" if self.config.mirror_augmentation else False
        self.mirror_average: bool | str = mirror_average
        self._group = mirror_subset(self.feature, mirror_average)
        self._signs = np.array([signs for _, signs in self._group])
        if precision not in PRECISIONS:
            raise ValueError(f"PosePredictor: precision must be one of {list(PRECISIONS)}, got {precision!r}")
        self.precision = precision
        self.model.config = self.model.config.replace(precision=precision)  # what forward() computes in
        if first_layer not in (None, "table", "convolution"):
            raise ValueError(f"PosePredictor: first_layer must be 'table' or 'convolution', got {first_layer!r}")
        self._table = None
        self.first_layer = "convolution"
        if (first_layer != "convolution" and self.device.type == "cpu" and precision == "float32"
                and self.model.first_layer_is_tabulable and self.image_size % 2 == 0):
            self._table = BinaryInputPoseNet.FromPoseNet(self.model)
            self._code_axes = [tuple(d - 1 for d in dims) for dims, _ in self._group]  # dims of (N, H, W)
            self.first_layer = first_layer or self._faster_first_layer()
            if self.first_layer == "convolution":
                self._table = None

    def _faster_first_layer(self, repeats: int = 15) -> str:
        """Times estimates of a blank (masked) tactile image by table and by convolution,
        alternately, and names the faster by its median."""
        image = self.probe_image()[None]
        times = {"table": [], "convolution": []}
        table = self._table
        for k in range(repeats + 2):
            for name in times:
                self._table = table if name == "table" else None
                start = time.perf_counter()
                self.predict(image)
                if k >= 2:  # after a warm-up
                    times[name].append(time.perf_counter() - start)
        self._table = table
        return min(times, key=lambda name: statistics.median(times[name]))

    def probe_image(self) -> np.ndarray:
        """A seeded random binary (H, W) image inside the training data's circular mask: what a
        timing of this model's estimates reads."""
        from pbts_drake.tactip.config import ImageProcessingConfig
        from pbts_drake.tactip.image_processing import circular_mask

        fraction = (self.sensor.get("image_processing") or {}).get(
            "mask_radius_fraction", ImageProcessingConfig().mask_radius_fraction)
        rng = np.random.default_rng(0)
        image = ((rng.random((self.image_size, self.image_size)) > 0.7) * 255).astype(np.uint8)
        return image & circular_mask(self.image_size, fraction)

    def _inputs(self, chunk: np.ndarray) -> tuple[torch.Tensor, bool]:
        """The network's input for ``chunk`` (N, H, W) uint8 and its mirrors (stacked in the order
        of the mirror group), and whether it is the looked-up first layer: so where the table is
        kept, the images are binary and the table is exact for them; else the images."""
        if self._table is not None and is_binary(chunk):
            codes = window_codes(chunk)
            if self._table.accepts(codes):
                return self._table.first_layer(codes, self._code_axes), True
        x = torch.from_numpy(np.ascontiguousarray(chunk)).unsqueeze(1)
        return torch.cat([x.flip(dims) if dims else x for dims, _ in self._group]), False

    @property
    def predicted_mask(self) -> np.ndarray:
        """Boolean (6,) mask of the predicted components."""
        return np.array([c in self.components for c in COMPONENTS])

    def check_compatible(self, feature: str, image_size: int, sensor_params: Mapping[str, Any] | None = None) -> None:
        """Raises ValueError naming what differs between this model and the given use.

        ``sensor_params`` is compared key by key (nested dicts recursively, numbers to 1e-9
        relative) against the sensor parameters recorded with the model's training data; keys the
        caller does not pass are not checked.
        """
        problems = []
        if feature != self.feature:
            problems.append(f"feature {feature!r}, the model predicts a {self.feature!r}")
        if image_size != self.image_size:
            problems.append(f"image size {image_size}, the model takes {self.image_size}x{self.image_size}")
        if sensor_params:
            problems += sensor_mismatches(self.sensor, sensor_params)
        if problems:
            raise ValueError(f"PoseNet {self.model_dir} is not compatible: " + "; ".join(problems))

    def _as_batch(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.dtype != np.uint8:
            raise ValueError(f"PosePredictor.predict: expected uint8 processed tactile images, got {images.dtype}")
        if images.ndim == 2:
            images = images[None]
        elif images.ndim == 4 and images.shape[1] == 1:
            images = images[:, 0]
        if images.ndim != 3 or images.shape[1:] != (self.image_size, self.image_size):
            raise ValueError(f"PosePredictor.predict: expected (N, {self.image_size}, {self.image_size}) or "
                             f"({self.image_size}, {self.image_size}) images, got {images.shape}")
        return images

    @torch.inference_mode()
    def predict(self, images: np.ndarray) -> np.ndarray:
        """uint8 images (N, H, W) or (H, W) -> (N, 6) paper 6-vectors (mm, deg), float64.

        The components the model does not predict are 0. With ``mirror_average`` the prediction is
        the mean over the image and its mirrors (the set-up's symmetries, signs undone).
        """
        images = self._as_batch(images)
        if len(images) == 0:
            return np.zeros((0, 6))
        step = max(1, self.batch_size // len(self._group))
        if len(images) <= step:  # one chunk (as an estimate in the servo loop)
            return self._predict_chunk(images)
        return np.concatenate([self._predict_chunk(images[i:i + step]) for i in range(0, len(images), step)])

    def _predict_chunk(self, chunk: np.ndarray) -> np.ndarray:
        inputs, looked_up = self._inputs(chunk)
        network = self._table if looked_up else self.model
        scaled = network(inputs.to(self.device)).float().cpu().numpy()
        each = self.scaler.unscale(scaled).reshape(len(self._group), -1, 6) * self._signs[:, None, :]
        return each.mean(axis=0)

    def predict_one(self, image: np.ndarray) -> np.ndarray:
        """One uint8 (H, W) image -> its (6,) pose 6-vector (mm, deg)."""
        return self.predict(image)[0]

    def __repr__(self) -> str:
        return (f"PosePredictor({str(self.model_dir)!r}, feature={self.feature!r}, "
                f"components={list(self.components)}, device={str(self.device)!r})")
