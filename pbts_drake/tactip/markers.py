"""Marker (pin tip) detection in a raw TacTip camera frame.

The bright marker tips are found in the raw grey camera frame (not the 128x128 processed image),
so their centroids keep the camera's full resolution:

    local mean (box filter, ``block_size``) -> pixels brighter than it by ``offset`` (the binary
    image ``cv2.adaptiveThreshold`` with ``ADAPTIVE_THRESH_MEAN_C`` gives) ->
    ``cv2.connectedComponents`` -> keep blobs of marker size (``min_area``, ``max_area``), round
    enough (``min_inertia_ratio``) and as bright above their surroundings as markers are (a mean
    contrast of at least ``min_relative_contrast`` times the median blob's) -> the
    intensity-weighted centroid of each blob.

The local threshold copes with the dimmer, foreshortened markers near the rim and the relative
contrast test with the exposure; together with the shape test it drops faint glare and streaks on
the dome's rim, and the area bound drops the bright surround. The contrast test assumes markers
are most of the marker-sized blobs, as in any TacTip frame. One set of defaults serves both the
simulated 127-pin frames and a real 331-pin TacTip frame (markers about 10-14 px across).

Centroids are (u, v) = (column, row) with pixel centres at integer coordinates, the convention of
``TactipCamera.project`` and ``TactipFrame.marker_px``.
"""

import logging
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

_log = logging.getLogger(__name__)


@dataclass
class MarkerDetectionConfig:
    """Parameters of :func:`detect_markers`; lengths and areas in raw camera pixels, levels in grey levels."""

    block_size: int = 31  # local-mean window (px, odd, >= 3): about two marker spacings
    offset: float = 10.0  # a blob pixel is brighter than its local mean by more than this
    min_contrast: float = 15.0  # least mean contrast of a blob (its grey levels above the local mean)
    min_relative_contrast: float = 0.5  # least mean contrast as a fraction of the blobs' median
    min_area: float = 40.0  # blob area bounds (px); the bright surround is far above max_area
    max_area: float = 500.0
    min_inertia_ratio: float = 0.1  # minor / major second moment (1 a disc; the sim rim gives 0.27, streaks less)
    roi_centre: Optional[list[float]] = None  # (u, v) px; with roi_radius, keep blobs inside
    roi_radius: Optional[float] = None  # px; None (with roi_centre None): the whole frame

    def validate(self) -> "MarkerDetectionConfig":
        """Raises ValueError naming the first bad field; returns self."""
        if isinstance(self.block_size, bool) or not isinstance(self.block_size, (int, np.integer)):
            raise ValueError(f"block_size must be an odd integer >= 3, got {self.block_size!r}")
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be an odd integer >= 3, got {self.block_size}")
        offset = _finite("offset", self.offset)
        if offset < 0:
            raise ValueError(f"offset must be non-negative, got {offset}")
        if not _finite("min_contrast", self.min_contrast) >= 0:
            raise ValueError(f"min_contrast must be non-negative, got {self.min_contrast}")
        if not 0 <= _finite("min_relative_contrast", self.min_relative_contrast) <= 1:
            raise ValueError(f"min_relative_contrast must be in [0, 1], got {self.min_relative_contrast}")
        if not _finite("min_area", self.min_area) > 0:
            raise ValueError(f"min_area must be positive, got {self.min_area}")
        if not _finite("max_area", self.max_area) >= self.min_area:
            raise ValueError(f"max_area must be at least min_area ({self.min_area}), got {self.max_area}")
        if not 0 <= _finite("min_inertia_ratio", self.min_inertia_ratio) <= 1:
            raise ValueError(f"min_inertia_ratio must be in [0, 1], got {self.min_inertia_ratio}")
        if (self.roi_centre is None) != (self.roi_radius is None):
            raise ValueError("roi_centre and roi_radius must be given together (or both None), got "
                             f"roi_centre={self.roi_centre!r}, roi_radius={self.roi_radius!r}")
        if self.roi_centre is not None:
            try:
                u, v = self.roi_centre
            except (TypeError, ValueError):
                raise ValueError(f"roi_centre must be (u, v), got {self.roi_centre!r}") from None
            _finite("roi_centre", u), _finite("roi_centre", v)
            if not _finite("roi_radius", self.roi_radius) > 0:
                raise ValueError(f"roi_radius must be positive, got {self.roi_radius}")
        return self


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if isinstance(value, bool) or not np.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return x


def detect_markers(grey: np.ndarray, config: MarkerDetectionConfig | None = None) -> np.ndarray:
    """(M, 2) float (u, v) centroids of the bright marker blobs in a raw grey frame (uint8, (H, W)).

    Blobs come in raster order of their first (top, then leftmost) pixel; no marker identities are
    kept (matching markers between frames is the caller's business). A frame without markers
    gives (0, 2).
    """
    if not isinstance(grey, np.ndarray) or grey.ndim != 2 or grey.dtype != np.uint8:
        desc = f"{grey.dtype} array of shape {grey.shape}" if isinstance(grey, np.ndarray) else type(grey).__name__
        raise ValueError(f"detect_markers needs a 2-D uint8 grey image (H, W), got a {desc}")
    config = (config or MarkerDetectionConfig()).validate()
    b = config.block_size
    # The same local mean (and so the same binary image) as cv2.adaptiveThreshold's MEAN_C,
    # kept because the contrast test needs it too. Contrasts are integers: compare with a floor.
    local_mean = cv2.blur(grey, (b, b), borderType=cv2.BORDER_REPLICATE)
    contrast = cv2.subtract(grey, local_mean, dtype=cv2.CV_16S)
    binary = (contrast > int(np.floor(config.offset))).view(np.uint8)
    n, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    if n <= 1:
        return np.zeros((0, 2))
    # Per-blob intensity moments over the blob pixels: areas, centroids, second moments.
    points = cv2.findNonZero(binary).reshape(-1, 2)  # (K, 2) (u, v), raster order
    flat = points[:, 1] * grey.shape[1] + points[:, 0]
    lab = labels.ravel()[flat]
    w = grey.ravel()[flat].astype(np.float64)
    # Coordinates about the frame centre keep the raw second moments well conditioned.
    u = points[:, 0] - 0.5 * grey.shape[1]
    v = points[:, 1] - 0.5 * grey.shape[0]
    wu, wv = w * u, w * v
    area = np.bincount(lab, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        m00 = np.bincount(lab, w, n)
        mu = np.bincount(lab, wu, n) / m00
        mv = np.bincount(lab, wv, n) / m00
        suu = np.bincount(lab, wu * u, n) / m00 - mu * mu
        svv = np.bincount(lab, wv * v, n) / m00 - mv * mv
        suv = np.bincount(lab, wu * v, n) / m00 - mu * mv
        spread = np.hypot(suu - svv, 2 * suv)
        inertia = (suu + svv - spread) / (suu + svv + spread)
    inertia[~(suu + svv > 1e-9)] = 1.0  # a one-pixel blob is as round as it gets
    mu += 0.5 * grey.shape[1]
    mv += 0.5 * grey.shape[0]
    # Mean contrast: grey levels above the local mean, averaged over the blob.
    mean_contrast = np.bincount(lab, contrast.ravel()[flat], n) / np.maximum(area, 1)
    keep = ((area >= config.min_area) & (area <= config.max_area) & (inertia >= config.min_inertia_ratio)
            & (mean_contrast >= config.min_contrast))
    keep[0] = False
    if config.roi_centre is not None:
        keep &= np.hypot(mu - config.roi_centre[0], mv - config.roi_centre[1]) <= config.roi_radius
    if keep.any():  # faint glare and streaks on the rim: far below the markers' typical contrast
        keep &= mean_contrast >= config.min_relative_contrast * np.median(mean_contrast[keep])
    uv = np.column_stack([mu[keep], mv[keep]])
    _log.debug("detect_markers: %d of %d blobs kept", len(uv), n - 1)
    return uv.reshape(-1, 2)
