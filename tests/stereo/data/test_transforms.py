"""Transforms: consistency between views and maps, generator injection, disparity scaling."""

import pytest
import torch
from focused_stereo.data import transforms as T
from focused_stereo.data.datasets import StereoSample
from focused_stereo.data.flying_shapes import FlyingShapes
from hypothesis import given
from hypothesis import strategies as st


def make_sample(height=8, width=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(3, height, width, generator=g)
    right = torch.rand(3, height, width, generator=g)
    disparity = torch.rand(1, height, width, generator=g) * 10 + 1
    valid = torch.rand(1, height, width, generator=g) > 0.3
    disparity = torch.where(valid, disparity, torch.zeros_like(disparity))
    # column index as an integer map tells exactly which input pixel an output pixel came from
    index = torch.arange(height * width).reshape(1, height, width)
    meta = {"name": "s", "index": index, "occluded": ~valid, "ndisp": 64}
    return StereoSample(left, right, disparity, valid, meta)


@pytest.mark.parametrize("transform", [T.RandomCrop, T.Resize])
@pytest.mark.parametrize("size", [(0, 0), (5, 0), (-2, 7), (5.9, 7), (4, 4, 4), (True, 4)])
def test_an_empty_negative_or_fractional_size_is_refused(transform, size):
    with pytest.raises(ValueError, match="size must be a positive"):
        transform(size)


def test_random_crop_same_window_everywhere_and_deterministic():
    sample = make_sample()
    crop = T.RandomCrop((5, 7))
    out = crop(sample, generator=torch.Generator().manual_seed(3))
    index = out.meta["index"]
    top, left = divmod(int(index[0, 0, 0]), 12)
    window = (slice(top, top + 5), slice(left, left + 7))
    assert torch.equal(out.left, sample.left[:, window[0], window[1]])
    assert torch.equal(out.right, sample.right[:, window[0], window[1]])
    assert torch.equal(out.disparity, sample.disparity[:, window[0], window[1]])
    assert torch.equal(out.valid, sample.valid[:, window[0], window[1]])
    # the no-match map gains the pixels whose match left the cropped right view
    match = torch.arange(7) - out.disparity
    assert torch.equal(out.meta["occluded"], ~out.valid | (match < 0) | (match > 6))
    assert out.meta["ndisp"] == 64
    again = crop(sample, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.left, out.left)
    offsets = {
        int(crop(sample, generator=torch.Generator().manual_seed(s)).meta["index"][0, 0, 0])
        for s in range(40)
    }
    assert len(offsets) > 10  # the window moves, covering many of the 4 * 6 positions


def test_random_crop_takes_every_map_from_the_same_moved_window():
    sample = make_sample()
    crop = T.RandomCrop((5, 7))
    offsets = set()
    for seed in range(8):
        out = crop(sample, generator=torch.Generator().manual_seed(seed))
        top, left = divmod(int(out.meta["index"][0, 0, 0]), 12)
        offsets.add((top, left))
        rows, cols = slice(top, top + 5), slice(left, left + 7)
        assert torch.equal(out.left, sample.left[:, rows, cols])
        assert torch.equal(out.right, sample.right[:, rows, cols])
        assert torch.equal(out.disparity, sample.disparity[:, rows, cols])
        assert torch.equal(out.valid, sample.valid[:, rows, cols])
    assert offsets - {(0, 0)}  # at least one window away from the top-left corner


def test_random_crop_marks_matches_that_leave_the_cropped_view_on_flying_shapes():
    sample = FlyingShapes(size=(32, 64), max_disparity=16.0, length=1)[0]
    full_match = torch.arange(64) - sample.disparity
    assert torch.equal(sample.meta["out_of_frame"], (full_match < 0) | (full_match > 63))
    for seed in range(5):
        out = T.RandomCrop((32, 32))(sample, generator=torch.Generator().manual_seed(seed))
        match = torch.arange(32) - out.disparity
        out_of_crop = (match < 0) | (match > 31)
        assert out_of_crop.any()
        assert torch.equal(out.meta["out_of_frame"], out_of_crop)  # the map FlyingShapes would draw
        assert (out.meta["occluded"] >= out_of_crop).all()


def test_random_crop_draws_every_window_position_including_the_last():
    sample = make_sample()  # 8x12: a 5x7 crop has tops 0..3 and lefts 0..5
    seen = set()
    for seed in range(200):
        out = T.RandomCrop((5, 7))(sample, generator=torch.Generator().manual_seed(seed))
        seen.add(divmod(int(out.meta["index"][0, 0, 0]), 12))
    assert {top for top, _ in seen} == set(range(4))
    assert {left for _, left in seen} == set(range(6))


def test_random_crop_constructor_generator_and_errors():
    sample = make_sample()
    a = T.RandomCrop((4, 4), generator=torch.Generator().manual_seed(1))(sample)
    b = T.RandomCrop((4, 4))(sample, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a.left, b.left)
    assert T.RandomCrop((8, 12))(sample).left.shape == (3, 8, 12)
    with pytest.raises(ValueError, match="larger than sample"):
        T.RandomCrop((9, 4))(sample)


def test_photometric_asymmetric_in_range_and_deterministic():
    sample = make_sample()
    same_input = sample._replace(right=sample.left.clone())
    augment = T.PhotometricAugment(noise=0.0)
    out = augment(same_input, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(out.left, out.right)  # the views differ after augmentation
    assert 0 <= out.left.min() and out.right.max() <= 1
    assert torch.equal(out.disparity, sample.disparity) and out.meta is same_input.meta
    again = augment(same_input, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.left, again.left) and torch.equal(out.right, again.right)
    symmetric = T.PhotometricAugment(noise=0.0, asymmetric=False)
    out = symmetric(same_input, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.left, out.right)
    identity = T.PhotometricAugment(brightness=0, contrast=0, gamma=0, colour=0, noise=0)
    torch.testing.assert_close(identity(sample).left, sample.left)


def test_photometric_noise_level_and_errors():
    grey = torch.full((3, 64, 64), 0.5)
    sample = StereoSample(
        grey, grey, torch.zeros(1, 64, 64), torch.ones(1, 64, 64, dtype=bool), {"name": "g"}
    )
    augment = T.PhotometricAugment(brightness=0, contrast=0, gamma=0, colour=0, noise=0.05)
    out = augment(sample, generator=torch.Generator().manual_seed(0))
    assert 0 < (out.left - 0.5).std() <= 0.05
    with pytest.raises(ValueError, match="brightness"):
        T.PhotometricAugment(brightness=1.5)
    for noise in (float("nan"), float("inf"), -1):  # NaN added no noise, inf binarised
        with pytest.raises(ValueError, match=f"noise must be finite and >= 0, got {noise}"):
            T.PhotometricAugment(noise=noise)


@pytest.mark.parametrize("size", [(4, 6), (16, 30), (8, 24)])
def test_resize_scales_disparity_and_never_leaks_invalid(size):
    sample = make_sample()
    out = T.Resize(size)(sample)
    assert out.left.shape == (3, *size) and out.disparity.shape == out.valid.shape == (1, *size)
    source = out.meta["index"][0]  # nearest neighbour: which input pixel each output pixel is
    ratio = size[1] / 12
    expected = sample.disparity[0].flatten()[source] * ratio
    torch.testing.assert_close(out.disparity[0], torch.where(out.valid[0], expected, 0.0))
    assert torch.equal(out.valid[0], sample.valid[0].flatten()[source])
    assert (out.disparity[~out.valid] == 0).all() and (out.disparity[out.valid] > 0).all()
    assert 0 <= out.left.min() and out.left.max() <= 1
    assert out.meta["occluded"].dtype == torch.bool and out.meta["ndisp"] == 64


@pytest.mark.parametrize("size", [(16, 32), (40, 96)])
def test_resize_marks_matches_that_leave_the_resized_view_on_flying_shapes(size):
    sample = FlyingShapes(size=(32, 64), max_disparity=16.0, length=1, difficulty="hard")[0]
    out = T.Resize(size)(sample)
    match = torch.arange(size[1]) - out.disparity
    out_of_frame = (match < 0) | (match > size[1] - 1)
    assert out_of_frame.any()
    assert (out.meta["out_of_frame"] >= out_of_frame).all()
    assert (out.meta["occluded"] >= out.meta["out_of_frame"]).all()
    nearest = T.Resize(size)(sample._replace(meta={"name": "n"}))
    assert torch.equal(out.disparity, nearest.disparity)  # the maps change, not the targets


def test_resize_bilinear_images_and_identity():
    ramp = torch.linspace(0, 1, 12).expand(3, 8, 12).contiguous()
    sample = make_sample()._replace(left=ramp)
    up = T.Resize((8, 24))(sample)
    assert torch.all(up.left[:, :, 1:] >= up.left[:, :, :-1])  # monotone ramp stays monotone
    assert T.Resize((8, 12))(sample) is sample


def test_compose_threads_one_generator():
    sample = make_sample()
    pipeline = T.Compose([T.RandomCrop((6, 6)), T.PhotometricAugment(), T.Resize((3, 3))])
    a = pipeline(sample, generator=torch.Generator().manual_seed(9))
    b = pipeline(sample, generator=torch.Generator().manual_seed(9))
    assert a.left.shape == (3, 3, 3) and torch.equal(a.left, b.left)
    assert torch.equal(a.disparity, b.disparity)


@given(
    shape=st.tuples(st.integers(1, 3), st.integers(1, 130), st.integers(1, 130)),
    multiple=st.sampled_from([1, 8, 64]),
    dtype=st.sampled_from([torch.float32, torch.bool, torch.int64]),
)
def test_pad_to_multiple_round_trip(shape, multiple, dtype):
    x = (torch.rand(shape) * 5).to(dtype)
    padded, info = T.pad_to_multiple(x, multiple)
    height, width = shape[-2:]
    assert padded.shape[-2] % multiple == 0 and padded.shape[-1] % multiple == 0
    assert height <= padded.shape[-2] < height + multiple
    assert width <= padded.shape[-1] < width + multiple
    assert padded.dtype == dtype and info == (height, width)
    assert torch.equal(padded[..., :height, :width], x)  # padding at bottom/right only
    assert torch.equal(T.unpad(padded, info), x)
    if dtype == torch.float32 and padded.shape[-1] > width:
        assert (padded[..., :height, width:] == x[..., -1:]).all()  # replicated border
    if dtype == torch.bool:
        assert not padded[..., height:, :].any() and not padded[..., :, width:].any()


def test_pad_batched_and_errors():
    x = torch.rand(2, 3, 65, 70)
    padded, info = T.pad_to_multiple(x, 64, mode="constant")
    assert padded.shape == (2, 3, 128, 128) and (padded[..., 65:, :] == 0).all()
    assert torch.equal(T.unpad(padded, info), x)
    with pytest.raises(ValueError, match="multiple"):
        T.pad_to_multiple(x, 0)
