"""Left-right consistency: mirrored second pass, warp, and the exp(-diff / tau) mapping."""

import math

import pytest
import torch
from focused_stereo.models import DispFullNet, Prediction, left_right_consistency
from focused_stereo.models.lrc import right_view_disparity
from torch import nn


class WinnerTakeAll(nn.Module):
    """Per-pixel absolute-difference matching over disparities 0..max_disparity (no learning)."""

    def __init__(self, max_disparity):
        super().__init__()
        self.max_disparity = max_disparity

    def forward(self, left, right):
        width = left.shape[-1]
        padded = nn.functional.pad(right, (self.max_disparity, 0), value=float("inf"))
        costs = [
            (left - padded[..., self.max_disparity - d : self.max_disparity - d + width])
            .abs()
            .sum(1, keepdim=True)
            for d in range(self.max_disparity + 1)
        ]
        return Prediction(torch.cat(costs, 1).argmin(1, keepdim=True).float(), None)


class ConstantFromInput(nn.Module):
    """Disparity 2 + the mean of the left input: distinguishes the two passes."""

    def forward(self, left, right):
        b, _, h, w = left.shape
        return Prediction(2.0 + left.mean().expand(b, 1, h, w), None)


def shifted_pair(shift, height=8, width=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    texture = torch.rand(1, 3, height, width + shift, generator=g)
    # left(x) = right(x - shift): right is the texture from `shift` on.
    return texture[..., :width], texture[..., shift:]


def test_right_view_disparity_from_mirrored_pair():
    left, right = shifted_pair(3)
    d_right = right_view_disparity(WinnerTakeAll(6), left, right)
    # Right pixel x matches left x + 3, except near the right border where x + 3 leaves the image.
    assert torch.equal(d_right[..., :-6], torch.full_like(d_right[..., :-6], 3.0))


def test_consistent_matches_are_confident():
    left, right = shifted_pair(3)
    confidence = left_right_consistency(WinnerTakeAll(6), left, right)
    assert confidence.shape == (1, 1, 8, 40)
    torch.testing.assert_close(confidence[..., 3:-6], torch.ones_like(confidence[..., 3:-6]))
    # The first 3 columns are occluded in the right view: their winner is wrong and inconsistent.
    assert (confidence[..., :3] < 0.5).all()


def test_mapping_of_the_difference():
    left, right = torch.zeros(1, 3, 4, 10), torch.ones(1, 3, 4, 10)
    # Left pass: d_L = 2; mirrored pass sees the ones image as left: d_R = 3; difference 1.
    tau = 0.5
    confidence = left_right_consistency(ConstantFromInput(), left, right, tau=tau)
    torch.testing.assert_close(confidence[..., 2:], torch.full((1, 1, 4, 8), math.exp(-1 / tau)))
    assert (confidence[..., :2] == 0).all()


def test_fractional_disparity_is_interpolated():
    from focused_stereo.models.lrc import _warp_difference

    d_left = torch.full((1, 1, 1, 6), 1.5)
    d_right = torch.arange(6.0).view(1, 1, 1, 6)
    difference, in_view = _warp_difference(d_left, d_right)
    # d_R at x - 1.5 is x - 1.5 by linear interpolation.
    expected = (1.5 - (torch.arange(6.0) - 1.5)).abs()
    torch.testing.assert_close(difference[..., 2:], expected[2:].view(1, 1, 1, 4))
    assert torch.equal(in_view.flatten(), torch.tensor([0.0, 0, 1, 1, 1, 1]))


def test_with_dispfullnet_restores_mode():
    model = DispFullNet(
        width=0.0625, max_displacement=4, generator=torch.Generator().manual_seed(0)
    )
    model.train()
    left, right = shifted_pair(2, height=24, width=36)
    confidence = left_right_consistency(model, left, right)
    assert model.training
    assert confidence.shape == (1, 1, 24, 36)
    assert ((confidence >= 0) & (confidence <= 1)).all()


def test_bad_arguments():
    left, right = shifted_pair(1)
    for tau in (0.0, math.nan):
        with pytest.raises(ValueError, match="left_right_consistency.* tau"):
            left_right_consistency(WinnerTakeAll(2), left, right, tau=tau)

    class NoDisparity(nn.Module):
        def forward(self, left, right):
            return left

    with pytest.raises(TypeError, match="Prediction"):
        left_right_consistency(NoDisparity(), left, right)
