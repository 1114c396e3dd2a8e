"""PoseNet's first layer as a table of 4x4 windows, for binary tactile images."""

import numpy as np
import pytest
import torch

from pbts_drake.posenet.binary_input import _WINDOW_BITS, BinaryInputPoseNet, is_binary, mirror_codes, window_codes
from pbts_drake.posenet.model import PoseNet, PoseNetConfig
from pbts_drake.tactip.image_processing import circular_mask

SIZE = 64


def _binary_images(n: int, seed: int, masked: bool = True) -> np.ndarray:
    images = ((np.random.default_rng(seed).random((n, SIZE, SIZE)) > 0.75) * 255).astype(np.uint8)
    return images & circular_mask(SIZE, 0.85) if masked else images  # the mask clears the outer ring


def test_window_codes_number_each_4x4_window_at_stride_2():
    images = _binary_images(3, seed=0, masked=False)
    codes = window_codes(images)
    assert codes.shape == (3, SIZE // 2, SIZE // 2) and codes.dtype == np.uint16
    padded = np.pad(images // 255, ((0, 0), (1, 1), (1, 1)))
    for n, i, j in [(0, 0, 0), (1, 5, 17), (2, SIZE // 2 - 1, SIZE // 2 - 1), (0, 31, 0)]:
        window = padded[n, 2 * i:2 * i + 4, 2 * j:2 * j + 4]  # rows 2i-1 .. 2i+2 of the image
        assert codes[n, i, j] == int((window.astype(np.int64) << _WINDOW_BITS).sum())
    assert len(np.unique(_WINDOW_BITS)) == 16


@pytest.mark.parametrize("axes", [(1,), (2,), (1, 2)])
def test_mirrored_codes_are_the_codes_of_the_mirrored_images(axes):
    images = _binary_images(2, seed=1, masked=False)
    np.testing.assert_array_equal(mirror_codes(window_codes(images), axes),
                                  window_codes(np.ascontiguousarray(np.flip(images, axes))))


@pytest.mark.parametrize("coord_channels", [False, True])
@pytest.mark.parametrize("activation", ["relu", "elu"])
def test_the_table_computes_the_network(coord_channels, activation):
    """The binary-input module gives the convolutional network's outputs (float32 rounding)."""
    config = PoseNetConfig(conv_layers=3, filters=[8, 8, 16], dense_units=16, activation=activation,
                           coord_channels=coord_channels, seed=0)
    torch.manual_seed(3)
    model = PoseNet(config, 3, SIZE).eval()
    with torch.no_grad():  # non-zero biases, so that the table's bias handling is tested too
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.bias.uniform_(-0.3, 0.3)
    images = _binary_images(6, seed=2)
    table = BinaryInputPoseNet.FromPoseNet(model)
    codes = window_codes(images)
    assert table.accepts(codes)
    with torch.inference_mode():
        expected = model(torch.from_numpy(images)[:, None])
        torch.testing.assert_close(table(table.first_layer(codes)), expected, atol=1e-5, rtol=1e-5)
        # Mirrors looked up in the permuted tables are the mirrored images' own first layers.
        mirrored = window_codes(np.ascontiguousarray(np.flip(images, 1)))
        torch.testing.assert_close(table(table.first_layer(codes, [(1,)])), table(table.first_layer(mirrored)),
                                   atol=0, rtol=0)
    # With coordinate channels the table is exact only where the outer ring's windows are empty.
    unmasked = window_codes(_binary_images(1, seed=4, masked=False))
    assert table.accepts(unmasked) is (not coord_channels)


def test_the_table_needs_3x3_kernels():
    model = PoseNet(PoseNetConfig(conv_layers=2, filters=4, dense_units=8, kernel_size=5), 3, SIZE)
    with pytest.raises(ValueError, match="3x3"):
        BinaryInputPoseNet.FromPoseNet(model)


@pytest.mark.parametrize("axis", [1, 2])
def test_mirroring_permutes_every_window_code(axis):
    """Each of the 2**16 windows, mirrored by bit operations, has the code of the mirrored window."""
    codes = np.arange(1 << 16, dtype=np.uint16).reshape(1, 1, -1)
    windows = ((codes.reshape(-1, 1, 1).astype(np.int64) >> _WINDOW_BITS) & 1)  # (65536, 4, 4)
    expected = (np.flip(windows, axis) << _WINDOW_BITS).sum(axis=(1, 2))
    mirrored = mirror_codes(codes, (axis,)) if axis == 1 else mirror_codes(codes.reshape(1, -1, 1), (axis,))
    # A single code per row (or column) keeps the grid's own flip out of the comparison.
    np.testing.assert_array_equal(mirrored.reshape(-1), expected)
    assert mirrored.dtype == np.uint16
    with pytest.raises(ValueError, match="axis"):
        mirror_codes(codes, (0,))


def test_is_binary_finds_any_pixel_between_the_two_levels():
    images = _binary_images(2, seed=5)
    assert is_binary(images) and is_binary(np.zeros((1, 4, 4), np.uint8))
    for value in (1, 127, 254):
        nearly = images.copy()
        nearly[1, 3, 3] = value
        assert not is_binary(nearly)
