"""PoseNet's first layer as a table, for binary tactile images.

The processed tactile image is binary (0 or 255, see ``tactip/image_processing.py``). The first
layer, a 3x3 convolution ("same" padding), its activation and a 2x2 max pool, then gives each
pooled output pixel (i, j) from the 16 input pixels of one 4x4 window (rows 2i-1 .. 2i+2,
columns 2j-1 .. 2j+2, zero outside the image). So the whole layer is a table of its 2**16
possible windows: :func:`window_codes` numbers each window, and :class:`BinaryInputPoseNet`
looks the pooled activations up instead of convolving the full-resolution image (the layer is
the most expensive layer of a small network). Whether the look-up is faster than the
convolution depends on the CPU, so :class:`~pbts_drake.posenet.predictor.PosePredictor` times
both when it loads a model and keeps the faster.

Coordinate channels add a fixed map P to the convolution before the activation. P is affine in the
pixel position wherever its 3x3 neighbourhood lies inside the image, so within a pooling block it
is the block's own offset plus a per-channel step for each of the four positions in the block. The
steps go into the table and the offsets are added after the look-up: exact, because the activation
and the max are non-decreasing. In the outermost ring of blocks P is not affine; there the table
holds only for all-zero windows. The circular mask of the tactile image makes those windows zero,
and :meth:`BinaryInputPoseNet.accepts` checks it per image.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

#: The bit of each pixel (row, column) of a 4x4 window in its code: the 2x2 blocks of the window
#: (top left, top right, bottom left, bottom right) each take 4 bits, row-major within a block.
_WINDOW_BITS = np.array([[(r % 2) * 2 + (c % 2) + 4 * ((c // 2) + 2 * (r // 2)) for c in range(4)]
                         for r in range(4)])
#: Deviation of the coordinate map from affine (per unit of its values) below which a block counts as
#: interior.
_AFFINE_TOLERANCE = 1e-4


def window_codes(images: np.ndarray) -> np.ndarray:
    """(N, H, W) binary uint8 images (0 or 255; H and W even) -> (N, H/2, W/2) uint16 window codes.

    (16 bits hold a code; the small type keeps the arrays, and the caches they pass through, small.)
    The zero-padded image's pixel pairs are read as 16-bit words (pixel 2b in the low byte, 2b + 1 in
    the high one), so that each 2x2 block's code comes from two words in three shifts and masks,
    and each window's from four blocks: a dozen array operations in all."""
    n, h, w = images.shape
    padded = np.zeros((n, h + 2, w + 2), np.uint8)
    np.right_shift(images, 7, out=padded[:, 1:-1, 1:-1])  # 0 or 1
    pairs = padded.view("<u2")  # (N, H + 2, W/2 + 1): pixel (r, 2b) at bit 0, (r, 2b + 1) at bit 8
    block = np.left_shift(pairs[:, 1::2], 2)  # the block's lower row at bits 2 and 10
    block |= pairs[:, 0::2]  # its upper row at bits 0 and 8
    block |= block >> 7  # bits 8 and 10 down to 1 and 3: the block's code in bits 0-3
    block &= 0xF
    rows = np.left_shift(block[:, :, 1:], 4)  # each block with its right-hand neighbour
    rows |= block[:, :, :-1]
    codes = np.left_shift(rows[:, 1:], 8)  # ... and with the pair below
    codes |= rows[:, :-1]
    return codes


@functools.lru_cache(maxsize=None)
def _all_windows() -> np.ndarray:
    """(65536, 4, 4) uint8: the window of each code (made once, read-only)."""
    windows = ((np.arange(1 << 16)[:, None, None] >> _WINDOW_BITS) & 1).astype(np.uint8)
    windows.flags.writeable = False
    return windows


def _swap_bits(codes: np.ndarray, mask: int, shift: int) -> np.ndarray:
    """Exchanges the bits under ``mask`` with those ``shift`` places above them."""
    return ((codes & mask) << shift) | ((codes >> shift) & mask)


@functools.lru_cache(maxsize=None)
def _mirror_table(axes: tuple[int, ...]) -> np.ndarray:
    """(65536,) int64: the code of each window mirrored along ``axes`` (made once, read-only)."""
    table = np.arange(1 << 16, dtype=np.uint16)
    for axis in axes:
        if axis == 1:  # top to bottom: the blocks swap rows (bytes), the pixels in them bit pairs 0-1, 2-3
            table = _swap_bits(_swap_bits(table, 0x00FF, 8), 0x3333, 2)
        elif axis == 2:  # left to right: the blocks swap columns (nibbles), the pixels bits 0, 1 and 2, 3
            table = _swap_bits(_swap_bits(table, 0x0F0F, 4), 0x5555, 1)
        else:
            raise ValueError(f"mirror_codes: axis must be 1 (rows) or 2 (columns), got {axis}")
    table = table.astype(np.int64)
    table.flags.writeable = False
    return table


def mirror_codes(codes: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """The window codes (uint16) of the images mirrored along ``axes`` (1: rows, 2: columns, of
    (N, H, W)), from the codes of the images (as :func:`window_codes` gives them): the window grid
    maps onto itself under a mirror, and each window's bits are permuted (a table of the 2**16
    permuted codes, see ``_WINDOW_BITS``; :class:`BinaryInputPoseNet` permutes its table rows by it)."""
    table = _mirror_table(tuple(axes))
    flipped = np.flip(codes, tuple(axes)) if axes else codes
    return np.take(table, flipped).astype(np.uint16)


class BinaryInputPoseNet(nn.Module):
    """A PoseNet reading looked-up first layers (made by :meth:`FromPoseNet`).

    :meth:`first_layer` looks the (N, H/2, W/2) :func:`window_codes` of binarised images (and of
    their mirrors) up in the table, copying whole rows (C values each) with numpy's ``take``;
    ``forward`` takes what it gives and returns what the network returns for the images. ``conv``
    is the first convolution (image channel only), ``position_bias`` its fixed response to the
    coordinate channels (or None), ``rest`` the layers after the first pool, ``head`` the dense head.
    """

    @classmethod
    def FromPoseNet(cls, model: nn.Module) -> "BinaryInputPoseNet":
        """The table module of a :class:`~pbts_drake.posenet.model.PoseNet` (float32; it shares
        the network's later layers). Its features are conv, pool, activation per layer."""
        first, activation = model.features[0], model.features[2]
        with torch.no_grad():
            conv = nn.Conv2d(1, first.out_channels, first.kernel_size, padding=first.padding, stride=first.stride)
            conv.weight.copy_(first.weight[:, :1])
            conv.bias.copy_(first.bias)
            position_bias = None
            if model.coords is not None:  # the first layer's response to the fixed coordinate channels
                position_bias = nn.functional.conv2d(model.coords, first.weight[:, 1:], padding=first.padding)
        return cls(conv, activation, position_bias, model.features[3:], model.head, torch.float32).eval()

    def __init__(self, conv: nn.Conv2d, activation: nn.Module, position_bias: "torch.Tensor | None",
                 rest: nn.Module, head: nn.Module, dtype: torch.dtype):
        super().__init__()
        if conv.kernel_size != (3, 3) or conv.padding != (1, 1) or conv.stride != (1, 1) or conv.in_channels != 1:
            raise ValueError("BinaryInputPoseNet: the first layer must be a 3x3, stride-1 convolution of one channel")
        weight, bias = conv.weight.detach().float(), conv.bias.detach().float()
        with torch.no_grad():
            # Each window's convolution at the four positions of its pooling block: (65536, C, 2, 2).
            responses = nn.functional.conv2d(torch.tensor(_all_windows(), dtype=torch.float32)[:, None], weight)
            interior = torch.ones(1, 1, 1, 1, dtype=torch.bool)
            offset = None
            if position_bias is not None:
                p = position_bias.detach().float()[0]  # (C, H, W)
                blocks = p.reshape(p.shape[0], p.shape[1] // 2, 2, p.shape[2] // 2, 2)  # (C, i, a, j, b)
                steps = blocks - blocks[:, :, :1, :, :1]
                typical = steps[:, steps.shape[1] // 2, :, steps.shape[3] // 2, :]  # (C, a, b) in the middle
                deviation = (steps - typical[:, None, :, None, :]).abs().amax(dim=(0, 2, 4))  # (i, j)
                interior = deviation <= _AFFINE_TOLERANCE * max(1.0, float(p.abs().max()))
                responses = responses + typical[None]
                offset = blocks[:, :, 0, :, 0].clone()  # (C, i, j): P at each block's top-left pixel
            table = responses.amax(dim=(2, 3)) + bias  # before the activation
            if offset is not None:
                # Outer blocks: exact for the all-zero window, whose response is the bias alone.
                zero_window = (bias[:, None, None, None, None] + blocks).amax(dim=(2, 4))  # (C, i, j)
                offset = torch.where(interior[None], offset, zero_window - table[0][:, None, None])
                table = table.to(dtype)  # the activation comes after the offset, in forward
            else:  # no offset: the activation is applied to the table once, not after every look-up
                table = activation(table.to(dtype))
        self.register_buffer("table", table.contiguous())
        self.register_buffer("offset", None if offset is None else
                             offset.permute(1, 2, 0).to(dtype).contiguous())  # (i, j, C)
        self.outer_blocks = None if offset is None else np.nonzero(~interior.numpy())  # (rows, columns)
        self.activation = activation
        self.rest = rest
        self.head = head
        self._rows: dict[tuple, np.ndarray] = {}  # see _table_rows

    def accepts(self, codes: np.ndarray) -> bool:
        """Whether the table is exact for images of these (N, H/2, W/2) window codes: always
        without coordinate channels; with them, where every window of the outer blocks is zero."""
        return self.outer_blocks is None or not codes[:, self.outer_blocks[0], self.outer_blocks[1]].any()

    def _table_rows(self, axes: tuple[int, ...]) -> np.ndarray:
        """The table as (65536,) whole rows (a numpy void type of the row's bytes), indexed by the
        codes of windows mirrored along ``axes`` (so that the flipped codes of an image look its
        mirror up directly); made on first use, and again once the table has changed (moved,
        converted or loaded into: the key holds its storage, dtype and version)."""
        try:
            version = self.table._version
        except RuntimeError:  # an inference tensor has no version counter (and is not changed in place)
            version = None
        key = (axes, self.table.data_ptr(), self.table.dtype, version)
        rows = self._rows.get(key)
        if rows is None:
            table = self.table.detach().contiguous()  # its bytes (numpy has no bfloat16), a row each
            rows = table.view(torch.uint8).numpy().view(np.dtype((np.void, table.element_size() * table.shape[1])))
            rows = rows.reshape(-1)
            if axes:
                rows = rows[_mirror_table(axes)]  # a copy: row m(c) is row c's mirror
            rows.flags.writeable = False
            self._rows = {k: v for k, v in self._rows.items() if k[1:] == key[1:]}  # drop a stale table's
            self._rows[key] = rows
        return rows

    def first_layer(self, codes: np.ndarray, mirrors: "list[tuple[int, ...]] | None" = None) -> torch.Tensor:
        """The table rows of (N, H/2, W/2) uint16 window codes, stacked over ``mirrors`` (image axes
        as in :func:`mirror_codes`, default the identity alone): (len(mirrors) N, H/2, W/2, C), in
        the table's dtype, the input of ``forward``. (Codes are not range-checked: uint16 codes are
        always in the table.)"""
        mirrors = [()] if mirrors is None else mirrors
        n = len(codes)
        first = np.empty((len(mirrors) * n,) + codes.shape[1:], self._table_rows(()).dtype)
        for k, axes in enumerate(mirrors):
            axes = tuple(axes)
            flipped = np.flip(codes, axes) if axes else codes
            np.take(self._table_rows(axes), flipped, out=first[k * n:(k + 1) * n], mode="clip")
        return torch.from_numpy(first.view(np.uint8).reshape(first.shape + (-1,))).view(self.table.dtype)

    def forward(self, first: torch.Tensor) -> torch.Tensor:
        if self.offset is not None:
            first = self.activation(first + self.offset)
        first = first.permute(0, 3, 1, 2)  # channels-last (N, C, H/2, W/2)
        return self.head(self.rest(first).float())


def is_binary(images: np.ndarray) -> bool:
    """Whether every pixel of the uint8 images is 0 or 255."""
    return np.count_nonzero(images) == np.count_nonzero(images == 255)
