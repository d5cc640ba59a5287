"""The documentation's figure script runs and draws the curves it claims to draw."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "make_figures.py"


def load_script():
    spec = importlib.util.spec_from_file_location("make_figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_main_writes_pngs_and_the_study_tables(tmp_path):
    script = load_script()
    paths = script.main(tmp_path / "figures")
    assert [p.name for p in paths] == ["loss_vs_confidence.png", "optimal_confidence.png",
                                       "study_default.png", "study_default.rst",
                                       "study_amd_epyc.png", "study_amd_epyc.rst"]
    for path in paths[:3] + paths[4:5]:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(data) > 10_000  # curves drawn, not an empty canvas
    # every verdict of each committed study appears in its page's tables
    for (source, _, tables), table_path in zip(script.STUDIES, (paths[3], paths[5]), strict=True):
        tables_text = table_path.read_text()
        assert table_path.name == tables
        study = json.loads((script.RESULTS / source).read_text())
        verdicts = study["summary"]["verdicts"]
        for protocol in verdicts["focused_improves_epe"].values():
            for verdict in protocol.values():
                assert f"**{verdict}**" in tables_text
        ensemble = verdicts["ensemble_beats_both_members"]
        assert f"in {ensemble['wins']} of {ensemble['of']} cases" in tables_text
        assert "focused γ=1, λ=0" in tables_text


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


def test_optimum_curves_fall_with_error_and_rise_with_gamma():
    errors, curves = load_script().optimum_curves()
    gammas = sorted(curves)
    for gamma in gammas:
        c_star = curves[gamma]
        assert bool((c_star.diff() <= 1e-6).all()), gamma  # a larger error never earns more
        assert float(c_star[0]) == 1.0  # a perfect prediction deserves full confidence
    for low, high in zip(gammas[:-1], gammas[1:], strict=True):
        assert bool((curves[high] >= curves[low] - 1e-6).all()), (low, high)
    # gamma = 0 is the clipped line (a - e) / k of the derivation
    expected = ((5.0 - errors) / 4.0).clamp(0.0, 1.0)
    assert bool(((curves[0.0] - expected).abs() <= 1e-6).all())
