"""Confidence-guided ensemble: exact fraction (ties included), least-confident pixels, per image."""

import pytest
import torch
from focused_stereo.data.datasets import StereoSample
from focused_stereo.evaluation.ensemble import confidence_guided_ensemble, least_confident_mask
from focused_stereo.evaluation.evaluate import evaluate

from focused_loss.metrics import RegressionEvaluator


@pytest.mark.parametrize("fraction, expected", [(0.15, 15), (0.0, 0), (1.0, 100), (0.155, 16)])
def test_exact_count_even_when_every_confidence_ties(fraction, expected):
    confidence = torch.full((2, 1, 10, 10), 0.5)
    mask = least_confident_mask(confidence, fraction)
    assert mask.shape == confidence.shape
    assert mask.reshape(2, -1).sum(1).tolist() == [expected, expected]


def test_replaces_the_least_confident_pixels_of_each_image():
    gen = torch.Generator().manual_seed(0)
    confidence = torch.rand(3, 1, 6, 7, generator=gen)
    disparity = torch.zeros(3, 1, 6, 7)
    fallback = torch.ones(3, 1, 6, 7)
    out = confidence_guided_ensemble(disparity, confidence, fallback, fraction=0.15)
    for i in range(3):
        replaced = out[i] == 1
        assert int(replaced.sum()) == round(0.15 * 42)  # 6.3 -> 6
        assert confidence[i][replaced].max() < confidence[i][~replaced].min()


def test_ties_broken_deterministically_by_pixel_order():
    confidence = torch.tensor([[0.2, 0.1, 0.1, 0.1, 0.9]])
    assert least_confident_mask(confidence, 0.4).tolist() == [[False, True, True, False, False]]


def test_kept_pixels_keep_their_own_disparity():
    disparity = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    confidence = torch.tensor([[[[0.9, 0.2], [0.8, 0.7]]]])
    fallback = torch.full_like(disparity, -1.0)
    out = confidence_guided_ensemble(disparity, confidence, fallback, fraction=0.5)
    assert out.flatten().tolist() == [1.0, -1.0, 3.0, -1.0]


def test_bad_arguments():
    with pytest.raises(ValueError, match="fraction"):
        least_confident_mask(torch.rand(4, 4), 1.5)
    # Two images given as [2, H, W] would be ranked together: 25 % of the pair, not of each.
    for shape in ((2, 4, 4), (1, 2, 4, 4), (4,)):
        with pytest.raises(ValueError, match=r"confidence must be \[B, 1, H, W\]"):
            least_confident_mask(torch.rand(shape), 0.25)
    with pytest.raises(ValueError, match="one shape"):
        confidence_guided_ensemble(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 3),
                                   torch.zeros(1, 1, 2, 2))


def test_evaluated_ensemble_takes_the_baselines_disparity_at_the_least_confident_pixels(
        stub_checkpoints):
    gen = torch.Generator().manual_seed(0)
    target = torch.rand(1, 1, 6, 8, generator=gen) * 20 + 5
    own = target + torch.randn(1, 1, 6, 8, generator=gen) * 3  # the confident model: poor
    confidence = torch.rand(1, 1, 6, 8, generator=gen)
    fallback = target + 0.1  # the baseline: nearly right everywhere
    stub_checkpoints({"focused.pt": (own, confidence), "baseline.pt": (fallback, None)})
    image = torch.zeros(3, 6, 8)
    dataset = [StereoSample(image, image, target[0], torch.ones(1, 6, 8, dtype=torch.bool),
                            {"name": "s"})]
    metrics = evaluate({"g0": "focused.pt"}, dataset, ensemble_with="baseline.pt",
                       ensemble_fraction=0.25, device="cpu", progress=False)["models"]
    expected = RegressionEvaluator()
    expected.update(confidence_guided_ensemble(own, confidence, fallback, fraction=0.25), target,
                    torch.ones_like(target, dtype=torch.bool))
    expected = expected.compute()
    entry = metrics["g0 + ensemble"]
    for key in ("epe", "bad1", "bad3", "bad5", "d1_all"):
        assert entry[key] == pytest.approx(expected[key])
    # a quarter of the pixels come from the baseline: better than the model, worse than the baseline
    assert metrics["baseline"]["epe"] < entry["epe"] < metrics["g0"]["epe"]


@pytest.mark.parametrize("baseline_confidence", [False, True])
def test_a_model_named_like_another_models_ensemble_keeps_its_own_row(stub_checkpoints,
                                                                      baseline_confidence):
    gen = torch.Generator().manual_seed(1)
    target = torch.rand(1, 1, 6, 8, generator=gen) * 20 + 5
    own = target + torch.randn(1, 1, 6, 8, generator=gen) * 3
    other = target + 0.1
    confidence = torch.rand(1, 1, 6, 8, generator=gen)
    stub_checkpoints({"own.pt": (own, confidence),
                      "other.pt": (other, confidence if baseline_confidence else None)})
    image = torch.zeros(3, 6, 8)
    dataset = [StereoSample(image, image, target[0], torch.ones(1, 6, 8, dtype=torch.bool),
                            {"name": "s"})]
    alone = evaluate({"x + ensemble": "own.pt"}, dataset, device="cpu", progress=False)
    both = evaluate({"x + ensemble": "own.pt", "x": "other.pt"}, dataset,
                    ensemble_with="other.pt", device="cpu", progress=False)
    for key in ("epe", "bad1", "auc_avr"):
        assert both["models"]["x + ensemble"][key] == alone["models"]["x + ensemble"][key]
    assert "x + ensemble + ensemble" in both["models"]
