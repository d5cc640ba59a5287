"""The paper's ablation grid: the L1 baseline and the focused L1 loss for several gammas.

Each entry of the grid is one training run of a preset with the entry's loss values; all runs are
then evaluated together into one table in the layout of the paper's Table 1.

* ``paper``: the paper's setup (preset ``paper-flyingthings3d``: full DispFullNet, 768x384
  crops, batch 8, 170k iterations, tested at 960x576 on the FlyingThings3D test split). It needs
  the dataset (``--root``) and a CUDA GPU.
* ``cpu``: the same grid on FlyingShapes with the demo's CPU budget (preset ``cpu-small``),
  fine-tuned from a pretrained L1 baseline as the paper's models were (see :class:`CpuBudget`).

Runs go into ``out/runs/<entry>``; an interrupted grid continues where it stopped (finished runs
are resumed, which trains no further, and their checkpoints are reused).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from focused_stereo.errors import ConfigError, UserError
from focused_stereo.evaluation.evaluate import DEFAULT_RESOLUTIONS, evaluate
from focused_stereo.evaluation.report import format_table
from focused_stereo.training.build import build_dataset, build_test_set
from focused_stereo.training.config import TrainConfig, load_config, updated_config
from focused_stereo.training.distributed import resolve_device
from focused_stereo.training.train import train

__all__ = [
    "CPU_BUDGETS",
    "PAPER_GAMMAS",
    "CpuBudget",
    "GridRun",
    "ablation_grid",
    "gamma_names",
    "pretrain_baseline",
    "run_reproduce",
    "train_grid",
]

logger = logging.getLogger(__name__)

PAPER_GAMMAS = (0.0, 0.5, 1.0, 2.0, 5.0)


@dataclass(frozen=True)
class GridRun:
    """One training run of a grid: its table name, folder name, and its ``loss`` and ``model``
    section values."""

    name: str
    folder: str
    loss: dict[str, Any] = field(default_factory=dict)
    model: dict[str, Any] = field(default_factory=dict)


def gamma_names(gammas: Sequence[float]) -> list[str]:
    """Each gamma as run folders and table rows name it (``%g``).

    Raises:
        ConfigError: two gammas with one name (given twice, or equal to 6 significant digits):
            they would train into one folder and count twice in the results.
    """
    names = [f"{g:g}" for g in gammas]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(f"gamma {name} is given twice (to 6 significant digits)")
    return names


def ablation_grid(gammas: Sequence[float] = PAPER_GAMMAS) -> list[GridRun]:
    """The baseline (L1, no confidence) and focused L1 with the power prior for each gamma.

    Raises:
        ConfigError: a gamma given twice (:func:`gamma_names`).
    """
    runs = [GridRun("baseline (L1)", "baseline", {"name": "l1"})]
    runs += [
        GridRun(f"focused γ={name}", f"focused-gamma{name}",
                {"name": "focused-l1", "prior": "power", "gamma": g})
        for g, name in zip(gammas, gamma_names(gammas), strict=True)
    ]
    return runs


@dataclass(frozen=True)
class CpuBudget:
    """What a CPU run of the grid trains and tests: the preset ``cpu-small`` (FlyingShapes scenes,
    a narrow network, its optimiser and loss weights) with the budget's step counts.

    As in the paper, whose focused models are fine-tuned from a trained DispFullNet, a baseline
    is first trained with L1 for ``pretrain_iterations``; then every model of the grid (the
    baseline included, so that all get the same number of steps) is fine-tuned from it for
    ``iterations`` at ``finetune_lr``. In each phase the learning rate decays at 60 % and 85 % of
    its steps and the multi-scale weights move to the preset's second set at 60 %; the preset is
    the pretraining phase of the default budget, whose 2300 steps put these at 1380 and 1955.
    Fields left ``None`` are the preset's.
    """

    iterations: int
    finetune_lr: float
    pretrain_iterations: int | None = None
    train_scenes: int | None = None
    test_images: int | None = None
    preset: str = "cpu-small"

    # Shares of a phase's steps at which the learning rate decays (the first also the point
    # where the weights move).
    _MILESTONES = (0.6, 0.85)

    def config(self, *, pretrain: bool = False, iterations: int | None = None,
               test_images: int | None = None, device: str = "auto") -> TrainConfig:
        """The configuration of one phase; ``iterations`` and ``test_images`` replace the
        budget's (for smoke tests). Checked as a config file is (ConfigError)."""
        base = load_config(self.preset)
        if iterations is None:
            iterations = self.iterations if not pretrain else (
                base.train.iterations if self.pretrain_iterations is None
                else self.pretrain_iterations)
        tests = test_images if test_images is not None else (
            base.data.val_length if self.test_images is None else self.test_images)
        # At least steps 1 and 2, so that a few-step smoke test keeps increasing milestones.
        late = max(1, round(self._MILESTONES[0] * iterations))
        later = max(2, round(self._MILESTONES[1] * iterations))
        (_, first), (_, second) = base.loss.weight_schedule
        return updated_config(
            base,
            data={"length": base.data.length if self.train_scenes is None else self.train_scenes,
                  "val_length": tests,
                  "val_limit": min(tests, base.data.val_limit or tests)},
            optim={"lr": base.optim.lr if pretrain else self.finetune_lr,
                   "milestones": [late, later]},
            loss={"weight_schedule": [(0, first), (late, second)]},
            # Runs are short: no periodic validation or checkpoint, only the final ones.
            train={"iterations": iterations, "val_every": 0, "ckpt_every": 0, "device": device},
        )


CPU_BUDGETS: dict[str, CpuBudget] = {
    "default": CpuBudget(iterations=700, finetune_lr=5e-4),
    "quick": CpuBudget(pretrain_iterations=250, iterations=80, finetune_lr=5e-4,
                       train_scenes=4096, test_images=16),
}


def pretrain_baseline(
    cfg: TrainConfig, runs_dir: Path, *, progress: bool = True
) -> tuple[Path, float]:
    """Trains (or resumes) the L1 baseline the grid is fine-tuned from, ``cfg`` with the L1
    loss, in ``runs_dir/pretrain``; returns its checkpoint and the training wall time."""
    cfg = updated_config(cfg, loss={"name": "l1"})
    run_dir = Path(runs_dir) / "pretrain"
    resume = (run_dir / "checkpoints" / "last.pt").exists()
    logger.info("[pretraining] %s the L1 baseline (%d steps) in %s",
                "resuming" if resume else "training", cfg.train.iterations, run_dir)
    start = time.perf_counter()
    result = train(cfg, run_dir, resume=resume, progress=progress)
    return result.checkpoint, time.perf_counter() - start


def train_grid(
    cfg: TrainConfig,
    runs: Sequence[GridRun],
    runs_dir: Path,
    *,
    progress: bool = True,
) -> tuple[dict[str, Path], dict[str, float]]:
    """Trains (or resumes) every run of the grid, ``cfg`` with the run's loss values, in
    ``runs_dir/<folder>``; returns checkpoints and training wall times by run name.

    Raises:
        ConfigError, CheckpointError, TrainingError: from the configuration and training.
    """
    checkpoints, seconds = {}, {}
    for i, run in enumerate(runs, start=1):
        run_cfg = updated_config(cfg, loss=run.loss, model=run.model)
        run_dir = Path(runs_dir) / run.folder
        resume = (run_dir / "checkpoints" / "last.pt").exists()
        logger.info("[%d/%d] %s %s (%d steps) in %s", i, len(runs),
                    "resuming" if resume else "training", run.name, run_cfg.train.iterations,
                    run_dir)
        start = time.perf_counter()
        result = train(run_cfg, run_dir, resume=resume, progress=progress)
        seconds[run.name] = time.perf_counter() - start
        checkpoints[run.name] = result.checkpoint
    return checkpoints, seconds


def _check_paper_requirements(root: Path | None, device: str) -> None:
    if root is None:
        raise UserError("--preset paper trains and tests on FlyingThings3D: pass its folder "
                        "with --root DIR (or use --preset cpu, which needs no data)")
    if resolve_device(device).type != "cuda":
        available = "no CUDA GPU is available" if not torch.cuda.is_available() \
            else f"--device {device} is not a GPU"
        raise UserError(f"--preset paper needs a CUDA GPU ({available}): it trains the full "
                        "DispFullNet for 170k iterations per model; use --preset cpu on a CPU")


def run_reproduce(
    preset: str,
    out_dir: Path,
    *,
    root: Path | None = None,
    gammas: Sequence[float] | None = None,
    iterations: int | None = None,
    test_images: int | None = None,
    device: str = "auto",
    progress: bool = True,
) -> dict:
    """Trains and evaluates the grid of ``preset`` (``"paper"`` or ``"cpu"``) into ``out_dir``.

    Writes ``out_dir/metrics.json``, ``report.md``, ``roc.png``, ``panels/`` and prints the
    table. Returns the metrics. ``iterations`` and ``test_images`` replace the preset's step
    counts and number of test pairs (for ``paper``: the first ``test_images`` test pairs).

    Raises:
        UserError: ``paper`` without ``root`` or without a GPU; an unknown preset.
        ConfigError: a gamma given twice (:func:`gamma_names`).
        DatasetError: FlyingThings3D files that do not pair up (before any training).
        FileNotFoundError: ``root`` without the FlyingThings3D layout.
    """
    runs = ablation_grid(PAPER_GAMMAS if gammas is None else gammas)
    out_dir = Path(out_dir)
    if preset == "paper":
        _check_paper_requirements(root, device)
        run: dict[str, Any] = {"device": device}
        if iterations is not None:
            run["iterations"] = iterations
        cfg = updated_config(load_config("paper-flyingthings3d"), data={"root": str(root)},
                             train=run)
        dataset_name, resolution = "flyingthings3d", DEFAULT_RESOLUTIONS["flyingthings3d"]
        # Fail now, not after hours of training, if a split is missing or its files do not pair
        # up; through the registry, whose errors are the CLI's one-line ones.
        build_dataset(cfg, "train")
        build_test_set(dataset_name, root, cfg)
    elif preset == "cpu":
        if root is not None:  # refused now, not by the test set after the training
            raise UserError(f"--preset cpu trains and tests on FlyingShapes, which it renders: "
                            f"drop --root {root}")
        budget = CPU_BUDGETS["default"]
        phase = dict(iterations=iterations, test_images=test_images, device=device)
        pretrained, _ = pretrain_baseline(budget.config(pretrain=True, **phase), out_dir / "runs",
                                          progress=progress)
        cfg = updated_config(budget.config(**phase), train={"init_from": str(pretrained)})
        dataset_name, resolution = "flying-shapes", None
    else:
        raise UserError(f"unknown reproduce preset '{preset}'; available: paper, cpu")
    checkpoints, seconds = train_grid(cfg, runs, out_dir / "runs", progress=progress)
    dataset = build_test_set(dataset_name, root, cfg)
    notes = ["Training wall time per model: " + ", ".join(
        f"{name} {s / 60:.1f} min" for name, s in seconds.items()) + "."]
    limit = test_images if preset == "paper" else None  # cpu: the budget's test split
    metrics = evaluate(checkpoints, dataset, dataset_name=dataset_name, resolution=resolution,
                       limit=limit, device=device, out_dir=out_dir, progress=progress,
                       notes=tuple(notes), title=f"Ablation over gamma ({preset} preset)")
    print(format_table(metrics["models"]), end="")
    logger.info("wrote %s and %s", out_dir / "report.md", out_dir / "metrics.json")
    return metrics
