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

__all__ = ["correlation_1d", "correlation_1d_reference"]

# Elements of one row-product tile ([rows, tile, tile + 2D]); 2**24 float32 values = 64 MiB.
_DEFAULT_TILE_ELEMENTS = 2**24
# Narrower tiles waste fewer products outside the band, wider ones run fewer, larger matrix
# products. On 2 CPU cores, 1 thread, 192 measured fastest at W = 192 (188 ms against 218 ms for
# 96, fwd+bwd, B=2 C=128 H=96 D=40) and at W = 304 (162 ms against 181 ms).
_DEFAULT_MAX_TILE = 192


def _check_inputs(left: Tensor, right: Tensor, max_displacement: int) -> None:
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(
            "correlation_1d expects left and right of the same shape [B, C, H, W], "
            f"got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    if max_displacement < 0:
        raise ValueError(f"max_displacement must be >= 0, got {max_displacement}")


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
    batch, channels, height, width = left.shape
    d = max_displacement
    bands = 2 * d + 1
    rows = batch * height
    if tile_width is None:
        tile_width = _auto_tile_width(rows, width, d)
    if tile_width < 1:
        raise ValueError(f"tile_width must be >= 1, got {tile_width}")

    # [B*H, W, C] rows; a view for channels_last inputs.
    left_rows = (left * (1.0 / channels)).permute(0, 2, 3, 1).reshape(rows, width, channels)
    right_rows = F.pad(right, (d, d)).permute(0, 2, 3, 1).reshape(rows, width + 2 * d, channels)

    tiles = []
    for start in range(0, width, tile_width):
        stop = min(start + tile_width, width)
        span = stop - start
        # products[n, i, j] = left[start + i] . right[start + j - D], j in [0, span + 2D).
        products = torch.matmul(left_rows[:, start:stop], right_rows[:, start : stop + 2 * d].mT)
        # Skew: after padding each row by one element, row i of the re-viewed matrix starts at
        # original column i, so its first 2D + 1 entries are the band j = i .. i + 2D.
        skewed = F.pad(products.reshape(rows, -1), (0, span)).reshape(rows, span, span + 2 * d + 1)
        tiles.append(skewed[:, :, :bands])
    band = tiles[0] if len(tiles) == 1 else torch.cat(tiles, dim=1)
    # Band column m is j = i + m, i.e. right x - D + m, displacement D - m: reverse to k = d + D.
    band = band.flip(-1)
    return band.reshape(batch, height, width, bands).permute(0, 3, 1, 2)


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
