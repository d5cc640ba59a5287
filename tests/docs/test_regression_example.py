"""The regression example trains, and its learned confidence ranks errors better than chance."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

EXAMPLE = (Path(__file__).resolve().parents[2] / "examples" / "regression"
           / "heteroscedastic_regression.py")

# The margin leaves room for other platforms while still failing for a confidence that carries
# little information (a random one gives a ratio near 1); measured values are in docs/extending.
MAX_AUSE_RATIO = 0.6


def load_example():
    spec = importlib.util.spec_from_file_location("heteroscedastic_regression", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def results():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny MLP: extra threads only add overhead
    try:
        yield load_example().run(quick=True, seed=0)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("name", ["focused-l1", "focused-l2", "focused-l1-exp", "focused-l1-paper"])
def test_learned_confidence_beats_random_ranking(results, name):
    r = results[name]
    assert r.ause < MAX_AUSE_RATIO * r.ause_random, (r.ause, r.ause_random)
    # The curve must actually fall: keeping the most confident 40% lowers the mean error by a third.
    assert r.curve[12] < 0.67 * r.curve[0], r.curve


def test_logit_penalty_and_exponential_map_keep_ranking_small_errors(results):
    # With the paper's loss the optimum for every error below 1 is c = 1, so those points end up
    # tied at a saturated confidence; the default logit penalty, and an exponential map spanning
    # [0.1, 5], keep ordering them and must do measurably better.
    paper = results["focused-l1-paper"].ause
    assert results["focused-l1"].ause < 0.85 * paper
    assert results["focused-l1-exp"].ause < 0.85 * paper


def test_focused_losses_keep_the_l1_accuracy(results):
    baseline = results["l1"].mae
    for name in ("focused-l1", "focused-l2", "focused-l1-exp", "focused-l1-paper"):
        assert results[name].mae < 1.05 * baseline, (name, results[name].mae, baseline)


def test_main_prints_table_and_writes_figure(tmp_path, capsys, monkeypatch):
    module = load_example()
    monkeypatch.setattr(module, "QUICK", module.Budget(train_size=500, test_size=2000, steps=20,
                                                       batch_size=64))
    threads = torch.get_num_threads()
    try:
        module.main(["--quick", "--out", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert "focused-l1-exp" in out and "AUSE" in out
    figure = tmp_path / "sparsification.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
