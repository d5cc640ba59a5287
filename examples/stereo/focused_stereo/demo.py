"""The paper's experiment on a laptop: baseline vs focused loss on synthetic scenes, no data.

Trains the L1 baseline and the focused L1 loss with gamma = 0 and gamma = 1 on FlyingShapes
(procedural stereo pairs with exact disparity, occlusions and textureless objects), evaluates the
three models on held-out scenes, with the left-right-consistency confidence as the classical
comparison and the confidence-guided ensemble, and writes ``report.md`` (table, ROC plot,
panels) and ``metrics.json``. The budgets are in :data:`focused_stereo.reproduce.CPU_BUDGETS`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from focused_stereo.evaluation.evaluate import evaluate
from focused_stereo.evaluation.report import format_table
from focused_stereo.reproduce import CPU_BUDGETS, ablation_grid, pretrain_baseline, train_grid
from focused_stereo.training.build import build_test_set
from focused_stereo.training.config import updated_config

__all__ = ["DEMO_GAMMAS", "run_demo"]

logger = logging.getLogger(__name__)

DEMO_GAMMAS = (0.0, 1.0)


def run_demo(
    out_dir: Path = Path("runs/demo"),
    *,
    quick: bool = False,
    iterations: int | None = None,
    test_images: int | None = None,
    device: str = "auto",
    progress: bool = True,
) -> dict:
    """Runs the demo into ``out_dir`` and prints the table (progress and the files written are
    logged); returns the metrics.

    An L1 baseline is pretrained first and the three models are fine-tuned from it (see
    :class:`~focused_stereo.reproduce.CpuBudget`).

    Args:
        out_dir: output folder; training runs go to ``out_dir/runs/<budget>/``.
        quick: the small budget (under 2 minutes on 2 cores) instead of the default (11-20).
        iterations: steps of the pretraining and of each fine-tuning instead of the budget's
            (small values give a smoke test of the pipeline, not a meaningful comparison).
        test_images: held-out scenes to evaluate instead of the budget's.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``...
        progress: show progress bars.
    """
    budget_name = "quick" if quick else "default"
    budget = CPU_BUDGETS[budget_name]
    if iterations is not None or test_images is not None:
        budget_name += f"-{iterations or budget.iterations}steps"
    out_dir = Path(out_dir)
    runs_dir = out_dir / "runs" / budget_name
    start = time.perf_counter()
    phase = dict(iterations=iterations, test_images=test_images, device=device)
    pretrain_cfg = budget.config(pretrain=True, **phase)
    pretrained, pretrain_seconds = pretrain_baseline(pretrain_cfg, runs_dir, progress=progress)
    cfg = updated_config(budget.config(**phase), train={"init_from": str(pretrained)})
    runs = ablation_grid(DEMO_GAMMAS)
    checkpoints, seconds = train_grid(cfg, runs, runs_dir, progress=progress)
    baseline = runs[0].name
    pretrain_steps = pretrain_cfg.train.iterations
    notes = (
        f"Budget '{budget_name}': an L1 baseline pretrained for {pretrain_steps} steps "
        f"({pretrain_seconds:.0f} s), then each model fine-tuned from it for "
        f"{cfg.train.iterations} steps (as the paper fine-tunes from a trained DispFullNet), "
        f"batch {cfg.train.batch_size}, {cfg.data.size[0]}x{cfg.data.size[1]} FlyingShapes "
        f"scenes (disparity up to {cfg.data.max_disparity:g} px), DispFullNet width "
        f"{cfg.model.width:g}; fine-tuning took "
        + ", ".join(f"{name} {s:.0f} s" for name, s in seconds.items()) + ".",
        "'+ LRC' rows: the same model's disparity with the left-right-consistency confidence "
        "(classical comparison). '+ ensemble' rows: the 15 % least-confident pixels of each "
        "image take the baseline's disparity.",
    )
    metrics = evaluate(
        checkpoints,
        build_test_set("flying-shapes", None, cfg),
        dataset_name="flying-shapes (held-out test scenes)",
        ensemble_with=checkpoints[baseline],
        lrc=True,
        device=device,
        out_dir=out_dir,
        title="focused-stereo demo: L1 baseline vs focused loss on FlyingShapes",
        notes=notes,
        progress=progress,
    )
    print()
    print(format_table(metrics["models"]), end="")
    for name, entry in metrics["models"].items():
        if entry["auc_avr"] is not None:
            logger.info("%s: AUC_avr %.4f (uninformative confidence: %.4f, optimal: %.4f)", name,
                        entry["auc_avr"], entry["auc_random"], entry["auc_opt"])
    logger.info("wrote %s (table, ROC plot, panels) and %s in %.0f s", out_dir / "report.md",
                out_dir / "metrics.json", time.perf_counter() - start)
    return metrics
