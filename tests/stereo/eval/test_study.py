"""The reproduction study: the whole pipeline at a toy budget, and its statistics by hand."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from focused_stereo.cli import main
from focused_stereo.errors import ConfigError
from focused_stereo.files import TEMPORARY_PATTERN
from focused_stereo.reproduce import ablation_grid
from focused_stereo.study import _training_seconds, run_study, summarize, t_quantile_975

from focused_loss.functional import DEFAULT_LOGIT_PENALTY as DEFAULT

RUN_KEYS = {"model", "gamma", "logit_penalty", "seed", "epe", "bad1", "bad3", "bad5", "auc_avr",
            "auc_random", "ratio", "lrc_ratio", "saturated", "top5_error_rate", "error_rate",
            "ensemble_epe", "regions", "hard_over_ordinary_confidence", "train_seconds"}


TOY = ["--budget", "quick", "--seeds", "2", "--gamma", "0", "--gamma", "1", "--jobs", "1",
       "--iterations", "2", "--pretrain-iterations", "2", "--test-images", "2", "--no-progress"]


@pytest.fixture(scope="module")
def toy_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert main(["study", *TOY, "--out", str(out)]) == 0
    return out, json.loads((out / "study.json").read_text())


def test_study_file_has_the_schema_and_its_summary_comes_from_the_runs(toy_study):
    out, study = toy_study
    written = json.loads((out / "study.json").read_text())
    assert written["budget"]["name"] == "quick"
    assert written["budget"]["iterations"] == 2 and written["budget"]["pretrain_iterations"] == 2
    assert written["seeds"] == [0, 1]
    models = [(run["model"], run["gamma"], run["logit_penalty"], run["seed"])
              for run in written["runs"]]
    assert sorted(models, key=str) == sorted(
        [(m, g, lam, s) for s in (0, 1)
         for m, g, lam in (("pretrained", None, None), ("baseline", None, None),
                           ("focused", 0.0, DEFAULT), ("focused", 1.0, DEFAULT),
                           ("focused", 1.0, 0.0))], key=str)  # the last: the paper's loss
    for run in written["runs"]:
        assert set(run) == RUN_KEYS
        assert set(run["regions"]) == {"occluded", "textureless", "ordinary"}
        if run["model"] == "focused":
            assert run["ratio"] is not None and run["ensemble_epe"] is not None
            assert 0.0 <= run["saturated"] <= 1.0
        else:
            assert run["ratio"] is None and run["auc_avr"] is None
        assert run["lrc_ratio"] is not None  # LRC is defined for every model
    assert written["summary"] == json.loads(json.dumps(summarize(written["runs"])))
    effect = written["summary"]["logit_penalty_effect"]["focused γ=1, λ=0"]
    assert set(effect) == {"epe", "auc_avr", "ratio", "saturated", "top5_error_rate"}
    provenance = written["provenance"]
    assert provenance["command"] == " ".join(["focused-stereo", "study", *TOY, "--out", str(out)])
    assert set(provenance["versions"]) == {"focused_stereo", "focused_loss", "torch", "python"}
    assert provenance["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert "revision" in provenance
    finetune = provenance["configs"]["finetune"]
    assert finetune["train"]["iterations"] == 2 and finetune["model"]["confidence_hidden"] == 32
    assert provenance["configs"]["pretrain"]["loss"]["name"] == "l1"


def test_interrupted_study_continues_without_training_again(toy_study):
    out, _ = toy_study
    checkpoint = out / "seed1" / "focused-gamma1" / "checkpoints" / "last.pt"
    before = checkpoint.stat().st_mtime_ns
    (out / "seed1" / "eval" / "metrics.json").unlink()  # as if stopped before this evaluation
    again = run_study(out, budget="quick", seeds=2, gammas=(0.0, 1.0), jobs=1, iterations=2,
                      pretrain_iterations=2, test_images=2)
    assert checkpoint.stat().st_mtime_ns == before
    assert (out / "seed1" / "eval" / "metrics.json").exists()
    assert len(again["runs"]) == 10
    # More test scenes: every seed is evaluated again on them (seed 0's metrics.json, on 2
    # scenes, used to be taken as it was).
    wider = run_study(out, budget="quick", seeds=2, gammas=(0.0, 1.0), jobs=1, iterations=2,
                      pretrain_iterations=2, test_images=3)
    for seed in (0, 1):
        metrics = json.loads((out / f"seed{seed}" / "eval" / "metrics.json").read_text())
        assert metrics["num_images"] == 3
    assert wider["budget"]["test_images"] == 3 and len(wider["runs"]) == 10


def _is_running(pid):
    """Whether process ``pid`` exists and has not ended (a zombie has ended)."""
    try:
        return (Path(f"/proc/{pid}") / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _workers_of(pid):
    """The pids of the pool's worker processes of process ``pid``."""
    workers = []
    for entry in Path("/proc").iterdir():
        try:
            parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if parent == pid and b"spawn_main" in (entry / "cmdline").read_bytes():
                workers.append(int(entry.name))
        except (OSError, ValueError, IndexError):  # not a process, or one that ended
            continue
    return workers


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
@pytest.mark.parametrize(("sent", "code"), [
    (signal.SIGINT, 130), (signal.SIGTERM, 143), ("worker killed", 2)])
def test_an_interrupted_study_with_jobs_stops_its_runs_now(tmp_path, sent, code):
    # It waited for the running trainings to finish (--jobs 2: pool.shutdown waits), and on
    # Ctrl-C the workers, in the terminal's process group too, went on to the next queued run.
    # A worker killed from outside (the OOM killer) gave the pool's traceback.
    out = tmp_path / "study"
    process = subprocess.Popen(
        [sys.executable, "-m", "focused_stereo", "study", "--budget", "quick", "--seeds", "2",
         "--gamma", "0", "--jobs", "2", "--iterations", "2", "--pretrain-iterations", "100000",
         "--test-images", "2", "--no-progress", "--out", str(out)],
        stderr=subprocess.PIPE, text=True)
    workers = []
    try:
        logs = [out / f"seed{seed}" / "pretrain" / "log.jsonl" for seed in (0, 1)]
        deadline = time.monotonic() + 180
        while not all(log.exists() and log.stat().st_size for log in logs):  # both training
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        workers = _workers_of(process.pid)
        assert len(workers) == 2
        if sent == "worker killed":
            os.kill(workers[0], signal.SIGKILL)
        else:
            process.send_signal(sent)
        _, err = process.communicate(timeout=30)  # their 100000 steps would take hours
    finally:
        alive = [pid for pid in workers if _is_running(pid)]
        for pid in [process.pid, *alive]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert process.returncode == code, err
    if sent == "worker killed":
        # (after it, CPython's resource tracker may warn of the dead worker's semaphore)
        first = err.splitlines()[0]
        assert first.startswith("focused-stereo study: error: a worker process of the study died")
        assert "the same command continues the study" in first and "Traceback" not in err
    else:
        assert err == "focused-stereo study: interrupted\n"
    assert not alive
    # As an interrupted single-job study: no temporaries; the runs start again when continued.
    assert not [p for p in out.rglob("*") if re.fullmatch(TEMPORARY_PATTERN, p.name)]
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == [
        "config.yaml", "config.yaml", "log.jsonl", "log.jsonl"]


def _runs(epe_focused, epe_baseline, epe_pretrained, ratios):
    runs = []
    for seed, (f, b, p) in enumerate(zip(epe_focused, epe_baseline, epe_pretrained, strict=True)):
        common = {"seed": seed, "bad1": 0.5, "bad3": 0.2, "bad5": 0.1, "regions": {}}
        runs.append({**common, "model": "pretrained", "gamma": None, "epe": p})
        runs.append({**common, "model": "baseline", "gamma": None, "epe": b})
        for gamma, ratio in ratios.items():
            runs.append({**common, "model": "focused", "gamma": gamma, "logit_penalty": DEFAULT,
                         "epe": f,
                         "ratio": ratio[seed], "lrc_ratio": 0.5, "auc_avr": 0.3,
                         "auc_random": 0.5, "top5_error_rate": 0.1, "error_rate": 0.5,
                         "saturated": 0.0, "ensemble_epe": min(f, b) - 0.01})
    return runs


def test_summary_intervals_and_verdicts_by_hand():
    runs = _runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1],
                 {0.0: [0.7, 0.72, 0.71], 1.0: [0.6, 0.61, 0.62]})
    summary = summarize(runs)
    fair = summary["differences"]["fair"]["focused γ=0"]["epe"]
    diffs = [-0.1, -0.11, -0.09]
    mean = sum(diffs) / 3
    std = math.sqrt(sum((d - mean) ** 2 for d in diffs) / 2)
    assert fair["mean"] == pytest.approx(mean)
    assert fair["ci95"][1] == pytest.approx(mean + 4.303 * std / math.sqrt(3))
    verdicts = summary["verdicts"]
    assert verdicts["focused_improves_epe"]["fair"]["focused γ=0"] == "holds"
    assert verdicts["focused_improves_epe"]["paper"]["focused γ=0"] == "undecided"  # all 0
    assert verdicts["gamma0_best_confidence"]["verdict"] == "holds"
    assert verdicts["ensemble_beats_both_members"]["verdict"] == "holds"
    # AUC_avr 0.3 < 0.5, ratios >= LRC's 0.5, top-5 % error rate 0.1 < 0.5
    assert verdicts["confidence_ranks_errors"]["focused γ=0"] == {
        "auc_below_random": True, "ratio_at_least_lrc": True, "top5_below_full_density": True}
    backwards = _runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1], {1.0: [0.6, 0.4, 0.62]})
    backwards[-1].update(auc_avr=0.55, top5_error_rate=0.7)  # seed 2 ranks errors backwards
    assert summarize(backwards)["verdicts"]["confidence_ranks_errors"]["focused γ=1"] == {
        "auc_below_random": False, "ratio_at_least_lrc": False, "top5_below_full_density": False}
    worse = summarize(_runs([2.5, 2.6, 2.55], [2.1, 2.25, 2.3], [2.0, 2.2, 2.1],
                            {0.0: [0.5, 0.52, 0.51], 1.0: [0.6, 0.61, 0.62]}))
    assert worse["verdicts"]["focused_improves_epe"]["paper"]["focused γ=0"] == "does not hold"
    assert worse["verdicts"]["gamma0_best_confidence"]["verdict"] == "does not hold"


def test_model_intervals_penalty_effect_and_a_mixed_gamma0_verdict_by_hand():
    runs = _runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1],
                 {0.0: [0.7, 0.72, 0.71], 1.0: [0.6, 0.61, 0.62], 2.0: [0.7, 0.5, 0.71]})
    # the paper's exact loss at gamma 1, worse by 0.1, 0.05 and 0.2 px
    runs += [{**run, "logit_penalty": 0.0, "epe": run["epe"] + gap}
             for run, gap in zip([r for r in runs if r["gamma"] == 1.0], [0.1, 0.05, 0.2],
                                 strict=True)]
    summary = summarize(runs)
    epe = summary["models"]["focused γ=0"]["epe"]  # 2.0, 2.2, 2.1: mean 2.1, std 0.1
    assert (epe["mean"], epe["std"]) == (pytest.approx(2.1), pytest.approx(0.1))
    assert epe["ci95"] == pytest.approx([2.1 - 4.303 * 0.1 / math.sqrt(3),
                                         2.1 + 4.303 * 0.1 / math.sqrt(3)])
    # the library's default minus the paper's loss: negative where the default is better
    effect = summary["logit_penalty_effect"]["focused γ=1, λ=0"]["epe"]
    assert effect["mean"] == pytest.approx(-0.35 / 3)
    # holds against gamma 1, undecided against gamma 2 (gaps 0, 0.22, 0): undecided in all
    best = summary["verdicts"]["gamma0_best_confidence"]
    assert best["per_gamma"] == {"focused γ=1": "holds", "focused γ=2": "undecided"}
    assert best["verdict"] == "undecided"


def _fair_epe_summary():
    # differences focused - baseline of [-0.3, 0.1, -0.05]: mean -0.0833 (median -0.05), and a
    # 95 % interval that holds 0 on both sides
    return summarize(_runs([2.0, 2.2, 2.1], [2.3, 2.1, 2.15], [2.0, 2.2, 2.1],
                           {0.0: [0.7, 0.72, 0.71]}))


def test_summary_of_incomplete_or_non_finite_runs_is_undecided_not_an_error():
    runs = _runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1], {0.0: [0.7, 0.72, 0.71]})
    focused = [r for r in runs if r["model"] == "focused"]
    focused[1]["epe"] = math.nan  # a diverged evaluation
    for run in focused:
        run["ensemble_epe"] = None  # no ensemble evaluated
    summary = summarize(runs)
    assert math.isnan(summary["differences"]["fair"]["focused γ=0"]["epe"]["mean"])
    verdicts = summary["verdicts"]
    assert verdicts["focused_improves_epe"]["fair"]["focused γ=0"] == "undecided"
    assert verdicts["ensemble_beats_both_members"] == {
        "verdict": "undecided", "cases": [], "wins": 0, "of": 0}
    focused[0]["lrc_ratio"] = None  # a check that cannot be made is not passed
    assert not summarize(runs)["verdicts"]["confidence_ranks_errors"]["focused γ=0"][
        "ratio_at_least_lrc"]
    # a seed without its baseline: no paired difference and no ensemble case for it
    without = [r for r in runs if not (r["model"] == "baseline" and r["seed"] == 2)]
    assert summarize(without)["differences"]["fair"]["focused γ=0"]["epe"]["n"] == 2


def test_differences_of_plus_and_minus_infinity_are_undecided_not_an_error():
    # the focused model diverged on seed 0, the baseline on seed 1: differences +inf and -inf
    # (math.fsum raised on them, so that the study wrote no file)
    runs = _runs([math.inf, 2.2, 2.1], [2.1, math.inf, 2.19], [2.0, 2.2, 2.1],
                 {0.0: [0.7, 0.72, 0.71]})
    summary = summarize(runs)
    fair = summary["differences"]["fair"]["focused γ=0"]["epe"]
    assert math.isnan(fair["mean"]) and all(math.isnan(bound) for bound in fair["ci95"])
    assert summary["verdicts"]["focused_improves_epe"]["fair"]["focused γ=0"] == "undecided"
    assert summary["models"]["focused γ=0"]["epe"]["mean"] == math.inf


def test_a_gamma_given_twice_is_refused_before_any_training(tmp_path):
    with pytest.raises(ConfigError, match="gamma 1 is given twice"):
        run_study(tmp_path, seeds=2, gammas=(0.0, 1.0, 1.0))
    with pytest.raises(ConfigError, match="gamma 0.5 is given twice"):
        run_study(tmp_path, seeds=2, paper_loss_gammas=(0.5, 0.50000001))
    assert not any(tmp_path.iterdir())
    with pytest.raises(ConfigError, match="gamma 2 is given twice"):  # reproduce's grid too
        ablation_grid([2.0, 0.0, 2.0])


def test_training_seconds_sum_each_process_of_a_run(tmp_path):
    # one process logged step 2 after 4 s and step 4 after 5 s (slow first steps), then was
    # killed; a second resumed from the checkpoint of step 2 (the resume cut the record of step
    # 4 from the log) and ran to step 8 in 2 s
    records = [{"kind": "train", "step": 2, "steps_per_s": 0.5},
               {"kind": "val", "step": 2, "epe": 1.0},
               {"kind": "resume", "step": 2},
               {"kind": "train", "step": 6, "steps_per_s": 4.0},
               {"kind": "train", "step": 8, "steps_per_s": 3.0}]
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in records))
    assert _training_seconds(log) == 4.0 + 2.0


def test_the_centre_of_a_paired_interval_is_the_mean_difference():
    fair = _fair_epe_summary()["differences"]["fair"]["focused γ=0"]["epe"]
    assert fair["mean"] == pytest.approx(-0.25 / 3)
    assert sum(fair["ci95"]) / 2 == pytest.approx(-0.25 / 3)


def test_an_interval_around_zero_is_undecided():
    summary = _fair_epe_summary()
    low, high = summary["differences"]["fair"]["focused γ=0"]["epe"]["ci95"]
    assert low < 0 < high
    assert summary["verdicts"]["focused_improves_epe"]["fair"]["focused γ=0"] == "undecided"


def _focused_better_on_every_seed():
    return _runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1], {0.0: [0.7, 0.72, 0.71]})


def test_an_ensemble_between_its_members_does_not_beat_both():
    runs = _focused_better_on_every_seed()
    middle = next(r for r in runs if r["model"] == "focused" and r["seed"] == 1)
    middle["ensemble_epe"] = 2.25  # worse than the focused model (2.2), better than the baseline
    verdict = summarize(runs)["verdicts"]["ensemble_beats_both_members"]
    assert [case["beats_both"] for case in verdict["cases"]] == [True, False, True]
    assert (verdict["verdict"], verdict["wins"], verdict["of"]) == ("does not hold", 2, 3)


def test_an_ensemble_that_ties_a_member_does_not_beat_it():
    runs = _focused_better_on_every_seed()
    tied = next(r for r in runs if r["model"] == "focused" and r["seed"] == 0)
    tied["ensemble_epe"] = tied["epe"]
    verdict = summarize(runs)["verdicts"]["ensemble_beats_both_members"]
    assert [case["beats_both"] for case in verdict["cases"]] == [False, True, True]


def test_summary_refuses_two_runs_of_one_model_and_seed():
    runs = _focused_better_on_every_seed()
    again = dict(next(r for r in runs if r["model"] == "baseline" and r["seed"] == 2), epe=9.0)
    with pytest.raises(ValueError, match="two runs of baseline with seed 2"):
        summarize([*runs, again])


def test_an_ensemble_with_a_nan_member_is_not_counted_as_beating_it():
    runs = _focused_better_on_every_seed()
    next(r for r in runs if r["model"] == "baseline" and r["seed"] == 1)["epe"] = math.nan
    next(r for r in runs if r["model"] == "focused" and r["seed"] == 2)["epe"] = math.nan
    verdict = summarize(runs)["verdicts"]["ensemble_beats_both_members"]
    assert [case["beats_both"] for case in verdict["cases"]] == [True, False, False]
    assert (verdict["verdict"], verdict["wins"], verdict["of"]) == ("does not hold", 1, 3)


def test_ratio_at_least_lrc_compares_the_models_ratio_with_the_lrc_ratio():
    runs = _focused_better_on_every_seed()
    ranks = summarize(runs)["verdicts"]["confidence_ranks_errors"]["focused γ=0"]
    assert ranks["ratio_at_least_lrc"] is True  # ratios 0.7-0.72 >= LRC's 0.5
    for run in runs:
        if run["model"] == "focused":
            run["lrc_ratio"] = 0.7  # equal to the model's ratio for seed 0: at least it
    ranks = summarize(runs)["verdicts"]["confidence_ranks_errors"]["focused γ=0"]
    assert ranks["ratio_at_least_lrc"] is True
    for run in runs:
        if run["model"] == "focused":
            run["lrc_ratio"] = 0.71  # above the model's ratio for seed 0
    ranks = summarize(runs)["verdicts"]["confidence_ranks_errors"]["focused γ=0"]
    assert ranks["ratio_at_least_lrc"] is False


@pytest.mark.parametrize(("df", "exact"), [
    (1, 12.706205), (2, 4.302653), (3, 3.182446), (4, 2.776445), (5, 2.570582), (6, 2.446912),
    (7, 2.364624), (8, 2.306004), (9, 2.262157), (10, 2.228139)])
def test_t_quantile_table(df, exact):
    # the table's every entry, 2 seeds (df = 1) included: to its 3 decimals
    assert t_quantile_975(df) == pytest.approx(exact, abs=0.0005)


@pytest.mark.parametrize(("df", "exact"), [(11, 2.200985), (12, 2.178813), (15, 2.131450),
                                           (20, 2.085963), (30, 2.042272), (1000, 1.962339)])
def test_t_quantile(df, exact):
    assert t_quantile_975(2) == 4.303
    assert t_quantile_975(df) == pytest.approx(exact, abs=0.0002)  # as the docstring says


def test_study_needs_two_seeds_and_a_known_budget(tmp_path):
    with pytest.raises(ConfigError, match="at least 2 seeds"):
        run_study(tmp_path, seeds=1)
    with pytest.raises(ConfigError, match="unknown budget"):
        run_study(tmp_path, budget="huge")
    assert main(["study", "--seeds", "1", "--out", str(tmp_path)]) == 2


def test_a_ratio_gap_around_zero_leaves_gamma0_best_confidence_undecided():
    # gamma 0 - gamma 1 ratios [0.1, -0.11, 0.09]: an interval that holds 0
    summary = summarize(_runs([2.0, 2.2, 2.1], [2.1, 2.31, 2.19], [2.0, 2.2, 2.1],
                              {0.0: [0.7, 0.5, 0.71], 1.0: [0.6, 0.61, 0.62]}))
    verdict = summary["verdicts"]["gamma0_best_confidence"]
    low, high = verdict["ratio_difference"]["focused γ=1"]["ci95"]
    assert low < 0 < high
    assert verdict["per_gamma"] == {"focused γ=1": "undecided"}
    assert verdict["verdict"] == "undecided"
