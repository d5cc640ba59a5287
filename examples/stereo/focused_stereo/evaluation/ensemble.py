"""The paper's confidence-guided ensemble: distrust the least-confident pixels of a model.

In each image, the ``fraction`` of pixels with the lowest confidence take the disparity of a
second (baseline) model; all others keep the confident model's own prediction. The selection uses
the prediction alone (no ground truth), as it would at test time.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["confidence_guided_ensemble", "least_confident_mask"]


def least_confident_mask(confidence: Tensor, fraction: float) -> Tensor:
    """Marks exactly ``floor(fraction * H * W + 1/2)`` least-confident pixels of every image
    (the count rounded half up).

    Ties are safe: a saturated sigmoid gives many pixels the very same confidence, and a
    threshold (``c <= quantile``) would take whole tie groups and replace more than asked.
    A stable sort instead ranks equal confidences by pixel index, so the count is exact and
    the choice deterministic.

    Args:
        confidence: ``[B,1,H,W]`` (or ``[1,H,W]`` / ``[H,W]`` for one image), higher = more
            confident.
        fraction: the share of pixels to mark, in ``[0, 1]``.

    Returns:
        A bool tensor of ``confidence``'s shape.

    Example:
        >>> least_confident_mask(torch.tensor([[0.9, 0.1, 0.5, 0.1]]), 0.25).tolist()
        [[False, True, False, False]]
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must lie in [0, 1], got {fraction}")
    shape = tuple(confidence.shape)
    if not (len(shape) == 2 or (len(shape) in (3, 4) and shape[-3] == 1)):
        # [2, H, W] would be ranked as one image, and [B, 2, H, W] pool its two channels.
        raise ValueError(f"confidence must be [B, 1, H, W], [1, H, W] or [H, W], got {shape}")
    per_image = confidence.reshape(confidence.shape[0], -1) if confidence.dim() == 4 \
        else confidence.reshape(1, -1)
    count = int(fraction * per_image.shape[1] + 0.5)
    order = torch.sort(per_image, dim=1, stable=True).indices[:, :count]
    mask = torch.zeros_like(per_image, dtype=torch.bool)
    mask.scatter_(1, order, True)
    return mask.reshape(confidence.shape)


def confidence_guided_ensemble(
    disparity: Tensor, confidence: Tensor, fallback: Tensor, *, fraction: float = 0.15
) -> Tensor:
    """Replaces each image's ``fraction`` least-confident disparities by ``fallback``'s.

    Args:
        disparity: the confident model's prediction, ``[B,1,H,W]``.
        confidence: its confidence, same shape, higher = more confident.
        fallback: the baseline model's prediction, same shape.
        fraction: share of pixels replaced per image (the paper: 0.15).

    Returns:
        The ensembled disparity, ``[B,1,H,W]``.

    Example:
        >>> d, f = torch.zeros(1, 1, 2, 2), torch.ones(1, 1, 2, 2)
        >>> c = torch.tensor([[[[0.9, 0.2], [0.8, 0.7]]]])
        >>> confidence_guided_ensemble(d, c, f, fraction=0.25).flatten().tolist()
        [0.0, 1.0, 0.0, 0.0]
    """
    if not (disparity.shape == confidence.shape == fallback.shape):
        raise ValueError(
            "disparity, confidence and fallback must have one shape, got "
            f"{tuple(disparity.shape)}, {tuple(confidence.shape)}, {tuple(fallback.shape)}"
        )
    return torch.where(least_confident_mask(confidence, fraction), fallback, disparity)
