"""The documentation's figure script runs and draws the curves it claims to draw."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "make_figures.py"


def load_script():
    spec = importlib.util.spec_from_file_location("make_figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_main_writes_png(tmp_path):
    (path,) = load_script().main(tmp_path / "figures")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000  # two panels with four curves, not an empty canvas


@pytest.mark.parametrize("gamma", [0.0, 1.0])
@pytest.mark.parametrize("error", [0.1, 10.0])
def test_marked_optimum_is_the_minimum_of_the_plotted_curve(error, gamma):
    confidence, loss, c_star, loss_star = load_script().loss_curves(error, gamma)
    step = float(confidence[1] - confidence[0])
    assert abs(float(confidence[loss.argmin()]) - c_star) <= step
    assert loss_star <= float(loss.min()) + 1e-9


def test_paper_values():
    script = load_script()
    assert script.loss_curves(10.0, 1.0)[2] == pytest.approx(25 / 60, abs=1e-4)
    assert script.loss_curves(10.0, 0.0)[2] == 0.0
    assert script.loss_curves(0.1, 0.0)[2] == 1.0
