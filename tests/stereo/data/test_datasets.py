"""Real-layout loaders on tiny fake trees: contents, metadata, collation, and every failure."""

import shutil

import numpy as np
import pytest
import torch
from focused_stereo.data import transforms as T
from focused_stereo.data.datasets import (
    KITTI2015,
    FlyingThings3D,
    Middlebury2014,
    MissingFilesError,
    PairFiles,
    StereoDataset,
    StereoSample,
)
from focused_stereo.data.flying_shapes import FlyingShapes
from focused_stereo.data.io import write_pfm
from PIL import Image
from torch.utils.data import DataLoader, default_collate


def check_sample(sample, height, width):
    assert isinstance(sample, StereoSample)
    left, right, disparity, valid, meta = sample
    assert left.shape == right.shape == (3, height, width)
    assert left.dtype == right.dtype == disparity.dtype == torch.float32
    assert disparity.shape == valid.shape == (1, height, width) and valid.dtype == torch.bool
    assert 0 <= left.min() and left.max() <= 1
    assert (disparity[~valid] == 0).all()
    assert isinstance(meta["name"], str)
    assert all(value is not None for value in meta.values())


# -- FlyingThings3D --------------------------------------------------------------------------------
@pytest.mark.parametrize("render", ["clean", "final"])
def test_flyingthings_loads_published_layout(trees, render):
    root = trees.flyingthings(render=render)
    trees.flyingthings(split="TEST", render=render, sequences=(("C", "0003"),), frames=(9,))
    data = FlyingThings3D(root, split="train", render_pass=render)
    assert len(data) == 4
    assert [data[i].meta["name"] for i in range(4)] == [
        "TRAIN/A/0000/0006",
        "TRAIN/A/0000/0007",
        "TRAIN/B/0001/0006",
        "TRAIN/B/0001/0007",
    ]
    sample = data[2]
    check_sample(sample, 6, 10)
    assert torch.all(sample.disparity == 6.25) and sample.valid.all()
    image = np.asarray(Image.open(root / f"frames_{render}pass/TRAIN/B/0001/right/0006.png"))
    np.testing.assert_allclose(sample.right.permute(1, 2, 0).numpy(), image / 255.0, atol=1e-6)
    test = FlyingThings3D(root, split="test", render_pass=render)
    assert len(test) == 1 and test[0].meta["name"] == "TEST/C/0003/0009"


def test_flyingthings_missing_root_and_pass_print_tree(trees, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist") as info:
        FlyingThings3D(tmp_path / "nowhere")
    assert "frames_cleanpass/" in str(info.value) and "disparity/" in str(info.value)
    trees.flyingthings(render="clean")
    with pytest.raises(FileNotFoundError, match="frames_finalpass"):
        FlyingThings3D(tmp_path, render_pass="final")
    (tmp_path / "frames_cleanpass" / "TEST").mkdir()
    (tmp_path / "disparity" / "TEST").mkdir()
    with pytest.raises(FileNotFoundError, match="no samples found") as info:
        FlyingThings3D(tmp_path, split="test")
    assert "left/0006.png" in str(info.value)


@pytest.mark.parametrize(
    ("dataset", "folder"),
    [("flyingthings", "disparity/TRAIN"), ("kitti", "training/image_3"),
     ("kitti", "training/image_2")],
)
def test_a_folder_left_out_of_a_download_prints_the_tree(trees, tmp_path, dataset, folder):
    # it was a ValueError listing the files it would hold (or the other side's images), no tree
    root = trees.flyingthings() if dataset == "flyingthings" else trees.kitti()
    shutil.rmtree(root / folder)
    cls = FlyingThings3D if dataset == "flyingthings" else KITTI2015
    with pytest.raises(FileNotFoundError, match=f"{folder} does not exist") as info:
        cls(root)
    assert f"Expected layout under {root}:\n{cls.layout}" in str(info.value)


def test_flyingthings_count_and_size_mismatch_name_files(trees, tmp_path):
    root = trees.flyingthings()
    orphan = root / "frames_cleanpass/TRAIN/A/0000/right/0007.png"
    orphan.unlink()
    with pytest.raises(MissingFilesError, match="right/0007.png"):
        FlyingThings3D(root)
    shutil.copy(root / "frames_cleanpass/TRAIN/A/0000/right/0006.png", orphan)
    (root / "disparity/TRAIN/B/0001/left/0006.pfm").unlink()
    with pytest.raises(ValueError, match="B/0001/left/0006.pfm"):
        FlyingThings3D(root)
    write_pfm(root / "disparity/TRAIN/B/0001/left/0006.pfm", np.zeros((5, 10), np.float32))
    data = FlyingThings3D(root)
    with pytest.raises(ValueError, match=r"0006.pfm: 5x10"):
        data[2]


@pytest.mark.parametrize(
    ("dataset", "deleted"),
    [
        ("flyingthings", ["frames_cleanpass/TRAIN/A/0000/left/0007.png",
                          "frames_cleanpass/TRAIN/A/0000/right/0007.png"]),
        ("kitti", ["training/image_2/000001_10.png", "training/image_3/000001_10.png"]),
        ("kitti", ["training/image_2/000001_10.png", "training/image_3/000001_10.png",
                   "training/disp_occ_0/000001_10.png"]),  # obj_map names the sample
        ("middlebury", ["trainingF/Motorcycle/im0.png", "trainingF/Motorcycle/im1.png"]),
    ],
)
def test_a_sample_whose_images_were_deleted_is_refused_not_left_out(trees, dataset, deleted):
    # both images gone, ground truth there: the sample was not listed, the set one pair short
    root, cls = {"flyingthings": (trees.flyingthings, FlyingThings3D),
                 "kitti": (trees.kitti, KITTI2015),
                 "middlebury": (trees.middlebury, Middlebury2014)}[dataset]
    root = root()
    for name in deleted:
        (root / name).unlink()
    with pytest.raises(FileNotFoundError) as info:
        cls(root)
    assert isinstance(info.value, ValueError)  # as a single missing file always was
    assert str(info.value).endswith(f"missing: {', '.join(str(root / n) for n in deleted)}")


def test_bad_arguments(trees):
    root = trees.flyingthings()
    with pytest.raises(ValueError, match="split"):
        FlyingThings3D(root, split="val")
    with pytest.raises(ValueError, match="render_pass"):
        FlyingThings3D(root, render_pass="dirty")
    with pytest.raises(IndexError):
        FlyingThings3D(root)[4]


# -- Middlebury 2014 -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("folder", "resolution", "gt_name"),
    [("trainingF", "F", "disp0.pfm"), ("trainingQ", "Q", "disp0GT.pfm"), ("", "F", "disp0.pfm")],
)
def test_middlebury_layouts_calibration_and_inf(trees, folder, resolution, gt_name):
    root = trees.middlebury(folder=folder, gt_name=gt_name)
    data = Middlebury2014(root, resolution=resolution)
    assert len(data) == 2
    sample = data[1]
    check_sample(sample, 6, 8)
    assert sample.meta["name"] == "Motorcycle"
    assert not sample.valid[0, 0, 0] and sample.disparity[0, 0, 0] == 0  # +inf -> invalid
    assert sample.valid.sum() == 6 * 8 - 1 and torch.all(sample.disparity[sample.valid] == 4.5)
    assert sample.meta["ndisp"] == 33 and sample.meta["doffs"] == 5.5
    calib = data.calibration(1)
    assert (calib.width, calib.height, calib.ndisp, calib.vmax) == (8, 6, 33, 30.5)
    assert calib.cam1[0] == (1000.5, 0.0, 45.75)


def test_middlebury_scene_filter_and_errors(trees, tmp_path):
    root = trees.middlebury()
    assert [s.meta["name"] for s in Middlebury2014(root, scenes=["Motorcycle"])] == ["Motorcycle"]
    with pytest.raises(FileNotFoundError, match="Pipes") as info:
        Middlebury2014(root, scenes=["Pipes"])
    assert "calib.txt" in str(info.value)
    with pytest.raises(FileNotFoundError, match="trainingH"):
        Middlebury2014(root, resolution="H")
    with pytest.raises(ValueError, match="resolution"):
        Middlebury2014(root, resolution="X")
    (root / "trainingF/Motorcycle/disp0.pfm").unlink()
    with pytest.raises(ValueError, match=r"Motorcycle/disp0.pfm \(or disp0GT.pfm\)"):
        Middlebury2014(root)
    (root / "trainingF/Adirondack/im1.png").unlink()
    with pytest.raises(ValueError, match="Adirondack/im1.png"):
        Middlebury2014(root)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds neither trainingF/ nor scene folders\n"):
        Middlebury2014(tmp_path / "empty")


@pytest.mark.parametrize("scenes", [None, ["Motorcycle"]])
def test_a_middlebury_scene_without_im0_is_refused_not_left_out(trees, scenes):
    # it was found by im0.png alone: the scene vanished from the set (or was "not found")
    root = trees.middlebury()
    (root / "trainingF/Motorcycle/im0.png").unlink()
    with pytest.raises(MissingFilesError, match=r"1 files of the listed samples are missing: "
                       r"\S*Motorcycle/im0.png$"):
        Middlebury2014(root, scenes=scenes)


def test_a_middlebury_tree_of_another_resolution_is_named_in_the_error(trees):
    # a MiddEval3 download of the half size only: resolution F finds nothing, and says why
    root = trees.middlebury(folder="trainingH")
    with pytest.raises(FileNotFoundError, match="it holds trainingH: point the root at "
                       ".*trainingH .scene folders directly., or pass Middlebury2014 "
                       "resolution='H' or 'Q'"):
        Middlebury2014(root)
    assert len(Middlebury2014(root, resolution="H")) == len(Middlebury2014(root / "trainingH"))


def test_middlebury_size_mismatch_names_files(trees):
    root = trees.middlebury(scenes=("Adirondack",))
    write_pfm(root / "trainingF/Adirondack/disp0.pfm", np.ones((6, 9), np.float32))
    with pytest.raises(ValueError, match=r"disp0.pfm: 6x9"):
        Middlebury2014(root)[0]


# -- KITTI 2015 ------------------------------------------------------------------------------------
@pytest.mark.parametrize("occ", [True, False])
def test_kitti_training(trees, occ):
    root = trees.kitti()
    Image.fromarray(np.zeros((5, 12, 3), np.uint8)).save(root / "training/image_2/000000_11.png")
    data = KITTI2015(root, occ=occ)
    assert len(data) == 2  # frame 11 is not a sample
    sample = data[1]
    check_sample(sample, 5, 12)
    assert sample.meta["name"] == "000001_10"
    assert not sample.valid[..., 0].any() and sample.valid[..., 1:].all()
    assert torch.all(sample.disparity[..., 1:] == (11.5 if occ else 12.5))
    obj_map = sample.meta["obj_map"]
    assert obj_map.shape == (1, 5, 12) and obj_map.dtype == torch.int64
    assert obj_map.sum() == 2 * 6 and obj_map.max() == 2


def test_kitti_testing_split_has_no_ground_truth(trees):
    root = trees.kitti(split="testing", count=3)
    data = KITTI2015(root, split="testing")
    sample = data[0]
    check_sample(sample, 5, 12)
    assert not sample.valid.any() and not sample.disparity.any()
    assert set(sample.meta) == {"name"}
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:  # the readers' dtypes, not the default one
        assert data[0].disparity.dtype == data[0].left.dtype == torch.float32
    finally:
        torch.set_default_dtype(default)


def test_kitti_errors(trees, tmp_path):
    with pytest.raises(FileNotFoundError, match="image_2") as info:
        KITTI2015(tmp_path)
    assert "disp_occ_0" in str(info.value)
    root = trees.kitti(obj_map=False)
    assert "obj_map" not in KITTI2015(root)[0].meta
    shutil.rmtree(root / "training/disp_noc_0")
    with pytest.raises(FileNotFoundError, match="disp_noc_0"):
        KITTI2015(root, occ=False)
    with pytest.raises(TypeError, match="occ must be True or False, got 'no'"):
        KITTI2015(root, occ="no")  # a true string: it used to read disp_occ_0
    (root / "training/disp_occ_0/000001_10.png").unlink()
    with pytest.raises(ValueError, match="000001_10.png"):
        KITTI2015(root)
    (root / "training/image_3/000000_10.png").unlink()
    with pytest.raises(ValueError, match="image_3/000000_10.png"):
        KITTI2015(root)


# -- base class: collation, transforms, generators ------------------------------------------------
def test_batches_collate(trees):
    root = trees.kitti(count=3)
    batch = next(iter(DataLoader(KITTI2015(root), batch_size=3)))
    left, right, disparity, valid, meta = batch
    assert left.shape == (3, 3, 5, 12) and valid.shape == (3, 1, 5, 12)
    assert meta["name"] == ["000000_10", "000001_10", "000002_10"]
    assert meta["obj_map"].shape == (3, 1, 5, 12)
    middlebury = default_collate([s for s in Middlebury2014(trees.middlebury())])
    assert middlebury.meta["ndisp"].tolist() == [32, 33]


def test_transform_generator_depends_on_seed_index_epoch_only(trees):
    root = trees.flyingthings()
    crop = T.RandomCrop((3, 4))
    data = FlyingThings3D(root, transform=crop, seed=5)
    first = [data[i].left for i in range(4)]
    assert all(torch.equal(data[i].left, first[i]) for i in range(4))
    assert torch.equal(data[3].left, first[3])  # order of access does not matter
    data.set_epoch(1)
    second = [data[i].left for i in range(4)]
    assert any(not torch.equal(a, b) for a, b in zip(first, second, strict=True))
    other_seed = FlyingThings3D(root, transform=crop, seed=6)
    assert any(not torch.equal(other_seed[i].left, first[i]) for i in range(4))
    data.set_epoch(0)
    assert all(torch.equal(data[i].left, first[i]) for i in range(4))


def test_each_dataset_class_draws_its_own_augmentations(trees):
    classes = (StereoDataset, FlyingShapes, FlyingThings3D, Middlebury2014, KITTI2015)
    assert len({cls.stream for cls in classes}) == len(classes)
    things = FlyingThings3D(trees.flyingthings(), seed=3)
    kitti = KITTI2015(trees.kitti(), seed=3)
    assert things.generator(0).initial_seed() != kitti.generator(0).initial_seed()


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_a_bad_seed_is_refused_when_the_dataset_is_made(trees, seed):
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        KITTI2015(trees.kitti(), seed=seed)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        FlyingShapes(length=1, seed=seed)
    assert KITTI2015(trees.kitti(), seed=np.int64(2)).seed == 2


def test_new_dataset_is_a_few_lines(tmp_path):
    class Folder(StereoDataset):
        layout = "<name>_L.png  <name>_R.png  <name>.pfm"

        def index(self):
            lefts, rights = sorted(self.root.glob("*_L.png")), sorted(self.root.glob("*_R.png"))
            pairs = self.match_pairs(lefts, rights, key=lambda p: p.name[:-6])
            return [
                PairFiles(left.name[:-6], left, right, left.with_name(left.name[:-6] + ".pfm"), {})
                for left, right in pairs
            ]

    with pytest.raises(FileNotFoundError, match="_L.png"):
        Folder(tmp_path)
    for name in ("a", "b"):
        for side in "LR":
            Image.fromarray(np.zeros((2, 3, 3), np.uint8)).save(tmp_path / f"{name}_{side}.png")
        write_pfm(tmp_path / f"{name}.pfm", np.full((2, 3), np.inf, np.float32))
    sample = Folder(tmp_path)[1]
    assert sample.meta["name"] == "b" and not sample.valid.any()


def test_middlebury_missing_root_prints_tree(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist") as info:
        Middlebury2014(tmp_path / "MiddEval3")
    assert "im0.png  im1.png  disp0.pfm" in str(info.value)


def test_kitti_obj_map_size_mismatch_names_file(trees):
    root = trees.kitti(count=1)
    Image.fromarray(np.zeros((4, 12), np.uint8)).save(root / "training/obj_map/000000_10.png")
    with pytest.raises(ValueError, match=r"obj_map/000000_10.png: 4x12"):
        KITTI2015(root)[0]


def test_workers_reproduce_the_single_process_samples(trees):
    root = trees.flyingthings()
    data = FlyingThings3D(root, transform=T.Compose([T.RandomCrop((4, 6)), T.PhotometricAugment()]))
    data.set_epoch(3)
    alone = [data[i].left for i in range(4)]
    loader = DataLoader(data, batch_size=1, num_workers=2, shuffle=False)
    for expected, batch in zip(alone, loader, strict=True):
        assert torch.equal(batch.left[0], expected)


# -- ground truth the readers must not turn into targets ------------------------------------------
@pytest.mark.parametrize("dataset", ["flyingthings", "middlebury"])
def test_colour_pfm_is_refused_as_disparity(trees, dataset):
    if dataset == "flyingthings":
        root = trees.flyingthings(sequences=(("A", "0000"),), frames=(6,))
        path, data = root / "disparity/TRAIN/A/0000/left/0006.pfm", FlyingThings3D(root)
    else:
        root = trees.middlebury(scenes=("Adirondack",))
        path, data = root / "trainingF/Adirondack/disp0.pfm", Middlebury2014(root)
    height, width = data[0].left.shape[-2:]
    write_pfm(path, np.ones((3, height, width), np.float32))  # 'PF': once read as channel 0
    with pytest.raises(ValueError, match="must have 1 channel") as info:
        data[0]
    assert str(path) in str(info.value)


@pytest.mark.parametrize("dataset", ["flyingthings", "middlebury"])
def test_negative_and_non_finite_disparities_are_invalid(trees, dataset):
    values = np.array([-1.0, -np.inf, np.nan, np.inf, 0.0, 2.5], np.float32)
    if dataset == "flyingthings":
        root = trees.flyingthings(sequences=(("A", "0000"),), frames=(6,), size=(1, 6))
        write_pfm(root / "disparity/TRAIN/A/0000/left/0006.pfm", values[None])
        data = FlyingThings3D(root)
    else:
        root = trees.middlebury(scenes=("Adirondack",), size=(1, 6))
        write_pfm(root / "trainingF/Adirondack/disp0.pfm", values[None])
        data = Middlebury2014(root)
    sample = data[0]
    assert sample.valid.flatten().tolist() == [False, False, False, False, True, True]
    assert sample.disparity.flatten().tolist() == [0, 0, 0, 0, 0, 2.5]


def test_the_base_invalidates_whatever_a_reader_calls_valid(tmp_path):
    class Negative(StereoDataset):
        def index(self):
            return [PairFiles("a", tmp_path / "l.png", tmp_path / "r.png", tmp_path / "d", {})]

        def read_disparity(self, path):
            return torch.tensor([[[-0.5, 1.0, float("nan")]]]), torch.ones(1, 1, 3, dtype=bool)

    for side in "lr":
        Image.fromarray(np.zeros((1, 3, 3), np.uint8)).save(tmp_path / f"{side}.png")
    (tmp_path / "d").touch()  # every file a sample names must be there
    sample = Negative(tmp_path)[0]
    assert sample.valid.flatten().tolist() == [False, True, False]
    assert sample.disparity.flatten().tolist() == [0, 1, 0]


# -- Middlebury calibration and scene lists -------------------------------------------------------
@pytest.mark.parametrize(("key", "value"), [("width", 9), ("height", 5)])
def test_middlebury_calibration_of_another_size_names_calib(trees, key, value):
    root = trees.middlebury(scenes=("Adirondack",))  # 6x8 images
    calib = root / "trainingF/Adirondack/calib.txt"
    default = {"width": 8, "height": 6}[key]
    calib.write_text(calib.read_text().replace(f"{key}={default}\n", f"{key}={value}\n"))
    with pytest.raises(ValueError, match=f"{key}={value}") as info:
        Middlebury2014(root)[0]
    assert str(calib) in str(info.value) and "im0.png is 8x6" in str(info.value)


def test_middlebury_repeated_scene_is_refused(trees):
    root = trees.middlebury()
    with pytest.raises(ValueError, match="Motorcycle more than once"):
        Middlebury2014(root, scenes=["Motorcycle", "Adirondack", "Motorcycle"])
    # a string is a sequence of letters: it was refused for a repeated 'o' or letters not found
    with pytest.raises(TypeError, match="list of scene names, got the string 'Motorcycle'"):
        Middlebury2014(root, scenes="Motorcycle")


def test_match_pairs_refuses_two_files_with_one_key(tmp_path):
    a, b, c = tmp_path / "a_L.png", tmp_path / "A_L.png", tmp_path / "a_R.png"
    with pytest.raises(ValueError, match="same sample key 'a'") as info:
        StereoDataset.match_pairs([a, b], [c], key=lambda p: p.name[0].lower())
    assert str(a) in str(info.value) and str(b) in str(info.value)
