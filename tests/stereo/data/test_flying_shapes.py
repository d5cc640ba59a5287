"""FlyingShapes: determinism, exact geometry, occlusion and textureless masks, knobs."""

import dataclasses

import numpy as np
import pytest
import torch
from focused_stereo.data import transforms as T
from focused_stereo.data.flying_shapes import (
    ConvexPolygon,
    Difficulty,
    Ellipse,
    FlyingShapes,
    Layer,
    Plane,
    Scene,
    Stripes,
    Texture,
    available_difficulties,
    render_scene,
    resolve_difficulty,
    visible_surface,
)
from torch.utils.data import DataLoader

SIZE = (48, 96)


def grid(scene):
    rows = np.arange(scene.height, dtype=np.float32)
    columns = np.broadcast_to(np.arange(scene.width, dtype=np.float32), (scene.height, scene.width))
    return rows, columns


def no_photometric(scene):
    return dataclasses.replace(scene, right_gain=(1.0, 1.0, 1.0), right_bias=0.0, right_gamma=1.0)


def test_sample_layout_and_ranges():
    data = FlyingShapes("train", length=6, size=SIZE, max_disparity=20, difficulty="hard")
    assert len(data) == 6
    for i in range(len(data)):
        left, right, disparity, valid, meta = data[i]
        assert left.shape == right.shape == (3, *SIZE) and left.dtype == torch.float32
        assert disparity.shape == valid.shape == (1, *SIZE) and valid.all()
        assert 0 < disparity.min() and disparity.max() <= 20
        assert 0 <= left.min() and left.max() <= 1 and 0 <= right.min() and right.max() <= 1
        assert meta["name"] == f"train/{i:06d}"
        for key in ("occluded", "out_of_frame", "textureless"):
            assert meta[key].shape == (1, *SIZE) and meta[key].dtype == torch.bool
        assert not (meta["out_of_frame"] & ~meta["occluded"]).any()


def test_deterministic_in_seed_split_index():
    a = FlyingShapes("train", length=4, size=SIZE, max_disparity=16, seed=3)
    b = FlyingShapes("train", length=4, size=SIZE, max_disparity=16, seed=3)
    later_first = [b[i] for i in (3, 2, 1, 0)][::-1]
    for x, y in zip([a[i] for i in range(4)], later_first, strict=True):
        assert torch.equal(x.left, y.left) and torch.equal(x.right, y.right)
        assert torch.equal(x.disparity, y.disparity)
        assert all(torch.equal(x.meta[k], y.meta[k]) for k in ("occluded", "textureless"))
    test = FlyingShapes("test", length=4, size=SIZE, max_disparity=16, seed=3)
    val = FlyingShapes("val", length=4, size=SIZE, max_disparity=16, seed=3)
    other = FlyingShapes("train", length=4, size=SIZE, max_disparity=16, seed=4)
    for i in range(4):
        assert not torch.equal(a[i].disparity, test[i].disparity)
        assert not torch.equal(val[i].disparity, a[i].disparity)
        assert not torch.equal(val[i].disparity, test[i].disparity)
        assert not torch.equal(a[i].disparity, other[i].disparity)
    assert not torch.equal(a[0].left, a[1].left)
    assert val[0].meta["name"] == "val/000000"


def test_train_and_test_scenes_keep_their_seed_streams():
    # Pinned: a split added later (val) must not move the scenes that runs trained and tested on.
    for split, (a, b, c), layers in (
        ("train", (4.32136326266288, -0.024173637336226662, -0.028044457837057897), 6),
        ("test", (1.761161545125733, 0.009935094212212323, 0.051323007707098176), 5),
    ):
        scene = FlyingShapes(split, length=1, size=SIZE, max_disparity=16, seed=3).scene(0)
        plane = scene.layers[0].plane
        assert (plane.a, plane.b, plane.c) == pytest.approx((a, b, c), rel=1e-9)
        assert len(scene.layers) == layers


def test_transform_varies_with_epoch_not_scene():
    crop = T.Compose([T.RandomCrop((32, 64)), T.PhotometricAugment()])
    data = FlyingShapes("train", length=3, size=SIZE, max_disparity=16, transform=crop)
    first = data[1]
    assert torch.equal(first.left, data[1].left)
    data.set_epoch(1)
    assert not torch.equal(first.left, data[1].left)
    assert first.meta["occluded"].shape == (1, 32, 64)
    batch = next(iter(DataLoader(data, batch_size=3)))
    assert batch.left.shape == (3, 3, 32, 64) and batch.meta["textureless"].shape == (3, 1, 32, 64)
    assert batch.meta["name"] == ["train/000000", "train/000001", "train/000002"]


def test_scene_is_what_load_renders():
    data = FlyingShapes("test", length=2, size=SIZE, max_disparity=16, seed=1)
    scene = data.scene(1)
    sample = render_scene(scene)  # without sensor noise
    rows, columns = grid(scene)
    disparity, _, _ = visible_surface(scene, columns, rows, 0.0, grid=True)
    assert torch.equal(data[1].disparity[0], torch.from_numpy(disparity))
    assert torch.equal(sample.meta["occluded"], data[1].meta["occluded"])
    noise = data[1].left - sample.left
    assert 0.5 * scene.noise_std < noise.std() < 1.5 * scene.noise_std


@pytest.mark.parametrize("index", range(4))
def test_right_view_at_the_disparity_shows_the_same_surface_point(index):
    """Continuous check: each non-occluded left pixel's match sees the same point, same colour."""
    data = FlyingShapes("train", length=4, size=SIZE, max_disparity=24, difficulty="hard")
    scene = no_photometric(data.scene(index))
    sample = render_scene(scene)
    rows, columns = grid(scene)
    disparity, label, _ = visible_surface(scene, columns, rows, 0.0, grid=True)
    match = columns - disparity
    front, label_r, u_r = visible_surface(scene, match, rows, 1.0)
    visible = ~sample.meta["occluded"][0].numpy()
    assert visible.mean() > 0.5
    np.testing.assert_array_equal(label_r[visible], label[visible])
    np.testing.assert_allclose(u_r[visible], columns[visible], atol=2e-3)
    colours = np.empty((3, visible.sum()), np.float32)
    ys = np.broadcast_to(rows[:, None], visible.shape)[visible]
    for k, layer in enumerate(scene.layers):
        pick = label_r[visible] == k
        colours[:, pick] = layer.texture(u_r[visible][pick], ys[pick])
    np.testing.assert_allclose(colours, sample.left.numpy()[:, visible], atol=1e-3)
    hidden = ~visible & ~sample.meta["out_of_frame"][0].numpy()
    assert (front[hidden] > disparity[hidden]).all() and (label_r[hidden] != label[hidden]).all()


def smooth_dataset(noise_std):
    knobs = dataclasses.replace(
        Difficulty.at(1.0),
        noise_std=noise_std,
        photometric=0.0,
        min_texture_scale=16.0,
        repetitive=0.0,
    )
    return FlyingShapes("train", length=3, size=SIZE, max_disparity=24, difficulty=knobs)


def warp_residual(data, index):
    """Left minus the right image bilinearly warped by the GT disparity, on clean pixels."""
    left, right, disparity, _, meta = data[index]
    scene = data.scene(index)
    rows, columns = grid(scene)
    _, label, _ = visible_surface(scene, columns, rows, 0.0, grid=True)
    _, label_right, _ = visible_surface(scene, columns, rows, 1.0, grid=True)
    match = columns - disparity[0].numpy()
    ok = ~meta["occluded"][0].numpy()
    x0 = np.clip(np.floor(match).astype(int), 0, scene.width - 2)
    r = np.arange(scene.height)[:, None]
    # bilinear footprint on one surface: away from depth edges of the right view
    ok &= (label_right[r, x0] == label) & (label_right[r, x0 + 1] == label)
    w = torch.from_numpy((match - x0).astype(np.float32))
    warped = right[:, r, x0] * (1 - w) + right[:, r, x0 + 1] * w
    assert ok.mean() > 0.5
    return (left - warped)[:, torch.from_numpy(ok)]


@pytest.mark.parametrize("index", range(3))
def test_warping_right_by_disparity_reproduces_left(index):
    residual = warp_residual(smooth_dataset(0.0), index)
    assert residual.abs().max() < 0.03  # bilinear interpolation error of smooth textures only


def test_warp_residual_is_at_the_noise_level():
    noise_std = 0.02
    residual = torch.cat([warp_residual(smooth_dataset(noise_std), i) for i in range(3)], 1)
    # two independent noise fields: std sqrt(2) * sigma (slightly less where clipped at 0 or 1)
    assert 0.8 * np.sqrt(2) * noise_std < residual.std() < 1.1 * np.sqrt(2) * noise_std
    assert residual.mean().abs() < 0.01


def test_occlusion_matches_hand_computed_scene():
    flat = Texture((0.2, 0.4, 0.6), (0.9, 0.1, 0.3), (Stripes(0.3, 7.0, 0.0),), (1.0,))
    box = ConvexPolygon(((20.5, 5.5), (40.5, 5.5), (40.5, 20.5), (20.5, 20.5)))
    box = ConvexPolygon(box.vertices[::-1]) if not box.contains(30.0, 10.0) else box
    scene = Scene(
        32, 64, (Layer(Plane(4.0, 0.0, 0.0), flat), Layer(Plane(12.0, 0.0, 0.0), flat, box))
    )
    sample = render_scene(scene)
    y, x = np.mgrid[0:32, 0:64]
    on_box = (x >= 21) & (x <= 40) & (y >= 6) & (y <= 20)
    np.testing.assert_array_equal(sample.disparity[0].numpy(), np.where(on_box, 12.0, 4.0))
    out_of_frame = ~on_box & (x < 4)
    behind_box = ~on_box & (y >= 6) & (y <= 20) & (x - 4 >= 20.5 - 12) & (x - 4 <= 40.5 - 12)
    np.testing.assert_array_equal(sample.meta["out_of_frame"][0].numpy(), out_of_frame)
    np.testing.assert_array_equal(sample.meta["occluded"][0].numpy(), out_of_frame | behind_box)


@pytest.mark.parametrize("index", range(3))
def test_occlusion_agrees_with_forward_splatting(index):
    """Independent algorithm: splat every surface point into the right view, keep the nearest."""
    data = FlyingShapes("train", length=3, size=SIZE, max_disparity=24, difficulty="hard")
    scene = data.scene(index)
    sample = data[index]
    height, width = SIZE
    step = 1 / 16  # right-view bin width
    # surface samples 4x denser than the bins, so that slanted planes (x_r = u - d(u) stretches
    # by up to 1 - b <= 1.5) leave no bin empty
    u = np.arange(-width, 2 * width, step / 4)
    ys = np.arange(height, dtype=np.float64)[:, None]
    bins = int(width / step)
    nearest = np.full((height, bins), -np.inf)
    for layer in scene.layers:
        d = layer.plane(u[None], ys)
        covered = (
            np.ones(d.shape, bool) if layer.shape is None else layer.shape.contains(u[None], ys)
        )
        target = np.floor((u[None] - d) / step).astype(int)
        keep = covered & (target >= 0) & (target < bins)
        rows = np.broadcast_to(np.arange(height)[:, None], d.shape)
        np.maximum.at(nearest, (rows[keep], target[keep]), d[keep])
    disparity = sample.disparity[0].numpy().astype(np.float64)
    match = np.arange(width)[None] - disparity
    out = (match < 0) | (match > width - 1)
    index_r = np.clip(np.floor(match / step).astype(int), 0, bins - 1)
    in_front = nearest[np.arange(height)[:, None], index_r] > disparity + 0.05
    expected = out | in_front
    occluded = sample.meta["occluded"][0].numpy()
    assert occluded.mean() > 0.02
    mismatch = expected != occluded
    assert mismatch.mean() < 0.005, (mismatch.sum(), np.argwhere(mismatch)[:10])


def test_textureless_mask_marks_flat_regions_only():
    background = Texture((0.1, 0.1, 0.1), (0.9, 0.9, 0.9), (Stripes(0.0, 6.0, 0.0),), (1.0,))
    flat = Texture((0.5, 0.3, 0.2), (0.5, 0.3, 0.2))
    disc = Ellipse(48.0, 24.0, 16.0, 14.0, 0.0)
    scene = Scene(
        48, 96, (Layer(Plane(3.0, 0.0, 0.0), background), Layer(Plane(10.0, 0.02, 0.0), flat, disc))
    )
    mask = render_scene(scene).meta["textureless"][0].numpy()
    y, x = np.mgrid[0:48, 0:96]
    # margins wider than the half-diagonal of the 7x7 window
    inner = Ellipse(48.0, 24.0, 10.0, 8.0, 0.0).contains(x, y)
    outer = ~Ellipse(48.0, 24.0, 22.0, 20.0, 0.0).contains(x, y)
    assert mask[inner].all() and not mask[outer].any()


def test_difficulty_knobs_and_errors():
    assert available_difficulties() == ["easy", "medium", "hard"]
    assert resolve_difficulty("easy") == Difficulty.at(0.0) == resolve_difficulty(0)
    hard = resolve_difficulty("hard")
    assert hard.noise_std > Difficulty.at(0.5).noise_std and hard.objects[1] >= 10
    with pytest.raises(ValueError, match="available: easy, medium, hard"):
        resolve_difficulty("brutal")
    with pytest.raises(ValueError, match="level"):
        Difficulty.at(1.5)
    with pytest.raises(ValueError, match="objects"):
        dataclasses.replace(hard, objects=(3, 1))
    for field, value in (
        ("noise_std", float("nan")),  # would render noise-free views
        ("slant", float("nan")),
        ("min_texture_scale", float("inf")),
        ("object_radius", (0.1, float("inf"))),
    ):
        with pytest.raises(ValueError, match=f"{field} must be finite, got"):
            dataclasses.replace(hard, **{field: value})
    with pytest.raises(ValueError, match=r"objects must be integers.*\(2.5, 4\)"):
        dataclasses.replace(hard, objects=(2.5, 4))
    with pytest.raises(ValueError, match="photometric must be in \\[0, 1\\), got 1.5"):
        dataclasses.replace(hard, photometric=1.5)
    none = dataclasses.replace(hard, objects=(0, 0))
    sample = FlyingShapes(length=1, size=SIZE, max_disparity=16, difficulty=none)[0]
    column_steps = sample.disparity[0, :, 1:] - sample.disparity[0, :, :-1]
    assert column_steps.std() < 1e-3  # a single plane: constant gradient, no objects
    for bad in (
        {"split": "validation"},
        {"length": -1},
        {"length": 2.7},  # was truncated to 2
        {"size": (1, 5)},
        {"size": (16.9, 32.5)},  # was truncated to 16x32
        {"size": (16,)},
        {"max_disparity": 0},
        {"seed": -1},
    ):
        with pytest.raises(ValueError):
            FlyingShapes(**{"length": 1, **bad})


def test_sample_indices_are_integers_in_range():
    data = FlyingShapes(length=3, size=(32, 64))
    reference = data[2].left
    for index in (np.int64(2), torch.tensor(2)):  # a NumPy int or a 0-d integer tensor
        assert torch.equal(data[index].left, reference)
    # True would load sample 1, a float index fail deep in the seeding with another message.
    for bad in (True, 1.0, torch.tensor(1.0), "1"):
        with pytest.raises(TypeError, match="FlyingShapes: a sample index must be an int"):
            data[bad]
    for index in (3, -1):
        with pytest.raises(IndexError, match=f"index {index} out of range for 3 samples"):
            data[index]
    with pytest.raises(IndexError, match="index 10 out of range"):
        data.scene(10)  # was the scene of a sample the dataset does not hold
