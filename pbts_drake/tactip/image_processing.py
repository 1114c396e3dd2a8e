"""The TacTip image pipeline (OpenCV): the same function processes simulated and real frames.

    raw frame (grey or BGR) -> grey -> crop box -> INTER_AREA resize to size x size
        -> adaptive mean threshold (bright markers become white blobs) -> circular mask

The output is a uint8 image of 0/255, the 128x128 "tactile image" PoseNet reads.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from pbts_drake.tactip.config import ImageProcessingConfig


@lru_cache(maxsize=8)
def circular_mask(size: int, radius_fraction: float) -> np.ndarray:
    """The tactile image's circular mask (uint8 0/255; cached and shared, so read-only)."""
    mask = np.zeros((size, size), np.uint8)
    centre = (size - 1) / 2
    cv2.circle(mask, (int(round(centre * 16)), int(round(centre * 16))),
               int(round(radius_fraction * size / 2 * 16)), 255, -1, cv2.LINE_8, 4)
    mask.flags.writeable = False
    return mask


def process_frame(frame: np.ndarray, config: ImageProcessingConfig) -> np.ndarray:
    """Turns a camera frame into the processed tactile image (uint8, 0 or 255)."""
    if frame is None or frame.size == 0:
        raise ValueError("process_frame: empty camera frame")
    if frame.ndim == 3:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    elif frame.ndim != 2:
        raise ValueError(f"process_frame: expected a grey or BGR image, got shape {frame.shape}")
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    x, y, w, h = config.crop
    if x + w > frame.shape[1] or y + h > frame.shape[0]:
        raise ValueError(f"process_frame: crop {config.crop} exceeds the {frame.shape[1]}x{frame.shape[0]} frame")
    return process_cropped(frame[y:y + h, x:x + w], config)


def process_cropped(cropped: np.ndarray, config: ImageProcessingConfig) -> np.ndarray:
    """The pipeline after the crop (grey uint8 crop region in, tactile image out)."""
    small = cv2.resize(cropped, (config.size, config.size), interpolation=cv2.INTER_AREA)
    binary = cv2.adaptiveThreshold(small, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY,
                                   config.threshold_block_size, config.threshold_offset)
    return cv2.bitwise_and(binary, circular_mask(config.size, config.mask_radius_fraction))
