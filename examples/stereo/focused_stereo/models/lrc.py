"""Left-right consistency: the classical confidence baseline for a stereo network."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from focused_loss._checks import real_parameter
from focused_stereo.models.dispfullnet import Prediction

__all__ = ["left_right_consistency", "right_view_disparity"]


def _disparity(model: nn.Module, left: Tensor, right: Tensor) -> Tensor:
    prediction = model(left, right)
    if not isinstance(prediction, Prediction):
        raise TypeError(
            "left_right_consistency needs a model whose eval-mode output is a Prediction "
            f"(disparity [B, 1, H, W], confidence), got {type(prediction).__name__}"
        )
    return prediction.disparity


def right_view_disparity(model: nn.Module, left: Tensor, right: Tensor) -> Tensor:
    """Disparity of the right view from a left-view model, by the mirrored pair.

    Swapping the views and flipping both horizontally turns the right view into a left view with
    positive disparity: right pixel ``x`` matches left pixel ``x + d_R(x)``.
    """
    mirrored = _disparity(model, right.flip(-1), left.flip(-1))
    return mirrored.flip(-1)


@torch.no_grad()
def left_right_consistency(
    model: nn.Module, left: Tensor, right: Tensor, *, tau: float = 1.0
) -> Tensor:
    r"""Confidence from the agreement of the left- and right-view disparities.

    Two passes of ``model`` (in eval mode, restored afterwards, without gradients): ``d_L`` on the
    pair and ``d_R`` on the mirrored pair (see
    :func:`~focused_stereo.models.lrc.right_view_disparity`). Then

    .. math::

        \mathrm{diff}(x) = |d_L(x) - d_R(x - d_L(x))|, \qquad
        \mathrm{confidence}(x) = \exp(-\mathrm{diff}(x) / \tau),

    with ``d_R`` linearly interpolated along the row. A pixel whose match ``x - d_L(x)`` falls
    outside the right image has no evidence for its disparity and gets confidence 0.

    Args:
        model: any stereo model whose eval-mode call ``model(left, right)`` returns a
            :class:`Prediction` with a positive left-view ``disparity`` ``[B, 1, H, W]``
            (e.g. :class:`DispFullNet`).
        left: left images ``[B, 3, H, W]``.
        right: right images ``[B, 3, H, W]``.
        tau: disparity difference (pixels) at which the confidence falls to ``1 / e``.

    Shape:
        - Output: ``[B, 1, H, W]`` confidence in ``[0, 1]``, higher = more confident.

    Example:
        >>> from focused_stereo.models import DispFullNet
        >>> model = DispFullNet(width=0.125, max_displacement=4)
        >>> left_right_consistency(model, torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)).shape
        torch.Size([1, 1, 32, 48])
    """
    tau = real_parameter("left_right_consistency", "tau", tau, above=0.0)
    was_training = model.training
    model.eval()
    try:
        disparity_left = _disparity(model, left, right)
        disparity_right = right_view_disparity(model, left, right)
    finally:
        model.train(was_training)
    difference, in_view = _warp_difference(disparity_left.float(), disparity_right.float())
    return torch.exp(-difference / tau) * in_view


def _warp_difference(disparity_left: Tensor, disparity_right: Tensor) -> tuple[Tensor, Tensor]:
    """``|d_L(x) - d_R(x - d_L(x))|`` with linear interpolation, and the in-view mask."""
    width = disparity_left.shape[-1]
    x = torch.arange(width, device=disparity_left.device, dtype=disparity_left.dtype)
    source = x - disparity_left
    in_view = (source >= 0) & (source <= width - 1)
    source = source.clamp(0, width - 1)
    lower = source.floor()
    weight = source - lower
    lower_index = lower.long()
    upper_index = (lower_index + 1).clamp(max=width - 1)
    sampled = (1 - weight) * disparity_right.gather(-1, lower_index) + (
        weight * disparity_right.gather(-1, upper_index)
    )
    return (disparity_left - sampled).abs(), in_view.to(disparity_left.dtype)
