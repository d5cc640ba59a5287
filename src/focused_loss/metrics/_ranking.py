"""Exact "mean over the most confident n pixels" queries, vectorised and tie-aware.

Every curve in this package (ROC error rate, sparsification error) asks the same question: for an
image and a count ``n``, what is the sum of a per-pixel value over the ``n`` most confident valid
pixels? The answer depends on how ties in confidence are broken, which matters because saturated
sigmoids produce large tie groups.

The tie-aware conventions are answered by radix selection instead of a full sort. Confidences are
mapped to integer keys whose order is the float order; a few passes of histograms over
successive digit groups of the key locate, for every query, the exact tie group (pixels sharing
one confidence value) that the ``n``-th pixel belongs to, together with the pixel count and value
sum of everything ranked before it. Each pass is a ``bincount`` over the surviving pixels, so the
cost is linear in the number of pixels, with no data-dependent Python loop.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

# Digit widths of the radix passes, most significant first. 11 bits keep each histogram at 2048
# bins per (image, query) slot, so memory stays small even for a batch of many images.
_DIGITS_32 = (11, 11, 10)
_DIGITS_64 = (11, 11, 11, 11, 10, 10)


class TopSplit(NamedTuple):
    """Where the ``n``-th most confident pixel falls, per query.

    ``count_before`` / ``value_before``: pixels ranked strictly above the tie group of the
    ``n``-th pixel and the sum of their values. ``group_count`` / ``group_value``: the same for
    the tie group itself. All float64 of the query shape.
    """

    count_before: Tensor
    value_before: Tensor
    group_count: Tensor
    group_value: Tensor


def descending_keys(confidence: Tensor) -> tuple[Tensor, tuple[int, ...]]:
    """Integer keys whose digits, read most significant first, sort by descending confidence.

    Returns int32 keys with 32 bits of digits for float16 / bfloat16 / float32 input (widened
    exactly) and int64 keys with 64 bits for anything else (ranked as float64). Equal floats get
    equal keys (``-0.0`` is folded into ``+0.0``), distinct floats distinct keys. Digits are
    extracted with ``(key >> shift) & mask``, i.e. the key's bits are read as unsigned.
    """
    if confidence.dtype in (torch.float16, torch.bfloat16, torch.float32):
        bits, digits = (confidence.float() + 0.0).view(torch.int32), _DIGITS_32
    else:
        bits, digits = (confidence.double() + 0.0).view(torch.int64), _DIGITS_64
    magnitude = torch.iinfo(bits.dtype).max
    # Read as unsigned: a non-negative float with its magnitude bits flipped sorts before every
    # negative float (sign bit set), whose bits already grow with the magnitude.
    return torch.where(bits < 0, bits, bits ^ magnitude), digits


def split_at_ranks(
    key: Tensor,
    digits: tuple[int, ...],
    row: Tensor,
    value: Tensor,
    ranks: Tensor,
    query_row: Tensor,
    num_rows: int,
) -> TopSplit:
    """Locate rank ``ranks[q]`` (1-based, among pixels of row ``query_row[q]``) by radix select.

    Args:
        key: [M] keys from :func:`descending_keys`.
        digits: digit widths of ``key``, most significant first.
        row: [M] integer image index of each pixel, in ``[0, num_rows)``.
        value: [M] summed over selected pixels: bool (counted exactly in integers) or float64.
        ranks: [Q] int64, ``1 <= ranks[q] <=`` number of pixels in row ``query_row[q]``.
        query_row: [Q] int64.
        num_rows: number of images.
    """
    total_bits = sum(digits)
    binary = value.dtype == torch.bool
    slot = row.to(key.dtype)  # pixels compete only within their slot (initially: their image)
    num_slots = num_rows
    query_slot = query_row
    count_before = torch.zeros(ranks.shape, dtype=torch.int64, device=key.device)
    value_before = torch.zeros(ranks.shape, dtype=torch.float64, device=key.device)
    shift = total_bits
    for width in digits:
        shift -= width
        radix = 1 << width
        cell = slot * radix + ((key >> shift) & (radix - 1))
        size = num_slots * radix
        if binary:  # one integer histogram over (cell, value) pairs gives both sums exactly
            pairs = torch.bincount(cell * 2 + value, minlength=2 * size).view(num_slots, radix, 2)
            counts, sums = pairs.sum(2), pairs[..., 1].double()
        else:
            counts = torch.bincount(cell, minlength=size).view(num_slots, radix)
            sums = torch.bincount(cell, weights=value, minlength=size).view(num_slots, radix)
        cum_counts = counts.cumsum(1)
        cum_sums = sums.cumsum(1)
        wanted = (ranks - count_before).unsqueeze(1)
        digit = torch.searchsorted(cum_counts[query_slot], wanted).squeeze(1).clamp_(max=radix - 1)
        group_count = counts[query_slot, digit]
        group_value = sums[query_slot, digit]
        count_before = count_before + cum_counts[query_slot, digit] - group_count
        value_before = value_before + cum_sums[query_slot, digit] - group_value
        if shift == 0:
            break
        # Only pixels in a cell some query landed in matter for the next, finer digit.
        chosen, query_slot = torch.unique(query_slot * radix + digit, return_inverse=True)
        lookup = torch.full((size,), -1, dtype=key.dtype, device=key.device)
        lookup[chosen] = torch.arange(chosen.numel(), dtype=key.dtype, device=key.device)
        next_slot = lookup.index_select(0, cell)
        keep = (next_slot >= 0).nonzero().squeeze(1)
        slot, key, value = next_slot[keep], key[keep], value[keep]
        num_slots = chosen.numel()
    return TopSplit(count_before.double(), value_before, group_count.double(), group_value)


def sorted_prefix_sums(
    confidence: Tensor, row: Tensor, value: Tensor, ranks: Tensor, query_row: Tensor,
    num_rows: int,
) -> Tensor:
    """Sum of ``value`` over the first ``ranks[q]`` pixels of row ``query_row[q]`` in a stable
    descending sort of ``confidence`` (ties keep their input order)."""
    value = value.double()
    order = torch.sort(confidence, descending=True, stable=True).indices
    order = order[torch.sort(row[order], stable=True).indices]  # group by image, keep the order
    cum = torch.cat([value.new_zeros(1), value[order].cumsum(0)])
    row_count = torch.bincount(row, minlength=num_rows)
    start = (row_count.cumsum(0) - row_count)[query_row]
    return cum[start + ranks] - cum[start]
