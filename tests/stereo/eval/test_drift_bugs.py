"""Training and evaluation, and the stereo example and the core, share one rule where they drifted.

* ``data.difficulty`` given as a number: evaluation builds the same test scenes as training.
* Validity is ``valid`` and a finite ground truth: infinite ground truth is skipped by evaluation
  as by the core, an image without a valid pixel is skipped with a warning, and an evaluation
  without any valid pixel is a clear error.
"""

import math

import pytest
import torch
from focused_stereo.evaluation.evaluate import _metrics, _region_masks, _Row, _update
from focused_stereo.training.build import build_dataset, build_test_set
from focused_stereo.training.config import load_config

from focused_loss.metrics import ConfidenceEvaluator, RegressionEvaluator, regression_metrics


def test_numeric_difficulty_builds_the_test_set_of_training():
    cfg = load_config(
        "cpu-small", overrides=["data.difficulty=0.5", "data.size=[32, 32]", "data.val_length=2"]
    )
    test_set = build_test_set("flying-shapes", None, cfg)
    assert len(test_set) == 2
    assert test_set.difficulty == build_dataset(cfg, "train").dataset.difficulty


def _row():
    return _Row("model.pt", {}, None, RegressionEvaluator())


def test_infinite_ground_truth_is_skipped_as_by_the_core():
    pred = torch.tensor([[[[1.0, 2.0], [7.0, 9.0]]]])
    gt = torch.tensor([[[[1.5, math.inf], [3.0, 8.5]]]])
    valid = torch.ones_like(gt, dtype=torch.bool)  # a loader that forgot to mask the inf
    row = _row()
    _update(row, pred, None, gt, valid, None, None)
    entry = _metrics({"m": row}, dataset_name="", resolution=None, threshold=1.0,
                     fraction=0.15)["models"]["m"]
    reference = regression_metrics(pred, gt, valid)
    assert reference["epe"] == pytest.approx(5 / 3)  # errors 0.5, 4, 0.5 over 3 pixels
    for key in ("epe", "bad1", "bad3", "bad5"):
        assert entry[key] == pytest.approx(reference[key])
    assert row.disparity.compute()["num_pixels"] == reference["num_valid"] == 3


def test_infinite_ground_truth_is_skipped_by_the_confidence_and_region_metrics_too():
    pred = torch.tensor([[[[1.0, 2.0], [7.0, 9.0]]]])
    gt = torch.tensor([[[[1.5, math.inf], [3.0, 8.5]]]])
    valid = torch.ones_like(gt, dtype=torch.bool)
    occluded = torch.tensor([[[True, True], [False, False]]])
    regions = _region_masks({"occluded": occluded, "textureless": ~occluded}, valid)
    row = _Row("model.pt", {}, "heads", RegressionEvaluator(), ConfidenceEvaluator())
    _update(row, pred, torch.full_like(pred, 0.5), gt, valid, None, regions)
    pixels, error, _ = row.regions.tolist()[0]  # occluded: the inf pixel is not counted
    assert (pixels, error) == (1.0, 0.5)
    assert row.regions[:, :2].tolist() == [[1.0, 0.5], [2.0, 4.5], [0.0, 0.0]]
    assert row.confidence.compute()["num_pixels"] == 3


def test_an_image_without_valid_pixels_is_skipped_with_a_warning():
    gt = torch.full((1, 1, 2, 2), 10.0)
    row = _row()
    with pytest.warns(RuntimeWarning, match="1 image"):
        _update(row, gt + 1, None, gt, torch.zeros_like(gt, dtype=torch.bool), None, None)
    with pytest.raises(RuntimeError, match="no image with a valid pixel"):
        row.disparity.compute()
    _update(row, gt + 2, None, gt, torch.ones_like(gt, dtype=torch.bool), None, None)
    result = row.disparity.compute()
    assert (result["num_images"], result["num_skipped"], result["epe_per_image"]) == (1, 1, 2.0)
