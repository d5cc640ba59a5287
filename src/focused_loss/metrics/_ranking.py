"""Exact "mean over the most confident n pixels" queries, vectorised and tie-aware.

Every curve in this package (ROC error rate, sparsification error) asks the same question: for an
image and a count ``n``, what is the sum of a per-pixel value over the ``n`` most confident valid
pixels? The answer depends on how ties in confidence are broken, which matters because saturated
sigmoids produce large tie groups.

The tie-aware conventions are answered by radix selection instead of a full sort. A first
histogram over coarse, monotone confidence buckets finds the bucket holding the ``n``-th pixel of
every query; only the pixels of those buckets go on. Their confidences are mapped to integer keys
whose order is the float order, and a few histograms over successive digit groups of the key
narrow each query down to its exact tie group (the pixels sharing one confidence value), together
with the pixel count and value sum of everything ranked before it. Each pass is a ``bincount``, so
the cost is linear in the number of pixels, plus histograms of fixed size per image (about 1 MB),
with no data-dependent Python loop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

# Digit widths of the radix passes over the exact keys, most significant first. 11 bits keep each
# histogram at 2048 bins per (image, query) slot, so memory stays small for a batch of images.
_DIGITS_32 = (11, 11, 10)
_DIGITS_64 = (11, 11, 11, 11, 10, 10)
# Coarse buckets of the first pass (see coarse_buckets).
_COARSE_BITS = 16
_NUM_COARSE = 1 << _COARSE_BITS


class TopSplit(NamedTuple):
    """Where the ``n``-th most confident pixel falls, per image and density (``[B, D]``).

    ``ranks``: ``n = round(p N)`` (at least 1). ``count_before`` / ``value_before``: pixels
    ranked strictly above the tie group of the ``n``-th pixel and the sum of their values.
    ``group_count`` / ``group_value``: the same for the tie group itself. ``num_valid`` /
    ``value_total`` (``[B]``): pixels of each image and the sum of their values. All float64.
    """

    ranks: Tensor
    count_before: Tensor
    value_before: Tensor
    group_count: Tensor
    group_value: Tensor
    num_valid: Tensor
    value_total: Tensor


def density_ranks(densities: Tensor, num_valid: Tensor) -> Tensor:
    """``[B, D]`` int64 ranks ``round(p N)``, rounding half up as MATLAB's ``int32()`` in the
    published tools, clamped to ``[1, N]`` (1 for an image without pixels)."""
    total = num_valid.double().unsqueeze(1)
    ranks = torch.floor(densities * total + 0.5).clamp(min=1).minimum(total.clamp(min=1))
    return ranks.to(torch.int64)


def _as_ranked_float(confidence: Tensor) -> Tensor:
    """float32 for float16 / bfloat16 / float32 (widened exactly), else float64 (may alias)."""
    if confidence.dtype in (torch.float16, torch.bfloat16, torch.float32):
        return confidence.float()
    return confidence.double()


def _ordered_bits(x: Tensor) -> Tensor:
    """Bits of float ``x`` that, read as unsigned, sort by *descending* value."""
    bits = x.view(torch.int32 if x.dtype == torch.float32 else torch.int64)
    # A non-negative float with its magnitude bits flipped sorts before every negative float
    # (sign bit set), whose bits already grow with the magnitude.
    return torch.where(bits < 0, bits, bits ^ torch.iinfo(bits.dtype).max)


def descending_keys(confidence: Tensor) -> tuple[Tensor, tuple[int, ...]]:
    """Integer keys whose digits, read most significant first, sort by descending confidence.

    int32 keys (32 digit bits) for float16 / bfloat16 / float32 input, int64 keys (64 bits) for
    anything else (ranked as float64). Equal floats get equal keys (``-0.0`` is ``+0.0``),
    distinct floats distinct keys. Digits are read with ``(key >> shift) & mask``.
    """
    x = _as_ranked_float(confidence) + 0.0  # -0.0 + 0.0 = +0.0
    return _ordered_bits(x), (_DIGITS_32 if x.dtype == torch.float32 else _DIGITS_64)


def coarse_buckets(confidence: Tensor) -> Tensor:
    """Bucket (int32) in ``[0, 2**16)`` per pixel, non-decreasing as the confidence decreases.

    The buckets are the 16 leading bits of the float ``z = 1 - c`` (for ``c >= 0.5``, exact up
    to 2 by Sterbenz' lemma) or ``z = 2 - c`` (below 0.5, so both halves stay apart). Float bits
    resolve magnitudes logarithmically, so buckets are finest as ``c -> 1``, where sigmoid
    confidences crowd. Every step rounds monotonically, so the buckets keep the order.
    """
    z = 1 - _as_ranked_float(confidence)
    z += (z > 0.5).to(z.dtype)
    bits = z.view(torch.int32 if z.dtype == torch.float32 else torch.int64)
    lead = bits >> (bits.element_size() * 8 - _COARSE_BITS)  # signed leading bits
    # Float order as unsigned integers: set the sign bit of non-negative values, flip all bits
    # of negative ones (whose magnitude grows as the value falls).
    lead ^= (lead >> (_COARSE_BITS - 1)).bitwise_or_(1 << (_COARSE_BITS - 1))
    return lead.to(torch.int32)


def _index_dtype(num_rows: int, value_dtype: torch.dtype) -> torch.dtype:
    """The narrowest integer type for the coarse pass's histogram cells: a bool value doubles
    them (one histogram of (cell, value) pairs, see :func:`_histogram`)."""
    cells = num_rows * _NUM_COARSE * (2 if value_dtype == torch.bool else 1)
    return torch.int32 if cells < 2**31 else torch.int64


def _histogram(cell: Tensor, value: Tensor, num_slots: int, radix: int) -> tuple[Tensor, Tensor]:
    size = num_slots * radix
    if value.dtype == torch.bool:  # one integer histogram of (cell, value) pairs, both exact
        pairs = cell * 2
        pairs += value
        pairs = torch.bincount(pairs, minlength=2 * size).view(num_slots, radix, 2)
        return pairs.sum(2), pairs[..., 1].double()
    counts = torch.bincount(cell, minlength=size).view(num_slots, radix)
    # An empty cell gives an int64 bincount even with weights: the sums stay float64.
    sums = torch.bincount(cell, weights=value, minlength=size).to(torch.float64)
    return counts, sums.view(num_slots, radix)


def split_at_densities(
    confidence: Tensor, row: Tensor, value: Tensor, densities: Tensor, num_images: int
) -> TopSplit:
    """Locate the ``round(p N)``-th most confident pixel of every image by radix select.

    Args:
        confidence: [M] floating confidences (higher ranks first).
        row: [M] integer image index of each pixel in ``[0, num_images]``; ``num_images`` marks
            invalid pixels, which are never selected.
        value: [M] summed over selected pixels: bool (counted exactly in integers) or float64.
        densities: [D] float64 in ``(0, 1]``.
        num_images: number of images ``B``.
    """
    num_rows = num_images + 1
    index_dtype = _index_dtype(num_rows, value.dtype)
    device = confidence.device
    # pixels compete only within their slot (initially: their image)
    cell = coarse_buckets(confidence).to(index_dtype)
    cell += row.to(index_dtype) * _NUM_COARSE
    num_slots, radix = num_rows, _NUM_COARSE
    counts, sums = _histogram(cell, value, num_slots, radix)
    num_valid, value_total = counts[:num_images].sum(1), sums[:num_images].sum(1)
    ranks = density_ranks(densities, num_valid).view(-1)
    query_slot = torch.arange(num_images, device=device).repeat_interleave(densities.numel())
    active = torch.arange(ranks.numel(), device=device)  # queries not yet at their tie group
    count_before = torch.zeros(ranks.shape, dtype=torch.int64, device=device)
    value_before = torch.zeros(ranks.shape, dtype=torch.float64, device=device)
    group_count = torch.zeros(ranks.shape, dtype=torch.int64, device=device)
    group_value = torch.zeros(ranks.shape, dtype=torch.float64, device=device)
    key = digits = None
    while True:
        # One search over the histogram cumulated across all slots (non-decreasing): the target
        # of a query is the pixels of earlier slots plus its rank within its own slot.
        flat_cum = counts.view(-1).cumsum(0)
        slot_start = flat_cum.view(num_slots, radix)[:, -1] - counts.sum(1)
        target = slot_start[query_slot] + ranks[active] - count_before[active]
        flat = torch.searchsorted(flat_cum, target.unsqueeze(1)).squeeze(1)
        flat = torch.minimum(flat, (query_slot + 1) * radix - 1)
        group_count[active] = counts.view(-1)[flat]
        group_value[active] = sums.view(-1)[flat]
        count_before[active] += flat_cum[flat] - group_count[active] - slot_start[query_slot]
        value_before[active] += sums.cumsum(1).view(-1)[flat] - group_value[active]
        if digits == ():
            break  # every digit of the exact key is fixed: the group is one confidence value
        # Only pixels in a cell some query landed in matter for the next, finer digit.
        chosen, query_slot = torch.unique(flat, return_inverse=True)
        lookup = torch.full((num_slots * radix,), -1, dtype=cell.dtype, device=device)
        lookup[chosen] = torch.arange(chosen.numel(), dtype=cell.dtype, device=device)
        next_slot = lookup.index_select(0, cell)
        keep = (next_slot >= 0).nonzero().squeeze(1)
        slot, value = next_slot[keep], value[keep]
        num_slots = chosen.numel()
        if key is None:  # after the coarse pass: exact keys of the surviving pixels
            survivors = confidence[keep]
            # A cell holding a single value (a saturated confidence) is its own tie group.
            low = survivors.new_full((num_slots,), math.inf).scatter_reduce(
                0, slot.long(), survivors, "amin")
            high = survivors.new_full((num_slots,), -math.inf).scatter_reduce(
                0, slot.long(), survivors, "amax")
            mixed = low != high
            if not bool(mixed.all()):
                renumber = mixed.cumsum(0) - 1
                open_query = mixed[query_slot]
                active, query_slot = active[open_query], renumber[query_slot[open_query]]
                open_pixel = mixed[slot.long()].nonzero().squeeze(1)
                survivors, value = survivors[open_pixel], value[open_pixel]
                slot = renumber[slot[open_pixel].long()].to(slot.dtype)
                num_slots = int(mixed.sum())
                if num_slots == 0:
                    break
            key, digits = descending_keys(survivors)
            shift = sum(digits)
        else:
            key = key[keep]
        assert digits is not None  # set with the exact keys on the first pass (for mypy)
        width, digits = digits[0], digits[1:]
        shift -= width
        radix = 1 << width
        cell = slot.to(key.dtype) * radix + ((key >> shift) & (radix - 1))
        counts, sums = _histogram(cell, value, num_slots, radix)
    shape = (num_images, densities.numel())
    return TopSplit(ranks.view(shape).double(), count_before.view(shape).double(),
                    value_before.view(shape), group_count.view(shape).double(),
                    group_value.view(shape), num_valid.double(), value_total.double())


def sorted_prefix_sums(
    confidence: Tensor, row: Tensor, value: Tensor, densities: Tensor, num_images: int
) -> tuple[Tensor, Tensor, Tensor]:
    """``(sums [B, D], ranks [B, D], num_valid [B])``: sum of ``value`` over the first
    ``round(p N)`` pixels of each image in a stable descending sort of ``confidence`` (ties keep
    their input order). ``row`` as in :func:`split_at_densities`."""
    value = value.double()
    row = row.long()
    order = torch.sort(confidence, descending=True, stable=True).indices
    order = order[torch.sort(row[order], stable=True).indices]  # group by image, keep the order
    cum = torch.cat([value.new_zeros(1), value[order].cumsum(0)])
    row_count = torch.bincount(row, minlength=num_images + 1)
    num_valid = row_count[:num_images]
    ranks = density_ranks(densities, num_valid)
    start = (row_count.cumsum(0) - row_count)[:num_images].unsqueeze(1)
    return cum[start + ranks] - cum[start], ranks.double(), num_valid.double()
