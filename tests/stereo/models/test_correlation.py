"""The fast 1-D correlation equals the readable loop and has correct gradients."""

import pytest
import torch
from focused_stereo.models.correlation import correlation_1d, correlation_1d_reference

CASES = [
    # (batch, channels, height, width, max_displacement, tile_width)
    (2, 5, 3, 17, 4, None),
    (1, 8, 2, 40, 6, 7),  # several tiles, last one partial
    (2, 3, 2, 11, 3, 1),  # one column per tile
    (1, 4, 3, 5, 6, None),  # W smaller than the 13 displacements
    (1, 2, 1, 1, 2, None),  # single column: only d = 0 is in range
    (1, 6, 2, 9, 0, None),  # D = 0: plain channel mean of the product
    (1, 2, 1, 300, 40, None),  # wide: the automatic tiling splits the row product
]


@pytest.mark.parametrize(("b", "c", "h", "w", "d", "tile"), CASES)
def test_matches_reference(b, c, h, w, d, tile):
    g = torch.Generator().manual_seed(b * 1000 + c * 100 + w)
    left = torch.randn(b, c, h, w, generator=g)
    right = torch.randn(b, c, h, w, generator=g)
    fast = correlation_1d(left, right, d, tile_width=tile)
    reference = correlation_1d_reference(left, right, d)
    assert fast.shape == (b, 2 * d + 1, h, w)
    torch.testing.assert_close(fast, reference, atol=1e-5, rtol=1e-5)


def test_reference_matches_definition():
    g = torch.Generator().manual_seed(0)
    left = torch.randn(1, 3, 2, 6, generator=g, dtype=torch.float64)
    right = torch.randn(1, 3, 2, 6, generator=g, dtype=torch.float64)
    d_max = 2
    out = correlation_1d_reference(left, right, d_max)
    for k in range(2 * d_max + 1):
        d = k - d_max
        for x in range(6):
            expected = (left[..., x] * right[..., x - d]).mean(1) if 0 <= x - d < 6 else 0.0
            torch.testing.assert_close(
                out[:, k, :, x], torch.as_tensor(expected, dtype=torch.float64).expand(1, 2)
            )


def test_sign_convention_positive_disparity():
    # right(x) = left(x + s): left pixel x is found in the right view at x - s, disparity +s.
    g = torch.Generator().manual_seed(1)
    shift, d_max, width = 3, 5, 32
    # Unit-norm features: a vector's dot product with itself beats any other (Cauchy-Schwarz).
    features = torch.nn.functional.normalize(
        torch.randn(1, 16, 4, width + shift, generator=g), dim=1
    )
    left, right = features[..., :width], features[..., shift : shift + width]
    out = correlation_1d(left, right, d_max)
    best = out[..., shift:].argmax(dim=1)  # pixels whose match is inside the right view
    assert torch.equal(best, torch.full_like(best, d_max + shift))


@pytest.mark.parametrize(("w", "d", "tile"), [(7, 2, None), (5, 3, 2), (3, 4, None)])
def test_gradcheck_float64(w, d, tile):
    g = torch.Generator().manual_seed(w)
    left = torch.randn(2, 3, 2, w, generator=g, dtype=torch.float64, requires_grad=True)
    right = torch.randn(2, 3, 2, w, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, b: correlation_1d(a, b, d, tile_width=tile), (left, right)
    )
    assert torch.autograd.gradcheck(lambda a, b: correlation_1d_reference(a, b, d), (left, right))


def test_gradients_match_reference():
    g = torch.Generator().manual_seed(2)
    left = torch.randn(1, 8, 3, 24, generator=g, requires_grad=True)
    right = torch.randn(1, 8, 3, 24, generator=g, requires_grad=True)
    weight = torch.randn(1, 11, 3, 24, generator=g)
    fast = torch.autograd.grad(
        (correlation_1d(left, right, 5, tile_width=10) * weight).sum(), (left, right)
    )
    ref = torch.autograd.grad(
        (correlation_1d_reference(left, right, 5) * weight).sum(), (left, right)
    )
    for a, b in zip(fast, ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_channels_last_and_dtype():
    g = torch.Generator().manual_seed(3)
    left = torch.randn(2, 6, 3, 10, generator=g, dtype=torch.float64)
    right = torch.randn(2, 6, 3, 10, generator=g, dtype=torch.float64)
    expected = correlation_1d_reference(left, right, 3)
    out = correlation_1d(
        left.to(memory_format=torch.channels_last), right.to(memory_format=torch.channels_last), 3
    )
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, expected)


def test_autocast_bfloat16_close():
    g = torch.Generator().manual_seed(4)
    left, right = torch.randn(1, 32, 4, 20, generator=g), torch.randn(1, 32, 4, 20, generator=g)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = correlation_1d(left, right, 4)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(
        out.float(), correlation_1d_reference(left, right, 4), atol=2e-2, rtol=2e-2
    )


def test_bad_inputs():
    x = torch.zeros(1, 2, 3, 4)
    with pytest.raises(ValueError, match="same shape"):
        correlation_1d(x, torch.zeros(1, 2, 3, 5), 2)
    with pytest.raises(ValueError, match="same shape"):
        correlation_1d_reference(x[0], x[0], 2)
    with pytest.raises(ValueError, match="max_displacement"):
        correlation_1d(x, x, -1)
    with pytest.raises(ValueError, match="tile_width"):
        correlation_1d(x, x, 1, tile_width=0)
    # A bool or a fraction would otherwise run as another displacement or fail inside torch.
    for bad in (True, 1.5):
        with pytest.raises(TypeError, match="correlation_1d: max_displacement"):
            correlation_1d(x, x, bad)
        with pytest.raises(TypeError, match="correlation_1d: tile_width"):
            correlation_1d(x, x, 1, tile_width=bad)


@pytest.mark.parametrize(("left", "right"), [(torch.float64, torch.float32),
                                             (torch.bfloat16, torch.float32)])
def test_inputs_of_two_dtypes_give_the_promoted_dtype(left, right):
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(1, 4, 3, 9, generator=generator).to(left)
    b = torch.randn(1, 4, 3, 9, generator=generator).to(right)
    out = correlation_1d(a, b, 2)
    expected = correlation_1d_reference(a, b, 2)
    assert out.dtype == expected.dtype == torch.promote_types(left, right)
    torch.testing.assert_close(out, expected)
