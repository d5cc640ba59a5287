"""The reproduction study: the paper's claims tested over seeds, on a CPU budget.

For every seed the study pretrains an L1 DispFullNet, fine-tunes from it the L1 baseline and the
focused L1 loss for each gamma (the same steps for all), and evaluates them together with the
pretrained model itself on the same held-out FlyingShapes scenes, with the left-right-consistency
confidence and the confidence-guided ensemble. Two comparisons follow:

* **paper protocol**: focused models against the pretrained model, which got no further training
  (the paper compared its fine-tuned models with the released DispFullNet);
* **fair protocol**: focused models against the L1 baseline fine-tuned for the same steps.

Differences are paired by seed (same pretrained weights, same test scenes), with a two-sided 95 %
Student t interval over seeds. Each claim gets a verdict: "holds" when the interval lies on the
claimed side of 0, "does not hold" when it lies on the other side, "undecided" when it contains 0.

Every run goes into ``out/seed<S>/<model>``; an interrupted study continues where it stopped
(finished runs are resumed, which trains no further). Every seed is evaluated again, so that the
report always follows the current test settings and code.
Independent runs go side by side in ``jobs`` processes of one PyTorch thread each.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import torch

from focused_loss.functional import DEFAULT_LOGIT_PENALTY
from focused_stereo.errors import ConfigError, TrainingError
from focused_stereo.evaluation.evaluate import evaluate
from focused_stereo.files import atomic_write_text
from focused_stereo.provenance import provenance
from focused_stereo.reproduce import CPU_BUDGETS, CpuBudget, GridRun, ablation_grid, gamma_names
from focused_stereo.training.build import build_test_set
from focused_stereo.training.config import TrainConfig, config_to_dict, updated_config
from focused_stereo.training.train import train

__all__ = ["STUDY_GAMMAS", "run_study", "summarize"]

STUDY_GAMMAS = (0.0, 0.5, 1.0, 2.0)
METRICS = ("epe", "bad1", "bad3", "bad5", "auc_avr", "auc_random", "ratio", "lrc_ratio",
           "saturated", "top5_error_rate", "ensemble_epe", "hard_over_ordinary_confidence")
#: The paper's Table 1 (FlyingThings3D): focused models fine-tuned from DispFullNet (EPE 1.6689).
PAPER_TABLE1 = {
    "reference_epe": 1.6689,
    "epe": {0.0: 1.4436, 0.5: 1.4387, 1.0: 1.3945, 2.0: 1.4322, 5.0: 1.4274},
    "ratio": {0.0: 0.2218, 0.5: 0.2003, 1.0: 0.1599, 2.0: 0.1846, 5.0: 0.1509},
}


@dataclass(frozen=True)
class _Task:
    """One training run: where it goes and its configuration."""

    run_dir: Path
    cfg: TrainConfig


def _train_task(task: _Task) -> tuple[str, float]:
    resume = (task.run_dir / "checkpoints" / "last.pt").exists()
    result = train(task.cfg, task.run_dir, resume=resume, progress=False)
    return str(result.checkpoint), _training_seconds(task.run_dir / "log.jsonl")


def _training_seconds(log: Path) -> float:
    """How long the run trained, from its own log, so that a resumed run reports its training
    and not only its resume: the wall time of each process's loop up to its last training
    record, summed over the processes that ran it.

    A record's ``steps_per_s`` is the mean speed since its process started (validation and
    checkpoints included), so steps over speed is the time since that start. Resumes truncate
    the log to their step, so a process's records lie between two ``resume`` records.
    """
    seconds, start, elapsed = 0.0, 0, 0.0
    for line in log.read_text().splitlines():
        entry = json.loads(line)
        if entry.get("kind") == "resume":
            seconds, start, elapsed = seconds + elapsed, entry["step"], 0.0
        elif entry.get("kind") == "train" and entry.get("steps_per_s"):
            elapsed = (entry["step"] - start) / entry["steps_per_s"]
    return round(seconds + elapsed, 1)


# Set in a worker process: SIGTERM came (the study is stopping), a task is running.
_stopping = False
_in_task = False


def _start_worker() -> None:
    """A worker runs one thread, and only the study stops it: Ctrl-C, sent to the terminal's
    whole process group, is left to the study, whose SIGTERM ends the running task as Ctrl-C
    ends a run in one process (its atomic writes remove their temporaries)."""
    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)


def _stop_worker(signum: int, frame: object) -> None:
    global _stopping
    _stopping = True
    if _in_task:  # idle, the worker waits for the pool's word to exit, as it does after one
        raise KeyboardInterrupt


def _in_worker(fn: Callable, *args):
    global _in_task
    if _stopping:  # a task the pool had queued before the study stopped
        raise KeyboardInterrupt
    _in_task = True
    try:
        return fn(*args)
    finally:
        _in_task = False


class _Runner:
    """Runs tasks inline (``jobs == 1``) or in a pool of one-thread processes."""

    # How long the workers get to end their tasks once stopped, before they are killed.
    STOP_SECONDS = 10.0

    def __init__(self, jobs: int) -> None:
        self._pool = None
        if jobs > 1:
            self._pool = ProcessPoolExecutor(
                max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker)

    def submit(self, fn: Callable, *args) -> Future:
        if self._pool is not None:
            return self._pool.submit(_in_worker, fn, *args)
        future: Future = Future()
        future.set_result(fn(*args))
        return future

    def stop(self) -> None:
        """Ends the running tasks now, which close would wait for (on Ctrl-C, hours of
        training), and starts no other; the workers exit as after a finished study."""
        if self._pool is None:
            return
        # The executor has no public handle on its processes before Python 3.14.
        processes = list((self._pool._processes or {}).values())
        for process in processes:
            process.terminate()
        # One stuck in native code would keep the shutdown waiting.
        watchdog = threading.Timer(self.STOP_SECONDS,
                                   lambda: [process.kill() for process in processes])
        watchdog.start()
        try:
            self._pool.shutdown(cancel_futures=True)
        finally:
            watchdog.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)


def _label(model: str, gamma: float | None, logit_penalty: float | None = None) -> str:
    if gamma is None:
        return model
    paper = "" if logit_penalty is None or logit_penalty != 0.0 else ", λ=0"
    return f"focused γ={gamma:g}{paper}"


def _paper_loss_runs(gammas: Sequence[float]) -> list[GridRun]:
    """The paper's configuration exactly (no logit penalty, single-conv confidence heads), beside
    the defaults."""
    return [GridRun(_label("focused", g, 0.0), f"focused-gamma{name}-paper",
                    {"name": "focused-l1", "prior": "power", "gamma": g, "logit_penalty": 0.0},
                    {"confidence_hidden": 0})
            for g, name in zip(gammas, gamma_names(gammas), strict=True)]


def _evaluate_seed(seed: int, checkpoints: dict[str, str], cfg: TrainConfig,
                   out_dir: Path) -> dict:
    # Always evaluated again, never taken from an earlier metrics.json: that file cannot tell
    # whether a checkpoint was retrained or the test scenes changed (--test-images).
    models = {name: Path(path) for name, path in checkpoints.items()}
    return evaluate(models, build_test_set("flying-shapes", None, cfg),
                    dataset_name="flying-shapes (held-out test scenes)",
                    ensemble_with=models["baseline"], lrc=True, device="cpu", out_dir=out_dir,
                    num_panels=2, title=f"Reproduction study, seed {seed}", progress=False)


def _runs_of_seed(seed: int, metrics: dict, gammas: Sequence[float],
                  paper_loss_gammas: Sequence[float], seconds: dict[str, float]) -> list[dict]:
    models = metrics["models"]
    runs = []
    members = [("pretrained", None, None), ("baseline", None, None),
               *[("focused", g, DEFAULT_LOGIT_PENALTY) for g in gammas],
               *[("focused", g, 0.0) for g in paper_loss_gammas]]
    for model, gamma, logit_penalty in members:
        name = _label(model, gamma, logit_penalty)
        entry = models[name]
        ensemble = models.get(f"{name} + ensemble")
        regions = entry.get("regions") or {}
        runs.append({
            "model": model,
            "gamma": gamma,
            "logit_penalty": logit_penalty,
            "seed": seed,
            **{key: entry[key] for key in ("epe", "bad1", "bad3", "bad5")},
            **{key: entry.get(key) for key in ("auc_avr", "auc_random", "ratio", "saturated",
                                               "top5_error_rate", "error_rate")},
            "lrc_ratio": models[f"{name} + LRC"]["ratio"],
            "ensemble_epe": ensemble["epe"] if ensemble else None,
            "regions": {kind: regions.get(kind) for kind in ("occluded", "textureless",
                                                             "ordinary")},
            "hard_over_ordinary_confidence": regions.get("hard_over_ordinary_confidence"),
            "train_seconds": seconds.get(name),
        })
    return runs


def run_study(
    out_dir: Path,
    *,
    budget: str = "default",
    seeds: int = 3,
    gammas: Sequence[float] = STUDY_GAMMAS,
    paper_loss_gammas: Sequence[float] = (1.0,),
    jobs: int = 2,
    iterations: int | None = None,
    pretrain_iterations: int | None = None,
    test_images: int | None = None,
    output: Path | None = None,
    command: str | None = None,
) -> dict:
    """Runs (or continues) the study into ``out_dir`` and writes its JSON; returns it.

    Args:
        out_dir: run folders ``seed<S>/pretrain``, ``seed<S>/<model>`` and ``seed<S>/eval``.
        budget: a name of :data:`~focused_stereo.reproduce.CPU_BUDGETS`.
        seeds: seeds ``0 .. seeds - 1`` (``train.seed`` of every run of that seed).
        gammas: the focused models' gammas (the library's default loss).
        paper_loss_gammas: gammas at which the paper's loss exactly (``logit_penalty=0``) is
            trained too, to measure what the logit penalty changes.
        jobs: runs side by side, one process of one thread each (1: in this process).
        iterations, pretrain_iterations, test_images: replace the budget's (smoke tests).
        output: the JSON file; default ``out_dir/study.json``.
        command: the command line that asked for the study, recorded in the JSON's
            ``"provenance"`` with the code's revision, the package versions, the machine
            (:func:`focused_stereo.provenance.provenance`) and the two base configurations.

    Raises:
        ConfigError: an unknown budget, fewer than 2 seeds, ``jobs < 1``, or a gamma given
            twice (:func:`~focused_stereo.reproduce.gamma_names`).
    """
    if budget not in CPU_BUDGETS:
        raise ConfigError(f"unknown budget '{budget}'; available: {', '.join(CPU_BUDGETS)}")
    if seeds < 2:
        raise ConfigError(f"a study needs at least 2 seeds for an interval, got {seeds}")
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    spec: CpuBudget = CPU_BUDGETS[budget]
    out_dir = Path(out_dir)
    phase = dict(test_images=test_images, device="cpu")
    # 0 or None steps: the budget's
    pretrain_cfg = updated_config(
        spec.config(pretrain=True, iterations=pretrain_iterations or None, **phase),
        loss={"name": "l1"})
    finetune_cfg = spec.config(iterations=iterations or None, **phase)
    grid: list[GridRun] = ablation_grid(gammas) + _paper_loss_runs(paper_loss_gammas)
    test_cfg = updated_config(finetune_cfg, train={"seed": 0})
    start = time.perf_counter()
    runner = _Runner(jobs)
    try:
        pretrains = {
            seed: runner.submit(_train_task, _Task(
                out_dir / f"seed{seed}" / "pretrain",
                updated_config(pretrain_cfg, train={"seed": seed})))
            for seed in range(seeds)
        }
        finetunes: dict[int, dict[str, Future]] = {}
        for seed, future in pretrains.items():
            checkpoint, _ = future.result()
            finetunes[seed] = {
                run.name: runner.submit(_train_task, _Task(
                    out_dir / f"seed{seed}" / run.folder,
                    updated_config(finetune_cfg, loss=run.loss, model=run.model,
                                   train={"init_from": checkpoint, "seed": seed})))
                for run in grid
            }
        evaluations, seconds = {}, {}
        for seed in range(seeds):
            checkpoint, pretrain_seconds = pretrains[seed].result()
            checkpoints = {"pretrained": checkpoint}
            seconds[seed] = {"pretrained": pretrain_seconds}
            for run in grid:
                path, run_seconds = finetunes[seed][run.name].result()
                name = "baseline" if run.name.startswith("baseline") else run.name
                checkpoints[name] = path
                seconds[seed][name] = run_seconds
            evaluations[seed] = runner.submit(_evaluate_seed, seed, checkpoints, test_cfg,
                                              out_dir / f"seed{seed}" / "eval")
        runs = [run for seed in range(seeds)
                for run in _runs_of_seed(seed, evaluations[seed].result(), gammas,
                                         paper_loss_gammas, seconds[seed])]
    except BaseException as error:  # Ctrl-C, SIGTERM, or a run that failed: the others stop too
        runner.stop()
        if isinstance(error, BrokenProcessPool):  # a worker killed from outside (OOM, kill -9)
            raise TrainingError(
                "a worker process of the study died without finishing its run (killed, or out "
                "of memory); the same command continues the study, fewer --jobs need less memory"
            ) from error
        raise
    finally:
        runner.close()
    study = {
        "budget": {"name": budget, "pretrain_iterations": pretrain_cfg.train.iterations,
                   "iterations": finetune_cfg.train.iterations,
                   "test_images": finetune_cfg.data.val_length,
                   "jobs": jobs,
                   # this invocation (a continued study skips what earlier ones finished)
                   "wall_seconds": round(time.perf_counter() - start, 1),
                   "training_seconds": round(sum(r["train_seconds"] for r in runs), 1)},
        "seeds": list(range(seeds)),
        "gammas": list(gammas),
        "paper_loss_gammas": list(paper_loss_gammas),
        "runs": runs,
        "summary": summarize(runs),
        "paper_table1": PAPER_TABLE1,
        # What wrote this file. A continued study evaluates every run again but trains only
        # those without a finished checkpoint; the configs are those of every run of a seed,
        # less the seed, the pretrained checkpoint and each run's loss and head settings.
        "provenance": {
            "command": command,
            **provenance(),
            "configs": {"pretrain": config_to_dict(pretrain_cfg),
                        "finetune": config_to_dict(finetune_cfg)},
        },
    }
    output = out_dir / "study.json" if output is None else Path(output)
    atomic_write_text(output, json.dumps(study, indent=1, ensure_ascii=False) + "\n")
    return study


# -- statistics -------------------------------------------------------------------------------

# Two-sided 95 % quantiles of Student's t for 1..10 degrees of freedom.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t (a table to 10 degrees of freedom, to its 3
    decimals, then the Cornish-Fisher expansion to its fourth term, within 0.0002)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return (z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3))


def _interval(values: Sequence[float]) -> dict:
    # By hand rather than with statistics.stdev, which raises on NaN or inf instead of passing
    # them on to an interval that no verdict can rest on.
    n = len(values)
    # fsum raises on +inf and -inf together (a difference of two diverged runs); sum gives their
    # mean, NaN, as it gives inf for inf alone.
    total = math.fsum(values) if all(map(math.isfinite, values)) else sum(values)
    mean = total / n if n else math.nan
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else math.nan
    half = t_quantile_975(n - 1) * std / math.sqrt(n) if n > 1 else math.nan
    return {"mean": mean, "std": std, "n": n, "ci95": [mean - half, mean + half]}


def _verdict(interval: dict, *, better_below: bool) -> str:
    low, high = interval["ci95"]
    if better_below:
        return "holds" if high < 0 else "does not hold" if low > 0 else "undecided"
    return "holds" if low > 0 else "does not hold" if high < 0 else "undecided"


def summarize(runs: Sequence[dict]) -> dict:
    """Mean, standard deviation and 95 % t interval over seeds of every model and metric;
    paired differences against each protocol's reference; verdicts per claim.

    Computed from ``runs`` alone (the ``"runs"`` list of the study's JSON).

    Raises:
        ValueError: two runs of one model (loss, gamma and logit penalty) with one seed.
    """
    by_label: dict[str, dict[int, dict]] = {}
    for run in runs:
        label = _label(run["model"], run["gamma"], run.get("logit_penalty"))
        seeds = by_label.setdefault(label, {})
        if run["seed"] in seeds:  # two run lists joined: one would replace the other unseen
            raise ValueError(f"summarize: two runs of {label} with seed {run['seed']}")
        seeds[run["seed"]] = run
    models = {
        label: {metric: _interval([r[metric] for r in seeds.values()])
                for metric in METRICS if all(r.get(metric) is not None for r in seeds.values())}
        for label, seeds in by_label.items()
    }
    for label, seeds in by_label.items():
        for kind in ("occluded", "textureless", "ordinary"):
            values = [(r["regions"].get(kind) or {}).get("epe") for r in seeds.values()]
            if all(v is not None for v in values):
                models[label][f"epe_{kind}"] = _interval(values)
    # The claims are tested on the library's loss; the paper's exact loss is compared with it.
    focused = sorted((label for label in by_label
                      if label.startswith("focused") and not label.endswith("λ=0")),
                     key=lambda label: float(label.split("=")[1]))
    paper_loss = [label for label in by_label if label.endswith("λ=0")]

    def paired(label: str, reference: str, metric: str) -> dict:
        seeds = sorted(set(by_label[label]) & set(by_label[reference]))
        return _interval([by_label[label][s][metric] - by_label[reference][s][metric]
                          for s in seeds])

    protocols = {"paper": "pretrained", "fair": "baseline"}
    differences = {
        protocol: {label: {metric: paired(label, reference, metric)
                           for metric in ("epe", "bad1", "bad3", "bad5")}
                   for label in focused}
        for protocol, reference in protocols.items()
    }
    verdicts: dict = {
        "focused_improves_epe": {
            protocol: {label: _verdict(differences[protocol][label]["epe"], better_below=True)
                       for label in focused}
            for protocol in protocols
        },
    }
    best = _label("focused", 0.0)
    if best in by_label and len(focused) > 1:
        ratio_gaps = {label: paired(best, label, "ratio") for label in focused if label != best}
        outcomes = {label: _verdict(gap, better_below=False) for label, gap in ratio_gaps.items()}
        verdicts["gamma0_best_confidence"] = {
            "verdict": "holds" if all(v == "holds" for v in outcomes.values())
            else "does not hold" if any(v == "does not hold" for v in outcomes.values())
            else "undecided",
            "ratio_difference": ratio_gaps,
            "per_gamma": outcomes,
        }
    cases = []
    baselines = by_label.get("baseline", {})
    for label in focused:
        for seed, run in sorted(by_label[label].items()):
            if run.get("ensemble_epe") is None or seed not in baselines:
                continue  # not evaluated, or no baseline to ensemble with
            # Each member on its own: min() with a NaN member returns either the NaN or the
            # other member, by argument order, so a diverged baseline could count as beaten.
            ensemble, reference = run["ensemble_epe"], baselines[seed]["epe"]
            cases.append({"model": label, "seed": seed,
                          "beats_both": ensemble < run["epe"] and ensemble < reference})
    wins = sum(case["beats_both"] for case in cases)
    verdicts["ensemble_beats_both_members"] = {
        "verdict": "undecided" if not cases else "holds" if wins == len(cases)
        else "does not hold",
        "cases": cases, "wins": wins, "of": len(cases),
    }

    # False when a value is missing (or NaN): a check that cannot be made is not passed.
    def below(value: float | None, bar: float | None) -> bool:
        return value is not None and bar is not None and value < bar

    def at_least(value: float | None, bar: float | None) -> bool:
        return value is not None and bar is not None and value >= bar

    verdicts["confidence_ranks_errors"] = {
        label: {
            "auc_below_random": all(below(r.get("auc_avr"), r.get("auc_random"))
                                    for r in seeds.values()),
            "ratio_at_least_lrc": all(at_least(r.get("ratio"), r.get("lrc_ratio"))
                                      for r in seeds.values()),
            "top5_below_full_density": all(below(r.get("top5_error_rate"), r.get("error_rate"))
                                           for r in seeds.values()),
        }
        for label, seeds in by_label.items() if label in focused or label in paper_loss
    }
    penalty_effect = {
        label: {metric: paired(label.removesuffix(", λ=0"), label, metric)
                for metric in ("epe", "auc_avr", "ratio", "saturated", "top5_error_rate")}
        for label in paper_loss if label.removesuffix(", λ=0") in by_label
    }
    return {
        "interval": "two-sided 95 % Student t over seeds; differences paired by seed",
        "models": models,
        "differences": differences,
        "logit_penalty_effect": penalty_effect,
        "verdicts": verdicts,
    }
