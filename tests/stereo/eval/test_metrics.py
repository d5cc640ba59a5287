"""Evaluation's disparity metrics come from the core's RegressionEvaluator: the metrics.json
layout ("pooled" entries, "per_image"), KITTI's obj_map as the D1 foreground, one key scheme;
the disjoint region masks, and the confidence metrics' top-5 % error rate and ROC threshold."""

import pytest
import torch
from focused_stereo.data.datasets import StereoSample
from focused_stereo.data.flying_shapes import FlyingShapes
from focused_stereo.errors import ConfigError
from focused_stereo.evaluation.evaluate import (
    REGIONS,
    _metrics,
    _region_masks,
    _region_metrics,
    _Row,
    _update,
    evaluate,
)
from focused_stereo.evaluation.report import _COLUMNS, _KITTI_COLUMNS

from focused_loss.metrics import (
    RegressionEvaluator,
    bad_key,
    optimal_auc,
    oracle_auc,
    regression_metrics,
)

DISPARITY_KEYS = ["epe", "bad1", "bad3", "bad5", "d1_all", "d1_bg", "d1_fg"]


def _evaluated(*images):
    """metrics.json of one row fed ``(prediction, target, valid, obj_map)`` per image."""
    row = _Row("model.pt", {"loss": "l1"}, None, RegressionEvaluator())
    for pred, gt, valid, obj_map in images:
        _update(row, pred, None, gt, valid, obj_map, None)
    return _metrics({"m": row}, dataset_name="d", resolution=None, threshold=1.0,
                    convention="densities", fraction=0.15)


def test_metrics_json_layout_and_d1_split_by_obj_map():
    gt = torch.full((1, 1, 2, 2), 10.0)
    everywhere = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    metrics = _evaluated(
        # three outliers of 5 px; KITTI's obj_map labels the bottom row foreground (> 0)
        (gt + torch.tensor([[[[5.0, 0.0], [5.0, 5.0]]]]), gt, everywhere,
         torch.tensor([[[[0, 0], [2, 1]]]])),
        # no foreground; the bottom row has no ground truth
        (gt + torch.tensor([[[[5.0, 0.0], [9.0, 9.0]]]]), gt,
         torch.tensor([[[[True, True], [False, False]]]]), torch.zeros(1, 1, 2, 2)),
    )
    entry = metrics["models"]["m"]
    assert list(entry)[:7] == DISPARITY_KEYS and list(entry["per_image"]) == DISPARITY_KEYS
    assert metrics["num_images"] == 2
    assert entry["epe"] == pytest.approx(20 / 6)
    assert entry["d1_all"] == pytest.approx(4 / 6)
    assert entry["d1_bg"] == pytest.approx(2 / 4) and entry["d1_fg"] == 1.0
    assert entry["per_image"]["epe"] == pytest.approx((15 / 4 + 5 / 2) / 2)
    assert entry["per_image"]["d1_all"] == pytest.approx((3 / 4 + 1 / 2) / 2)
    assert entry["per_image"]["d1_fg"] == 1.0  # only the first image has foreground


def test_without_obj_map_there_is_no_bg_fg_split():
    gt = torch.full((1, 1, 3, 3), 50.0)
    entry = _evaluated((gt + 4, gt, torch.ones_like(gt, dtype=torch.bool), None))["models"]["m"]
    assert "d1_bg" not in entry and "d1_bg" not in entry["per_image"]
    assert entry["d1_all"] == 1.0 and entry["bad3"] == 1.0 and entry["bad5"] == 0.0


def test_one_key_scheme_in_core_and_stereo_outputs():
    thresholds = (1.0, 3.0, 5.0)
    gen = torch.Generator().manual_seed(0)
    gt = torch.rand(1, 1, 6, 7, generator=gen) * 100
    pred = gt + torch.randn(1, 1, 6, 7, generator=gen) * 4
    valid = torch.ones_like(gt, dtype=torch.bool)
    core = RegressionEvaluator(thresholds)
    core.update(pred, gt, valid)
    core_keys = [k for k in core.compute() if not k.startswith("num_")]
    entry = _evaluated((pred, gt, valid, None))["models"]["m"]
    stereo_keys = list(entry)[:5]
    assert stereo_keys == ["epe", *(bad_key(t) for t in thresholds), "d1_all"]
    assert core_keys == stereo_keys + [f"{k}_per_image" for k in stereo_keys]
    assert list(regression_metrics(pred, gt, valid, thresholds))[:-1] == stereo_keys[:-1]
    report_keys = {key for _, key in _COLUMNS + _KITTI_COLUMNS}
    assert set(stereo_keys) | {"d1_bg", "d1_fg"} <= report_keys
    for key in stereo_keys:  # the same numbers under the same names
        assert entry[key] == core.compute()[key]
        assert entry["per_image"][key] == core.compute()[f"{key}_per_image"]


def test_region_masks_split_the_valid_pixels_into_disjoint_kinds():
    data = FlyingShapes(size=(32, 64), max_disparity=8.0, length=3)
    sample = next(s for s in data if (s.meta["occluded"] & s.meta["textureless"] & s.valid).any())
    valid = sample.valid[None]
    masks = _region_masks(sample.meta, valid)
    for i, a in enumerate(masks):
        for b in masks[i + 1:]:
            assert not (a & b).any()  # an occluded textureless pixel counts as occluded only
    assert sum(int(m.sum()) for m in masks) == int(valid.sum())
    assert torch.equal(masks[1], sample.meta["textureless"][None] & valid & ~masks[0])


def test_region_metrics_by_hand():
    # rows occluded, textureless, ordinary; columns pixels, summed error, summed confidence
    sums = torch.tensor([[10.0, 5.0, 2.0], [10.0, 10.0, 3.0], [20.0, 4.0, 16.0]],
                        dtype=torch.float64)
    regions = _region_metrics(sums, has_confidence=True)
    assert regions["occluded"] == {"pixels": 10, "epe": 0.5, "mean_confidence": 0.2}
    assert regions["ordinary"] == {"pixels": 20, "epe": 0.2, "mean_confidence": 0.8}
    # hard pixels (occluded or textureless): confidence 5 / 20, against 16 / 20 for the others
    assert regions["hard_over_ordinary_confidence"] == pytest.approx(0.25 / 0.8)
    without = _region_metrics(sums, has_confidence=False)
    assert without["textureless"] == {"pixels": 10, "epe": 1.0, "mean_confidence": None}
    assert without["hard_over_ordinary_confidence"] is None


@pytest.mark.parametrize("empty", [0, 2])  # no hard pixels; no ordinary ones
def test_region_ratio_without_pixels_of_a_kind_is_none(empty):
    # A test set may have no occluded or textureless pixels at all, or nothing but them.
    sums = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [20.0, 4.0, 16.0]],
                        dtype=torch.float64)
    if empty == 2:
        sums = sums.flip(0)
    regions = _region_metrics(sums, has_confidence=True)
    assert regions["hard_over_ordinary_confidence"] is None
    assert regions[REGIONS[empty]] == {"pixels": 0, "epe": None, "mean_confidence": None}


def _stub_evaluation(stub_checkpoints, target, disparity, confidence, **kwargs):
    """evaluate() of one image and one confidence model that predicts ``disparity``."""
    stub_checkpoints({"m.pt": (disparity, confidence)})
    valid = torch.ones_like(target[0], dtype=torch.bool)
    image = torch.zeros(3, *target.shape[-2:])
    dataset = [StereoSample(image, image, target[0], valid, {"name": "s"})]
    return evaluate({"m": "m.pt"}, dataset, device="cpu", progress=False, **kwargs)["models"]["m"]


def _errors_and_confidence():
    # 80 pixels in falling confidence, errors of 0.5 px (right), 2 px (wrong at theta = 1) and
    # 4 px (wrong at theta = 1 and 3): 44 wrong at theta = 1, 20 at theta = 3
    confidence = torch.linspace(1.0, 0.01, 80).reshape(1, 1, 8, 10)
    error = torch.tensor([0.5] * 4 + [2.0] * 4 + [0.5] * 32 + [2.0] * 20 + [4.0] * 20)
    target = torch.full((1, 1, 8, 10), 20.0)
    return target, target + error.reshape(1, 1, 8, 10), confidence


def test_top5_error_rate_is_the_roc_at_density_five_percent(stub_checkpoints):
    target, disparity, confidence = _errors_and_confidence()
    entry = _stub_evaluation(stub_checkpoints, target, disparity, confidence)
    curve = {round(density, 6): rate
             for density, rate in zip(entry["roc"]["densities"], entry["roc"]["error_rate"],
                                      strict=True)}
    assert curve[0.05] == 0.0 and curve[0.1] == 0.5  # the 4 most confident pixels are right
    assert entry["top5_error_rate"] == curve[0.05]


@pytest.mark.parametrize("threshold, bad", [(None, "bad1"), (3.0, "bad3")])
def test_roc_threshold_decides_which_pixels_are_wrong(stub_checkpoints, threshold, bad):
    target, disparity, confidence = _errors_and_confidence()
    extra = {} if threshold is None else {"threshold": threshold}
    entry = _stub_evaluation(stub_checkpoints, target, disparity, confidence, **extra)
    assert entry["bad1"] == pytest.approx(44 / 80) and entry["bad3"] == pytest.approx(20 / 80)
    assert entry["error_rate"] == pytest.approx(entry[bad])
    assert entry["roc"]["error_rate"][-1] == pytest.approx(entry[bad])  # density 1


@pytest.mark.parametrize(("convention", "width"), [("densities", 0.95), ("from_zero", 1.0)])
def test_the_auc_convention_is_the_users_choice(stub_checkpoints, convention, width):
    target, disparity, confidence = _errors_and_confidence()
    tied = _stub_evaluation(stub_checkpoints, target, disparity, torch.full_like(target, 0.5),
                            auc_convention=convention)
    assert tied["auc_avr"] == pytest.approx(width * 44 / 80)  # flat at the error rate
    ranked = _stub_evaluation(stub_checkpoints, target, disparity, confidence,
                              auc_convention=convention)
    # one image: its oracle on the grid, and the paper's closed form over [0, 1]
    assert ranked["auc_opt"] == pytest.approx(oracle_auc(44 / 80, convention=convention))
    assert ranked["auc_opt_closed_form"] == pytest.approx(optimal_auc(44 / 80))
    assert ranked["ratio_closed_form"] == pytest.approx(optimal_auc(44 / 80) / ranked["auc_avr"])
    with pytest.raises(ConfigError, match="AUC convention must be one of densities, from_zero"):
        _stub_evaluation(stub_checkpoints, target, disparity, confidence, auc_convention="trapz")


@pytest.mark.filterwarnings("ignore:.*without a valid pixel skipped:RuntimeWarning")
def test_a_test_set_without_valid_ground_truth_is_a_dataset_error(stub_checkpoints):
    from focused_stereo.errors import DatasetError

    target, disparity, confidence = _errors_and_confidence()
    stub_checkpoints({"m.pt": (disparity, confidence)})
    image = torch.zeros(3, *target.shape[-2:])
    invalid = torch.zeros_like(target[0], dtype=torch.bool)  # e.g. a KITTI map of zeros
    dataset = [StereoSample(image, image, target[0], invalid, {"name": "s"})]
    with pytest.raises(DatasetError, match="none of its 1 test pairs has a valid ground-truth"):
        evaluate({"m": "m.pt"}, dataset, dataset_name="kitti2015", device="cpu", progress=False)


def test_auc_random_is_what_an_uninformative_confidence_scores(stub_checkpoints):
    target, disparity, _ = _errors_and_confidence()
    entry = _stub_evaluation(stub_checkpoints, target, disparity, torch.full_like(target, 0.5))
    # every pixel tied: the curve is flat at 44 / 80 over the grid 0.05, ..., 1 (width 0.95)
    assert entry["auc_avr"] == pytest.approx(0.95 * 44 / 80)
    assert entry["auc_random"] == pytest.approx(entry["auc_avr"])
