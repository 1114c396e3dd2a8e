"""Grey camera images on Drake output ports, written in place."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue


def write_grey_image(output: AbstractValue, array: np.ndarray) -> None:
    """Copies the (H, W) uint8 ``array`` into the ImageGrey8U an abstract output port holds
    (resized where it differs): no new image per evaluation, and one copy instead of two."""
    image = output.get_mutable_value()
    height, width = array.shape
    if image.width() != width or image.height() != height:
        image.resize(width, height)
    image.mutable_data[:, :, 0] = array
