"""Regression accuracy over valid pixels: mean absolute error (EPE) and bad-t rates."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor


def check_thresholds(thresholds: Sequence[float]) -> tuple[float, ...]:
    values = tuple(float(t) for t in thresholds)
    if not values or any(not math.isfinite(t) or t < 0 for t in values):
        raise ValueError(f"thresholds must be a non-empty sequence of finite values >= 0, "
                         f"got {thresholds!r}")
    return values


def bad_key(threshold: float) -> str:
    """Result key of the bad-t rate: ``bad_key(3) == "bad3.0"``."""
    return f"bad{float(threshold)}"


def absolute_errors(
    pred: Tensor, target: Tensor, mask: Tensor | None, *, num_images: int
) -> tuple[Tensor, Tensor]:
    """``(|pred - target|, valid)`` as ``[num_images, pixels]``; invalid entries hold 0.

    Valid means ``mask`` (if given) and a finite target, the masking of the losses.
    """
    if not isinstance(pred, Tensor) or not isinstance(target, Tensor):
        raise ValueError("pred and target must be tensors")
    if pred.shape != target.shape:
        raise ValueError(f"pred and target must have the same shape, got {tuple(pred.shape)} "
                         f"and {tuple(target.shape)}")
    if mask is not None and mask.shape != pred.shape:
        raise ValueError(f"mask must have the shape of pred {tuple(pred.shape)}, "
                         f"got {tuple(mask.shape)}")
    if pred.numel() == 0:
        raise ValueError("pred and target are empty")
    valid = torch.isfinite(target)
    if mask is not None:
        valid = valid & mask.to(torch.bool)
    if bool((~torch.isfinite(pred) & valid).any()):
        raise ValueError("pred is not finite at valid pixels")
    error = torch.where(valid, (pred.double() - torch.where(valid, target, 0).double()).abs(), 0)
    return error.reshape(num_images, -1), valid.reshape(num_images, -1)


def regression_metrics(
    pred: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    thresholds: Sequence[float] = (1.0, 3.0, 5.0),
) -> dict[str, float]:
    """EPE and bad-t rates pooled over all valid pixels of the input.

    A pixel is valid where ``mask`` is true (when given) and ``target`` is finite (inf / NaN
    ground truth is "unknown"). ``pred`` must be finite at valid pixels.

    Returns a dict with ``"epe"`` (mean ``|pred - target|``), ``"bad{t}"`` for each threshold
    (fraction of valid pixels with ``|pred - target| > t``, keys ``"bad1.0"``, ``"bad3.0"``,
    ``"bad5.0"`` by default) and ``"num_valid"`` (int). Raises ``ValueError`` when no pixel is
    valid; :class:`~focused_loss.metrics.RegressionEvaluator` skips such images instead.

    Example:
        >>> regression_metrics(torch.tensor([1.0, 2.0, 8.0]), torch.tensor([1.5, 2.0, 4.0]))
        {'epe': 1.5, 'bad1.0': 0.3333333333333333, 'bad3.0': 0.3333333333333333, \
'bad5.0': 0.0, 'num_valid': 3}
    """
    limits = check_thresholds(thresholds)
    error, valid = absolute_errors(pred, target, mask, num_images=1)
    count = int(valid.sum())
    if count == 0:
        raise ValueError("no valid pixel (mask false or target non-finite everywhere)")
    result = {"epe": float(error.sum()) / count}
    for t in limits:
        result[bad_key(t)] = float((error > t).sum()) / count
    result["num_valid"] = count
    return result
