"""Tactile datasets on disk, label scaling and train/validation splits.

A dataset is a folder written by ``pbts collect``::

    DIR/meta.json         {"feature": "surface" | "edge", "components": ["z", "alpha", "beta"],
                           "label_ranges": {"x": [lo, hi], ..., "gamma": [lo, hi]},  (mm, deg; all 6)
                           "image_size": 128, "sensor": {...}, "seed": int, "version": str, ...}
    DIR/labels.csv        index,image,x_mm,y_mm,z_mm,alpha_deg,beta_deg,gamma_deg,
                          dx_mm,dy_mm,dz_mm,dalpha_deg,dbeta_deg,dgamma_deg
                          [,shear_x_mm,shear_y_mm,twist_deg]
    DIR/images/000000.png 128x128 uint8 processed tactile images (0/255), one per row

Each row holds the labelled pose ``F_P_S`` (the paper's 6-vector), then the unlabelled random
displacement applied before the image was taken (never a pose target), and, where the sensor is
simulated, the skin's shear and twist at capture (the optional auxiliary targets, see
:meth:`TactileDataset.skin_targets`).
The ``image`` column is the image's path relative to ``DIR`` (``images/{index:06d}.png``).

:func:`load_dataset` reads everything once (images with OpenCV into one uint8 tensor) and
validates it: a missing file, a count mismatch or an unreadable PNG raises ``ValueError`` naming
the file.
"""

from __future__ import annotations

import csv
import json
import math
import numbers
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from pbts_drake.posenet import COLUMN_NAMES, COMPONENTS, MEASURED_COLUMNS, PREDICTED_COMPONENTS, SKIN_COLUMNS

#: The pose columns of labels.csv, in order.
POSE_COLUMNS: tuple[str, ...] = tuple(COLUMN_NAMES[c] for c in COMPONENTS)
#: The displacement columns of labels.csv, in order.
DISPLACEMENT_COLUMNS: tuple[str, ...] = tuple("d" + COLUMN_NAMES[c] for c in COMPONENTS)
#: The exact header of labels.csv.
LABELS_HEADER: tuple[str, ...] = ("index", "image") + POSE_COLUMNS + DISPLACEMENT_COLUMNS
#: The sensor parameters (meta.json "sensor") that bound the skin's shear and twist.
_FRICTION_LIMITS = ("shear_limit_per_depth", "torsion_limit_deg_per_depth")
#: The auxiliary outputs a PoseNet may learn beside the pose (``PoseNetConfig.skin_aux_weight``):
#: the skin's shear along S's x and y and its twist about z, each with the pose component whose
#: sign a mirror of the sensor gives it (see :mod:`~pbts_drake.posenet.augment`).
SKIN_OUTPUTS: dict[str, str] = {"shear_x": "x", "shear_y": "y", "twist": "gamma"}
#: The keys meta.json must have.
REQUIRED_META_KEYS: tuple[str, ...] = ("feature", "components", "label_ranges", "image_size")
#: How far (mm or deg) a label may lie outside its dataset's label range: a label is the arm's
#: measured pose, which a real arm puts within its repeatability (about 0.1 mm) of the drawn one.
LABEL_RANGE_TOLERANCE = 0.5


def image_filename(index: int) -> str:
    """The image path of sample ``index`` relative to the dataset folder."""
    return f"images/{index:06d}.png"


def check_components(components: Sequence[str], where: str) -> tuple[str, ...]:
    """Validates a list of predicted component names (a non-empty subset of the six, in order)."""
    components = tuple(components)
    unknown = [c for c in components if c not in COMPONENTS]
    if unknown or not components:
        raise ValueError(f"{where}: components must be a non-empty subset of {list(COMPONENTS)}, "
                         f"got {list(components)}")
    if len(set(components)) != len(components):
        raise ValueError(f"{where}: repeated components in {list(components)}")
    return tuple(c for c in COMPONENTS if c in components)  # canonical order


def check_label_ranges(ranges: Mapping[str, Sequence[float]], where: str) -> dict[str, tuple[float, float]]:
    """Validates ``{component: [lo, hi]}`` for all six components (mm, deg)."""
    if not isinstance(ranges, Mapping):
        raise ValueError(f"{where}: label_ranges must be a mapping of component -> [lo, hi]")
    out = {}
    for c in COMPONENTS:
        if c not in ranges:
            raise ValueError(f"{where}: label_ranges lacks component {c!r} (needs all of {list(COMPONENTS)})")
        value = ranges[c]
        if not (isinstance(value, (list, tuple)) and len(value) == 2
                and all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in value)):
            raise ValueError(f"{where}: label_ranges[{c!r}] must be two numbers [lo, hi], got {value!r}")
        try:
            lo, hi = float(value[0]), float(value[1])
        except OverflowError:  # an int beyond every float
            lo, hi = math.inf, math.inf
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ValueError(f"{where}: label_ranges[{c!r}] = {[lo, hi]} is not a finite range lo <= hi")
        out[c] = (lo, hi)
    return out


def label_range_error(pose6: Sequence[float], label_ranges: Mapping[str, Sequence[float]]) -> str | None:
    """What is wrong with one labelled pose (a paper 6-vector) against ``label_ranges``: its first
    component that is not finite or lies outside its range by more than
    :data:`LABEL_RANGE_TOLERANCE`, as ``"z_mm = -400 is outside the label range [-5, -1]"``; None
    if there is none."""
    for c, value in zip(COMPONENTS, pose6):
        value = float(value)
        if not math.isfinite(value):
            return f"{COLUMN_NAMES[c]} = {value} is not a finite number"
        lo, hi = (float(v) for v in label_ranges[c])
        if not lo - LABEL_RANGE_TOLERANCE <= value <= hi + LABEL_RANGE_TOLERANCE:
            return f"{COLUMN_NAMES[c]} = {value:g} is outside the label range [{lo:g}, {hi:g}]"
    return None


def check_labels_in_ranges(dataset: "TactileDataset", what: str) -> None:
    """Refuses (ValueError starting with ``what``) a dataset with a label outside its own
    meta.json ``label_ranges`` (see :func:`label_range_error`), naming the sample: such a label
    is no pose the collection drew (a damaged or edited labels.csv), and scaled over the ranges it
    would pull the network far off [-1, 1]."""
    poses = dataset.poses.numpy().astype(np.float64)
    lo = np.array([float(dataset.label_ranges[c][0]) for c in COMPONENTS]) - LABEL_RANGE_TOLERANCE
    hi = np.array([float(dataset.label_ranges[c][1]) for c in COMPONENTS]) + LABEL_RANGE_TOLERANCE
    bad = ~np.all((poses >= lo) & (poses <= hi), axis=1)  # (NaN compares false: bad too)
    for row in np.flatnonzero(bad)[:1]:
        error = label_range_error(poses[row], dataset.label_ranges)
        if error is not None:
            where = f" of {dataset.root / 'labels.csv'}" if dataset.root is not None else ""
            raise ValueError(f"{what}: sample {int(dataset.indices[row])}{where}: {error} of the dataset's "
                             f"meta.json (by more than {LABEL_RANGE_TOLERANCE:g}); fix or remove that row")


class LabelScaler:
    """Maps the predicted components to [-1, 1] over their label ranges, and back.

    ``scale`` takes an (N, 6) array of paper 6-vectors (or an (N, k) array of the predicted
    components) and returns (N, k) scaled targets; ``unscale`` takes (N, k) network outputs and
    returns (N, 6) 6-vectors (mm, deg) with the non-predicted components 0.
    """

    def __init__(self, components: Sequence[str], label_ranges: Mapping[str, Sequence[float]]):
        self.components = check_components(components, "LabelScaler")
        ranges = check_label_ranges(label_ranges, "LabelScaler")
        self.indices = np.array([COMPONENTS.index(c) for c in self.components])
        self.lo = np.array([ranges[c][0] for c in self.components], dtype=np.float64)
        self.hi = np.array([ranges[c][1] for c in self.components], dtype=np.float64)
        flat = [c for c, lo, hi in zip(self.components, self.lo, self.hi) if not hi > lo]
        if flat:
            raise ValueError(f"LabelScaler: predicted components {flat} have an empty label range")
        self._centre = (self.hi + self.lo) / 2
        self._half = (self.hi - self.lo) / 2

    @property
    def n_outputs(self) -> int:
        return len(self.components)

    @property
    def centre(self) -> np.ndarray:
        """(k,) the centre of each predicted component's label range (mm, deg)."""
        return self._centre.copy()

    def select(self, poses6: np.ndarray) -> np.ndarray:
        """(N, 6) -> (N, k): the predicted components of each pose."""
        poses6 = np.asarray(poses6)
        if poses6.ndim != 2 or poses6.shape[1] != 6:
            raise ValueError(f"LabelScaler.select: expected (N, 6) poses, got {poses6.shape}")
        return poses6[:, self.indices]

    def scale(self, values: np.ndarray) -> np.ndarray:
        """(N, 6) poses or (N, k) predicted components (mm, deg) -> (N, k) in [-1, 1] (float32)."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] not in (6, self.n_outputs):
            raise ValueError(f"LabelScaler.scale: expected (N, 6) or (N, {self.n_outputs}), got {values.shape}")
        if values.shape[1] == 6 and self.n_outputs != 6:
            values = values[:, self.indices]
        return ((values - self._centre) / self._half).astype(np.float32)

    def unscale(self, scaled: np.ndarray) -> np.ndarray:
        """(N, k) scaled outputs -> (N, 6) paper 6-vectors (mm, deg), non-predicted components 0."""
        scaled = np.asarray(scaled, dtype=np.float64)
        if scaled.ndim != 2 or scaled.shape[1] != self.n_outputs:
            raise ValueError(f"LabelScaler.unscale: expected (N, {self.n_outputs}), got {scaled.shape}")
        out = np.zeros((scaled.shape[0], 6))
        out[:, self.indices] = scaled * self._half + self._centre
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"components": list(self.components),
                "ranges": {c: [float(lo), float(hi)] for c, lo, hi in zip(self.components, self.lo, self.hi)}}


@dataclass(eq=False)
class TactileDataset(torch.utils.data.Dataset):
    """Tactile images with their labelled poses, all in memory.

    Attributes:
        images: uint8 tensor (N, 1, H, W), 0/255 processed tactile images.
        poses: float32 tensor (N, 6), labelled pose ``F_P_S`` (mm, deg).
        displacements: float32 tensor (N, 6), the unlabelled displacement (mm, deg).
        indices: int64 tensor (N,), the ``index`` column.
        meta: the dataset's meta.json.
        root: the dataset folder (None for an in-memory dataset).
        skin: float32 tensor (N, 3), the skin's shear (mm) and twist (deg) at capture, or None.
    """

    images: torch.Tensor
    poses: torch.Tensor
    displacements: torch.Tensor
    indices: torch.Tensor
    meta: dict
    root: Path | None = None
    skin: torch.Tensor | None = None
    scaler: LabelScaler = field(init=False, repr=False)

    def __post_init__(self):
        n = self.images.shape[0]
        if self.images.dtype != torch.uint8 or self.images.ndim != 4 or self.images.shape[1] != 1:
            raise ValueError(f"TactileDataset: images must be uint8 (N, 1, H, W), got "
                             f"{self.images.dtype} {tuple(self.images.shape)}")
        for name in ("poses", "displacements"):
            t = getattr(self, name)
            if tuple(t.shape) != (n, 6):
                raise ValueError(f"TactileDataset: {name} must be ({n}, 6), got {tuple(t.shape)}")
        if self.skin is not None and tuple(self.skin.shape) != (n, len(SKIN_COLUMNS)):
            raise ValueError(f"TactileDataset: skin must be ({n}, {len(SKIN_COLUMNS)}), got {tuple(self.skin.shape)}")
        if tuple(self.indices.shape) != (n,):
            raise ValueError(f"TactileDataset: indices must be ({n},), got {tuple(self.indices.shape)}")
        self.scaler = LabelScaler(self.components, self.label_ranges)

    @property
    def feature(self) -> str:
        return self.meta["feature"]

    @property
    def components(self) -> tuple[str, ...]:
        return tuple(self.meta["components"])

    @property
    def label_ranges(self) -> dict[str, list[float]]:
        return self.meta["label_ranges"]

    @property
    def image_size(self) -> int:
        return int(self.meta["image_size"])

    @property
    def sensor(self) -> dict:
        return dict(self.meta.get("sensor", {}))

    def targets(self) -> torch.Tensor:
        """(N, k) float32 scaled targets in [-1, 1] of the predicted components."""
        return torch.from_numpy(self.scaler.scale(self.poses.numpy()))

    @property
    def has_skin_targets(self) -> bool:
        """Whether :meth:`skin_targets` can be made: the dataset's sensor records its friction
        limits (a simulated TacTip's; a real sensor's data has none)."""
        return all(k in self.sensor for k in _FRICTION_LIMITS)

    def skin_targets(self) -> torch.Tensor:
        """(N, 3) float32 targets of the auxiliary outputs :data:`SKIN_OUTPUTS`, about [-1, 1].

        The skin's shear (x, y) and twist at capture: as recorded (``skin``), or else as the slide
        from the touch-down to the labelled pose leaves them, the displacement's x, y and gamma
        clipped at the sensor's friction limits (``shear_limit_per_depth``,
        ``torsion_limit_deg_per_depth`` of the dataset's sensor) for the label's depth |z|. Each
        is divided by its limit at the deepest labelled depth."""
        sensor = self.sensor
        missing = [k for k in _FRICTION_LIMITS if k not in sensor]
        if missing:
            raise ValueError(f"skin targets: the dataset's meta.json sensor lacks {missing} (the friction limits); "
                             "on data without the skin's state (e.g. a real sensor's) train with skin_aux_weight 0 "
                             "(pbts train --set skin_aux_weight=0)")
        depth = np.abs(self.poses.numpy()[:, 2].astype(np.float64))
        deepest = max(abs(float(v)) for v in self.label_ranges["z"])
        if not deepest > 0:
            raise ValueError("skin targets: the label range of z must reach below 0 (the contact depth)")
        shear_limit = float(sensor["shear_limit_per_depth"]) * depth
        twist_limit = float(sensor["torsion_limit_deg_per_depth"]) * depth
        if self.skin is not None:
            recorded = self.skin.numpy().astype(np.float64)
            shear, twist = recorded[:, :2], recorded[:, 2]
        else:
            displacement = self.displacements.numpy().astype(np.float64)
            shear = displacement[:, :2]
            norm = np.linalg.norm(shear, axis=1)
            shear = shear * np.minimum(1.0, shear_limit / np.maximum(norm, 1e-12))[:, None]
            twist = np.clip(displacement[:, 5], -twist_limit, twist_limit)
        scale_shear = max(float(sensor["shear_limit_per_depth"]) * deepest, 1e-12)
        scale_twist = max(float(sensor["torsion_limit_deg_per_depth"]) * deepest, 1e-12)
        return torch.from_numpy(np.column_stack([shear / scale_shear, twist / scale_twist]).astype(np.float32))

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def __getitem__(self, i):
        """(image uint8 (1, H, W), pose float32 (6,))."""
        return self.images[i], self.poses[i]

    def subset(self, rows: Sequence[int] | np.ndarray | torch.Tensor) -> "TactileDataset":
        """A new dataset of the given rows (copies; shares meta)."""
        rows = torch.as_tensor(np.asarray(rows, dtype=np.int64))
        return TactileDataset(images=self.images[rows].contiguous(), poses=self.poses[rows].contiguous(),
                              displacements=self.displacements[rows].contiguous(),
                              indices=self.indices[rows].contiguous(), meta=self.meta, root=self.root,
                              skin=None if self.skin is None else self.skin[rows].contiguous())


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in ``path``; ValueError starting with ``what`` if the file is missing,
    unreadable, not JSON or not an object."""
    if not path.is_file():
        raise ValueError(f"{what}: missing {path}")
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{what}: cannot read {path}: {e}") from e
    if not isinstance(value, dict):
        raise ValueError(f"{what}: {path} must hold a JSON object, not a {type(value).__name__}")
    return value


def check_meta(meta: dict, path: Path, what: str, required: Sequence[str] = REQUIRED_META_KEYS) -> dict:
    """Checks the fields a dataset's and a model's meta.json share: the ``required`` keys, a known
    feature, valid components and label ranges, a positive image size and (if present) a sensor
    object. Returns ``meta`` with the components and ranges in canonical form; errors are
    ValueErrors that start with ``what`` and ``path`` and name the field."""
    where = f"{what}: {path}"
    missing = [k for k in required if k not in meta]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    if not isinstance(meta["feature"], str) or meta["feature"] not in PREDICTED_COMPONENTS:
        raise ValueError(f"{where}: feature must be one of {list(PREDICTED_COMPONENTS)}, got {meta['feature']!r}")
    components = meta["components"]
    if not isinstance(components, list) or not all(isinstance(c, str) for c in components):
        raise ValueError(f"{where}: components must be a list of names, got {components!r}")
    meta["components"] = list(check_components(components, where))
    meta["label_ranges"] = {c: list(r) for c, r in check_label_ranges(meta["label_ranges"], where).items()}
    size = meta["image_size"]
    if not isinstance(size, int) or isinstance(size, bool) or size <= 0:
        raise ValueError(f"{where}: image_size must be a positive integer, got {size!r}")
    if "sensor" in meta and not isinstance(meta["sensor"], dict):
        raise ValueError(f"{where}: sensor must be an object, got {meta['sensor']!r}")
    return meta


def _read_meta(root: Path) -> dict:
    path, what = root / "meta.json", f"dataset {root}"
    return check_meta(read_json_object(path, what), path, what)


def _read_labels(root: Path) -> tuple[list[int], list[str], np.ndarray]:
    path = root / "labels.csv"
    if not path.is_file():
        raise ValueError(f"dataset {root}: missing {path}")
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"dataset {root}: cannot read {path}: {e}") from e
    header = tuple(h.strip() for h in rows[0]) if rows else ()
    # A randomised collection's per-sample parameters (dr_*) come last: recorded, not read.
    randomised = next((i for i in range(len(header)) if all(h.startswith("dr_") for h in header[i:])), len(header))
    if randomised < len(header):
        header = header[:randomised]
        rows = [rows[0]] + [row[:randomised] if row else row for row in rows[1:]]
    measured = header[-len(MEASURED_COLUMNS):] == MEASURED_COLUMNS  # where each image was taken: not read
    if measured:
        header = header[:-len(MEASURED_COLUMNS)]
        rows = [rows[0]] + [row[:-len(MEASURED_COLUMNS)] if row else row for row in rows[1:]]
    if header not in (LABELS_HEADER, LABELS_HEADER + SKIN_COLUMNS):
        raise ValueError(f"dataset {root}: {path} must start with the header {','.join(LABELS_HEADER)} "
                         f"(optionally followed by {','.join(SKIN_COLUMNS)}, then {','.join(MEASURED_COLUMNS)})")
    indices, images, values = [], [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise ValueError(f"dataset {root}: {path} line {line}: expected {len(header)} fields, got {len(row)}")
        try:
            indices.append(int(row[0]))
            numbers = [float(v) for v in row[2:]]
        except ValueError as e:
            raise ValueError(f"dataset {root}: {path} line {line}: {e}") from e
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"dataset {root}: {path} line {line}: non-finite label")
        images.append(row[1].strip())
        values.append(numbers)
    if not indices:
        raise ValueError(f"dataset {root}: {path} has no samples")
    if len(set(indices)) != len(indices):
        raise ValueError(f"dataset {root}: {path} repeats sample indices")
    return indices, images, np.asarray(values, dtype=np.float64)


def _read_image(path: Path, size: int) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"missing image file {path}")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"cannot decode image file {path} (corrupt or not an image)")
    if image.ndim == 3:
        raise ValueError(f"image file {path} has {image.shape[2]} channels; expected a single-channel image")
    if image.dtype != np.uint8:
        raise ValueError(f"image file {path} is {image.dtype}; expected 8-bit")
    if image.shape != (size, size):
        raise ValueError(f"image file {path} is {image.shape[1]}x{image.shape[0]}; meta.json says {size}x{size}")
    return image


def load_dataset(root: str | Path, threads: int = 4) -> TactileDataset:
    """Reads and validates a dataset folder (see the module docstring); raises ValueError."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"dataset folder {root} does not exist")
    meta = _read_meta(root)
    indices, image_names, values = _read_labels(root)
    image_dir = root / "images"
    if not image_dir.is_dir():
        raise ValueError(f"dataset {root}: missing image folder {image_dir}")
    n_files = sum(1 for p in image_dir.iterdir() if p.suffix.lower() == ".png")
    if n_files != len(indices):
        raise ValueError(f"dataset {root}: {root / 'labels.csv'} has {len(indices)} samples but "
                         f"{image_dir} holds {n_files} PNG files")
    if "n_samples" in meta and meta["n_samples"] != len(indices):
        raise ValueError(f"dataset {root}: {root / 'meta.json'} says n_samples={meta['n_samples']} but "
                         f"{root / 'labels.csv'} has {len(indices)}")
    size = meta["image_size"]
    paths = []
    for index, name in zip(indices, image_names):
        path = (root / name).resolve() if name else root / image_filename(index)
        if not path.is_relative_to(root.resolve()):
            raise ValueError(f"dataset {root}: image path {name!r} of sample {index} leaves the dataset folder")
        paths.append(path)
    images = np.empty((len(paths), 1, size, size), np.uint8)

    def read(i: int) -> None:
        images[i, 0] = _read_image(paths[i], size)

    if threads > 1 and len(paths) > 64:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            list(pool.map(read, range(len(paths))))  # list() re-raises the first ValueError
    else:
        for i in range(len(paths)):
            read(i)
    return TactileDataset(images=torch.from_numpy(images),
                          poses=torch.from_numpy(values[:, :6].astype(np.float32)),
                          displacements=torch.from_numpy(values[:, 6:12].astype(np.float32)),
                          indices=torch.as_tensor(indices, dtype=torch.int64), meta=meta, root=root,
                          skin=torch.from_numpy(values[:, 12:].astype(np.float32)) if values.shape[1] > 12 else None)


def split(dataset: TactileDataset, n_train: int, n_val: int, seed: int = 0) -> tuple[TactileDataset, TactileDataset]:
    """A seeded random split into disjoint training and validation subsets of the given sizes."""
    if n_train <= 0 or n_val <= 0:
        raise ValueError(f"split: n_train and n_val must be positive, got {n_train}, {n_val}")
    if n_train + n_val > len(dataset):
        raise ValueError(f"split: n_train + n_val = {n_train + n_val} exceeds the {len(dataset)} samples"
                         + (f" of {dataset.root}" if dataset.root else ""))
    order = np.random.default_rng(seed).permutation(len(dataset))
    return dataset.subset(np.sort(order[:n_train])), dataset.subset(np.sort(order[n_train:n_train + n_val]))
