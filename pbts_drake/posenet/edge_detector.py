"""The edge detector: a small CNN that tells from a tactile image whether an edge is under the TacTip.

It is trained on the PoseNet collections themselves (``pbts collect``): every image of an edge
collection (the disk's rim within +-5 mm of the sensor's centre) is an edge, every image of a
surface collection (the disk's flat top) is not. The feature switcher
(:class:`~pbts_drake.servo.feature_switch.FeatureSwitch`) reads its probability to hand the
servo from the surface to the edge.

A detector folder holds ``model.pt`` (the weights, read with ``weights_only=True``) and
``meta.json`` (``kind: edge_detector``, the network's size, the image size, the sensor of the
training data, the threshold and the validation accuracy).
"""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pbts_drake.core.outputs import PrepareRunFolder, WriteAtomically
from pbts_drake.posenet.dataset import TactileDataset, load_dataset, read_json_object
from pbts_drake.posenet.model_folder import META_FILE, MODEL_FILE, load_state_dict

logger = logging.getLogger(__name__)

KIND = "edge_detector"
#: The network's filters per convolution (each followed by a 2x2 max-pool), after a 2x2 average pool.
DEFAULT_FILTERS = (8, 16, 32)


class EdgeClassifier(nn.Module):
    """Image (N, 1, H, W), 0/255 -> the logit of "an edge is in contact"."""

    def __init__(self, image_size: int = 128, filters: Sequence[int] = DEFAULT_FILTERS):
        super().__init__()
        layers: list[nn.Module] = [nn.AvgPool2d(2)]
        channels, size = 1, image_size // 2
        for f in filters:
            layers += [nn.Conv2d(channels, f, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
            channels, size = f, size // 2
        if size < 1:
            raise ValueError(f"edge detector: a {image_size}-pixel image is too small for {len(filters)} poolings")
        self.features = nn.Sequential(*layers)
        self.classifier = nn.Linear(channels * size * size, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.features(images.float() / 255.0)
        return self.classifier(x.flatten(1)).squeeze(1)


@dataclass(frozen=True)
class EdgeDetectorModel:
    """A detector folder read by :func:`load_edge_detector`."""

    path: Path
    meta: dict
    network: EdgeClassifier

    @property
    def threshold(self) -> float:
        return float(self.meta["threshold"])

    @property
    def image_size(self) -> int:
        return int(self.meta["image_size"])

    def probability(self, images: np.ndarray) -> np.ndarray:
        """P(edge) of each image, (N, H, W) or (H, W) uint8 -> (N,) or a float."""
        batch = np.asarray(images)
        single = batch.ndim == 2
        if single:
            batch = batch[None]
        with torch.inference_mode():
            p = torch.sigmoid(self.network(torch.from_numpy(np.ascontiguousarray(batch))[:, None])).numpy()
        return float(p[0]) if single else p


def _labelled(surface: Sequence[TactileDataset], edge: Sequence[TactileDataset]) -> tuple[torch.Tensor, torch.Tensor]:
    images = torch.cat([d.images for d in list(surface) + list(edge)])
    labels = torch.cat([torch.zeros(sum(len(d) for d in surface)), torch.ones(sum(len(d) for d in edge))])
    return images, labels


def _check_collections(surface: Sequence[TactileDataset], edge: Sequence[TactileDataset]) -> dict:
    """The shared sensor of the collections; ValueError if a collection is of the wrong feature,
    or their image sizes or sensors differ."""
    for datasets, feature in ((surface, "surface"), (edge, "edge")):
        if not datasets:
            raise ValueError(f"edge detector: no {feature} collection given")
        for d in datasets:
            if d.feature != feature:
                raise ValueError(f"edge detector: {d.root} is a {d.feature} collection, given as a {feature} one")
    first = surface[0]
    for d in list(surface) + list(edge):
        if d.image_size != first.image_size or d.sensor != first.sensor:
            raise ValueError(f"edge detector: {d.root} was taken with another sensor or image size than "
                             f"{first.root}; train on collections of one sensor")
    return first.sensor


def _accuracy(network: EdgeClassifier, images: torch.Tensor, labels: torch.Tensor, threshold: float) -> float:
    network.eval()
    with torch.inference_mode():
        p = torch.cat([torch.sigmoid(network(images[i:i + 512])) for i in range(0, len(images), 512)])
    return float(((p >= threshold).float() == labels).float().mean())


def train_edge_detector(surface_dirs: Sequence[Path], edge_dirs: Sequence[Path], val_surface_dirs: Sequence[Path],
                        val_edge_dirs: Sequence[Path], out_dir: Path, *, epochs: int = 6, batch_size: int = 64,
                        learning_rate: float = 1e-3, threshold: float = 0.5, seed: int = 0,
                        filters: Sequence[int] = DEFAULT_FILTERS) -> dict:
    """Trains the detector on surface (no edge) and edge collections, checks it on the validation
    collections, and writes the folder ``out_dir``; returns its meta.json content."""
    surface, edge = [load_dataset(d) for d in surface_dirs], [load_dataset(d) for d in edge_dirs]
    val_surface, val_edge = [load_dataset(d) for d in val_surface_dirs], [load_dataset(d) for d in val_edge_dirs]
    sensor = _check_collections(surface + val_surface, edge + val_edge)
    images, labels = _labelled(surface, edge)
    val_images, val_labels = _labelled(val_surface, val_edge)
    torch.manual_seed(seed)
    network = EdgeClassifier(surface[0].image_size, filters)
    optimiser = torch.optim.Adam(network.parameters(), lr=learning_rate)
    loss_fn = nn.BCEWithLogitsLoss()
    generator = torch.Generator().manual_seed(seed)
    start = time.monotonic()
    for epoch in range(epochs):
        network.train()
        order = torch.randperm(len(images), generator=generator)
        for i in tqdm(range(0, len(order), batch_size), desc=f"edge detector epoch {epoch + 1}/{epochs}",
                      leave=False):
            rows = order[i:i + batch_size]
            batch = images[rows]
            if torch.rand(1, generator=generator) < 0.5:  # the edge may lie either side: mirror in y
                batch = batch.flip(-2)
            optimiser.zero_grad()
            loss = loss_fn(network(batch), labels[rows])
            loss.backward()
            optimiser.step()
        logger.info("edge detector epoch %d: validation accuracy %.4f", epoch + 1,
                    _accuracy(network, val_images, val_labels, threshold))
    accuracy = _accuracy(network, val_images, val_labels, threshold)
    meta = {"kind": KIND, "format": 1, "image_size": surface[0].image_size, "filters": list(filters),
            "threshold": threshold, "sensor": sensor, "epochs": epochs, "seed": seed,
            "train": {"surface": [str(d) for d in surface_dirs], "edge": [str(d) for d in edge_dirs]},
            "validation": {"surface": [str(d) for d in val_surface_dirs], "edge": [str(d) for d in val_edge_dirs],
                           "accuracy": accuracy, "samples": len(val_labels)},
            "train_time_s": time.monotonic() - start}
    out_dir = PrepareRunFolder(out_dir, (MODEL_FILE, META_FILE), overwrite=True)  # (links removed, never followed)
    weights = io.BytesIO()
    torch.save(network.state_dict(), weights)
    WriteAtomically(out_dir / MODEL_FILE, weights.getvalue())
    WriteAtomically(out_dir / META_FILE, json.dumps(meta, indent=2))
    return meta


def load_edge_detector(model_dir: str | Path) -> EdgeDetectorModel:
    """Reads a detector folder; ValueError naming the file and what is wrong."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ValueError(f"edge detector folder {model_dir} does not exist")
    meta_path = model_dir / META_FILE
    meta = read_json_object(meta_path, "edge detector")
    if meta.get("kind") != KIND:
        raise ValueError(f"edge detector: {meta_path} is not an edge detector's (kind {meta.get('kind')!r})")
    for key, check in (("image_size", lambda v: isinstance(v, int) and v > 0),
                       ("filters", lambda v: isinstance(v, list) and v and all(isinstance(f, int) and f > 0 for f in v)),
                       ("threshold", lambda v: isinstance(v, (int, float)) and 0 < v < 1)):
        if key not in meta or not check(meta[key]):
            raise ValueError(f"edge detector: {meta_path}: {key} is missing or invalid ({meta.get(key)!r})")
    network = EdgeClassifier(meta["image_size"], meta["filters"])
    state = load_state_dict(model_dir / MODEL_FILE)
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"edge detector: {model_dir / MODEL_FILE} does not fit the network of {meta_path}: "
                         f"{str(e).splitlines()[0]}") from None
    if not all(bool(torch.isfinite(v).all()) for v in state.values()):
        raise ValueError(f"edge detector: {model_dir / MODEL_FILE} holds non-finite weights")
    network.eval()
    return EdgeDetectorModel(model_dir, meta, network)
