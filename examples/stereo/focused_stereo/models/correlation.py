"""Horizontal (1-D) correlation of two feature maps, in pure PyTorch.

Both functions compute, for every displacement ``d`` in ``-D..D`` (``D = max_displacement``),

.. math::

    \\mathrm{out}[b, d + D, y, x] = \\frac{1}{C} \\sum_c \\mathrm{left}[b, c, y, x] \\,
        \\mathrm{right}[b, c, y, x - d],

with ``right`` taken as zero outside ``0 <= x - d < W`` (zero padding of ``D`` on the width).
Output channel ``k`` holds displacement ``d = k - D``: a left pixel at ``x`` matched to the right
pixel at ``x - d``, so a positive ``d`` is a positive disparity. Channel ``D`` is ``d = 0``.

:func:`correlation_1d` is the production version: one batched matrix product per image row,
followed by a band extraction of the ``2D + 1`` diagonals that matter, tiled along the width so
memory stays bounded on wide images. :func:`correlation_1d_reference` is a readable loop over
displacements that defines the result; the tests hold the two equal.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from focused_loss._checks import int_parameter

__all__ = ["correlation_1d", "correlation_1d_reference"]

# Elements of one row-product tile ([rows, tile, tile + 2D]); 2**24 float32 values = 64 MiB.
_DEFAULT_TILE_ELEMENTS = 2**24
# Narrower tiles waste fewer products outside the band, wider ones run fewer, larger matrix
# products; 192 measured fastest on a CPU (BENCHMARKS.md, "Stereo training wall times").
_DEFAULT_MAX_TILE = 192
# Block width of the loop-free band for symbolic sizes (see _band_in_blocks).
_BLOCK = 16


def _check_inputs(left: Tensor, right: Tensor, max_displacement: int) -> None:
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(
            "correlation_1d expects left and right of the same shape [B, C, H, W], "
            f"got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    int_parameter("correlation_1d", "max_displacement", max_displacement, at_least=0)


def _auto_tile_width(rows: int, width: int, max_displacement: int) -> int:
    # Largest tile T with rows * T * (T + 2D) <= budget, capped at the CPU sweet spot.
    d = max_displacement
    budget_per_row = _DEFAULT_TILE_ELEMENTS / max(rows, 1)
    tile = int(-d + math.sqrt(d * d + budget_per_row))
    return max(1, min(width, _DEFAULT_MAX_TILE, tile))


def correlation_1d(
    left: Tensor, right: Tensor, max_displacement: int, *, tile_width: int | None = None
) -> Tensor:
    """Mean-over-channels correlation of ``left`` with ``right`` shifted by ``-D..D`` pixels.

    For every image row the product ``L_row^T R_row`` gives all pairwise dot products at once; the
    ``2D + 1`` diagonals around the main one are the correlation. The row product is computed in
    tiles of ``tile_width`` left columns against ``tile_width + 2D`` zero-padded right columns, and
    the band is read out with a skew (pad every row by one element and re-view), which is a pure
    view/pad chain, so autograd stays cheap. ``left`` is scaled by ``1 / C`` before the product so
    that half-precision accumulations hold means, not sums (no fp16 overflow).

    Args:
        left: left-view features ``[B, C, H, W]``.
        right: right-view features, same shape.
        max_displacement: ``D``; displacements ``-D..D`` are computed (``2D + 1`` channels).
            ``W`` may be smaller than ``2D + 1``; out-of-image matches are 0.
        tile_width: left columns per row-product tile. ``None`` picks one that keeps a tile
            within a fixed memory budget (about 64 MiB in float32).

    Shape:
        - Output: ``[B, 2D + 1, H, W]``, channel ``k`` is displacement ``k - D``
          (left ``x`` against right ``x - (k - D)``), in the promoted dtype of the inputs
          (or the autocast dtype).

    Example:
        >>> left, right = torch.randn(2, 8, 4, 16), torch.randn(2, 8, 4, 16)
        >>> correlation_1d(left, right, 3).shape
        torch.Size([2, 7, 4, 16])
    """
    _check_inputs(left, right, max_displacement)
    if left.dtype != right.dtype:  # the promised promoted dtype (autocast has cast both already)
        dtype = torch.promote_types(left.dtype, right.dtype)
        left, right = left.to(dtype), right.to(dtype)
    batch, channels, height, width = left.shape
    d = max_displacement
    bands = 2 * d + 1
    rows = batch * height
    if tile_width is not None:
        int_parameter("correlation_1d", "tile_width", tile_width, at_least=1)

    # [B*H, W, C] rows; a view for channels_last inputs.
    left_rows = (left * (1.0 / channels)).permute(0, 2, 3, 1).reshape(rows, width, channels)
    right_rows = F.pad(right, (d, d)).permute(0, 2, 3, 1).reshape(rows, width + 2 * d, channels)
    if any(isinstance(size, torch.SymInt) for size in left.shape):
        # Symbolic sizes (torch.export with dynamic shapes): the tile loop and the automatic tile
        # width would specialise them to the example input.
        band = _band_in_blocks(left_rows, right_rows, d)
    else:
        band = _band_in_tiles(left_rows, right_rows, d, tile_width)
    # Band column m is j = i + m, i.e. right x - D + m, displacement D - m: reverse to k = d + D.
    band = band.flip(-1)
    return band.reshape(batch, height, width, bands).permute(0, 3, 1, 2)


def _band_in_tiles(
    left_rows: Tensor, right_rows: Tensor, d: int, tile_width: int | None
) -> Tensor:
    """The band of :func:`correlation_1d`, ``[B*H, W, 2D + 1]`` before the flip, in tiles."""
    rows, width, _ = left_rows.shape
    bands = 2 * d + 1
    if tile_width is None:
        tile_width = _auto_tile_width(rows, width, d)
    tiles = []
    for start in range(0, width, tile_width):
        stop = min(start + tile_width, width)
        span = stop - start
        # products[n, i, j] = left[start + i] . right[start + j - D], j in [0, span + 2D).
        # transpose, not .mT: the legacy ONNX exporter has no aten::mT.
        window = right_rows[:, start : stop + 2 * d].transpose(-2, -1)
        products = torch.matmul(left_rows[:, start:stop], window)
        # Skew: after padding each row by one element, row i of the re-viewed matrix starts at
        # original column i, so its first 2D + 1 entries are the band j = i .. i + 2D.
        skewed = F.pad(products.reshape(rows, -1), (0, span)).reshape(rows, span, span + 2 * d + 1)
        tiles.append(skewed[:, :, :bands])
    return tiles[0] if len(tiles) == 1 else torch.cat(tiles, dim=1)


def _band_in_blocks(left_rows: Tensor, right_rows: Tensor, d: int) -> Tensor:
    """The band of :func:`correlation_1d` with no Python loop over the width, for symbolic sizes:
    left columns in blocks of ``_BLOCK``, each against its ``k * _BLOCK`` right columns in one
    batched product; ``k`` depends on ``D`` only. The width must be a multiple of ``_BLOCK``
    (DispFullNet's 1/4-resolution width is): a padded last block makes export guard on the width.
    Returns ``[B*H, W, 2D + 1]`` before the flip."""
    rows, width, channels = left_rows.shape
    torch._check(width % _BLOCK == 0, lambda: f"width must be a multiple of {_BLOCK} under export")
    blocks = width // _BLOCK
    k = -(-(_BLOCK + 2 * d) // _BLOCK)  # right blocks that cover one window of _BLOCK + 2D
    left_blocks = left_rows.reshape(rows, blocks, _BLOCK, channels)
    # Window j is right columns [j * _BLOCK, (j + k) * _BLOCK): k consecutive blocks.
    right_blocks = F.pad(right_rows, (0, 0, 0, (k - 1) * _BLOCK - 2 * d))
    right_blocks = right_blocks.reshape(rows, blocks + k - 1, _BLOCK, channels)
    windows = torch.cat([right_blocks[:, i : i + blocks] for i in range(k)], dim=2)
    products = torch.matmul(left_blocks, windows.transpose(-2, -1))
    # The skew of correlation_1d, per block; k * _BLOCK >= _BLOCK + 2D keeps the band inside.
    span = k * _BLOCK
    skewed = F.pad(products.reshape(rows, blocks, _BLOCK * span), (0, _BLOCK))
    band = skewed.reshape(rows, blocks, _BLOCK, span + 1)[..., : 2 * d + 1]
    return band.reshape(rows, width, 2 * d + 1)


def correlation_1d_reference(left: Tensor, right: Tensor, max_displacement: int) -> Tensor:
    """Readable per-displacement loop with the same result as :func:`correlation_1d`.

    Args:
        left: left-view features ``[B, C, H, W]``.
        right: right-view features, same shape.
        max_displacement: ``D``; displacements ``-D..D`` are computed.

    Shape:
        - Output: ``[B, 2D + 1, H, W]``, channel ``k`` is displacement ``k - D``.

    Example:
        >>> left, right = torch.randn(1, 4, 2, 8), torch.randn(1, 4, 2, 8)
        >>> torch.allclose(correlation_1d_reference(left, right, 2), correlation_1d(left, right, 2))
        True
    """
    _check_inputs(left, right, max_displacement)
    d_max = max_displacement
    width = left.shape[-1]
    right_padded = F.pad(right, (d_max, d_max))
    out = []
    for d in range(-d_max, d_max + 1):
        # right_padded[..., x + D - d] is right[..., x - d], zero outside the image.
        shifted = right_padded[..., d_max - d : d_max - d + width]
        out.append((left * shifted).mean(dim=1))
    return torch.stack(out, dim=1)
