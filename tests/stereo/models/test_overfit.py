"""DispFullNet can fit a tiny synthetic stereo set: the training signal reaches every scale."""

import torch
import torch.nn.functional as F
from focused_stereo.models import DispFullNet

STEPS = 100
REQUIRED_LOSS_DROP = 5.0  # measured ~10x at these settings
WEIGHTS = (1.0, 0.5, 0.25, 0.125, 0.06, 0.03, 0.015)


def shifted_texture_pair(generator, height=64, width=128, max_disparity=12):
    """A smooth random texture seen with disparity 4 (background) and 10 (a rectangle)."""
    texture = F.avg_pool2d(
        torch.rand(1, 3, height, width + max_disparity, generator=generator), 3, 1, 1
    )
    disparity = torch.full((1, 1, height, width), 4.0)
    disparity[..., 16:48, 40:90] = 10.0
    right = texture[..., max_disparity : max_disparity + width]
    # left(x) = right(x - d(x)), read from the wider texture so that no pixel is undefined.
    columns = max_disparity + torch.arange(width).view(1, 1, 1, width) - disparity.long()
    left = texture.gather(-1, columns.expand(1, 3, height, width))
    return left, right, disparity


def multiscale_l1(disparities, target):
    # Coarse targets are area averages of the full-resolution one, in input-resolution pixels.
    return sum(
        weight * (d - F.adaptive_avg_pool2d(target, d.shape[-2:])).abs().mean()
        for weight, d in zip(WEIGHTS, disparities, strict=True)
    )


def test_overfits_tiny_set():
    generator = torch.Generator().manual_seed(0)
    pairs = [shifted_texture_pair(generator) for _ in range(2)]
    left, right, target = (torch.cat(parts) for parts in zip(*pairs, strict=True))
    model = DispFullNet(
        width=0.125, max_displacement=4, generator=torch.Generator().manual_seed(0)
    ).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(STEPS):
        loss = multiscale_l1(model(left, right).disparities, target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / REQUIRED_LOSS_DROP, (losses[0], losses[-1])
    with torch.no_grad():
        end_point_error = (model.eval()(left, right).disparity - target).abs().mean()
    assert end_point_error < 1.0
