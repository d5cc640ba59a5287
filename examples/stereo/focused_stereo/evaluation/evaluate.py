"""Evaluation of trained stereo models: disparity accuracy, confidence ROC/AUC, ensemble, LRC.

For each test pair, every model predicts at the test resolution; its disparity (scaled by the
width ratio) and confidence are resized bilinearly back to the ground truth's resolution, where
every metric is computed over the valid ground-truth pixels:

* disparity: EPE, bad-1/3/5 and D1-all (D1-bg / D1-fg with KITTI's ``obj_map``, foreground =
  ``obj_map > 0``), **pooled** over all valid pixels of the test set
  (:class:`focused_loss.metrics.RegressionEvaluator`, as in training's validation; the per-image
  means are kept in ``metrics.json`` under ``"per_image"``);
* confidence (models with confidence heads): the paper's AUC_avr (mean of per-image AUCs of the
  ROC at ``theta`` px), AUC_opt (mean of the per-image optimal AUCs) and ratio = AUC_opt /
  AUC_avr, from :class:`focused_loss.metrics.ConfidenceEvaluator`, plus its whole-dataset ROC;
* optionally the left-right-consistency confidence of each model (a classical comparison row,
  ``"<name> + LRC"``) and the confidence-guided ensemble of each confidence model with a
  baseline (``"<name> + ensemble"``).

Under ``torchrun`` rank 0 evaluates the pairs of the panels, the processes share the others
(every ``WORLD_SIZE``-th each) and the evaluators' states are merged, so every rank returns the
metrics of the whole test set (rank 0 writes).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import get_args

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset
from tqdm import tqdm

from focused_loss.metrics import ConfidenceEvaluator, RegressionEvaluator
from focused_loss.metrics.confidence import AucConvention
from focused_stereo.data.datasets import StereoSample
from focused_stereo.errors import ConfigError, DatasetError, read_sample
from focused_stereo.evaluation.ensemble import confidence_guided_ensemble
from focused_stereo.evaluation.plots import PanelRow, RocCurve, save_panel, save_roc_plot
from focused_stereo.evaluation.predict import predict_pair
from focused_stereo.evaluation.report import write_metrics_json, write_report
from focused_stereo.files import naming
from focused_stereo.provenance import provenance
from focused_stereo.training.build import uses_confidence
from focused_stereo.training.checkpoint import load_model
from focused_stereo.training.config import TrainConfig
from focused_stereo.training.distributed import DistContext, all_reduce_sum, resolve_device

try:
    import fcntl
except ImportError:  # Windows: staging folders of killed evaluations stay
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "DEFAULT_RESOLUTIONS",
    "default_name",
    "describe_model",
    "evaluate",
]

logger = logging.getLogger(__name__)

# Test resolutions (H, W) of the paper; None: the images' own size.
DEFAULT_RESOLUTIONS: dict[str, tuple[int, int] | None] = {
    "flyingthings3d": (576, 960),
    "middlebury2014": (640, 960),
    "kitti2015": (375, 1280),
    "flying-shapes": None,
}

def describe_model(cfg: TrainConfig) -> dict:
    """The loss and gamma of a checkpoint's configuration, for the tables.

    ``gamma`` is that of the power prior; ``None`` for the baseline and for other priors.
    """
    focused = uses_confidence(cfg)
    gamma = cfg.loss.gamma if focused and cfg.loss.prior == "power" else None
    return {"loss": cfg.loss.name, "prior": cfg.loss.prior if focused else None, "gamma": gamma}


def default_name(cfg: TrainConfig) -> str:
    """A row name from the configuration: ``baseline (l1)``, ``focused-l1 gamma=0``, ..."""
    if not uses_confidence(cfg):
        return f"baseline ({cfg.loss.name})"
    if cfg.loss.prior == "power":
        return f"{cfg.loss.name} gamma={cfg.loss.gamma:g}"
    return f"{cfg.loss.name} {cfg.loss.prior} prior"


@dataclass
class _Row:
    """One line of the results table and the evaluators that fill it."""

    checkpoint: str
    info: dict
    confidence_source: str | None
    disparity: RegressionEvaluator
    confidence: ConfidenceEvaluator | None = None
    # Per kind of pixel (REGIONS): [pixels, summed error, summed confidence], float64 sums.
    regions: Tensor = field(default_factory=lambda: torch.zeros(len(REGIONS), 3,
                                                                dtype=torch.float64))


@dataclass
class _Model:
    name: str
    path: Path
    module: nn.Module
    cfg: TrainConfig

    @property
    def has_confidence(self) -> bool:
        return uses_confidence(self.cfg)


def _context() -> DistContext:
    """This process's share of the work: all of it, unless a process group is running."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return DistContext(rank=torch.distributed.get_rank(),
                           world_size=torch.distributed.get_world_size(),
                           local_rank=int(os.environ.get("LOCAL_RANK", 0)),
                           distributed=True)
    return DistContext()


#: Kinds of pixel that a test set marks in ``meta`` (FlyingShapes does): each valid pixel is
#: "occluded", else "textureless", else "ordinary".
REGIONS = ("occluded", "textureless", "ordinary")


def _region_masks(meta: Mapping, valid: Tensor) -> list[Tensor] | None:
    if not all(isinstance(meta.get(name), Tensor) for name in REGIONS[:2]):
        return None
    occluded = meta["occluded"][None].to(valid.device) & valid
    textureless = meta["textureless"][None].to(valid.device) & valid & ~occluded
    return [occluded, textureless, valid & ~occluded & ~textureless]


def _region_sums(masks: list[Tensor], error: Tensor, confidence: Tensor | None) -> Tensor:
    """``[pixels, summed error, summed confidence]`` per kind of pixel, on the inputs' device
    (no synchronisation per image)."""
    sums = []
    for mask in masks:
        weight = mask.double()
        conf = weight.new_zeros(()) if confidence is None else (confidence.double() * weight).sum()
        sums.append(torch.stack([weight.sum(), (error.double() * weight).sum(), conf]))
    return torch.stack(sums)


def _region_metrics(sums: Tensor, has_confidence: bool) -> dict | None:
    """EPE and mean confidence per kind of pixel, and the mean confidence of the hard pixels
    (occluded or textureless) over that of the ordinary ones."""
    if not bool(sums[:, 0].sum() > 0):
        return None
    result: dict = {}
    for name, (pixels, error, conf) in zip(REGIONS, sums.tolist(), strict=True):
        result[name] = {
            "pixels": int(pixels),
            "epe": error / pixels if pixels else None,
            "mean_confidence": conf / pixels if pixels and has_confidence else None,
        }
    hard = sums[:2].sum(0).tolist()
    ordinary = sums[2].tolist()
    ratio = None
    if has_confidence and hard[0] > 0 and ordinary[0] > 0 and ordinary[2] > 0:
        ratio = (hard[2] / hard[0]) / (ordinary[2] / ordinary[0])
    result["hard_over_ordinary_confidence"] = ratio
    return result


def _absolute_error(disparity: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    return torch.where(valid, (disparity - target).abs(), torch.zeros_like(target))


def evaluate(
    models: Mapping[str, Path],
    dataset: Dataset,
    *,
    dataset_name: str = "",
    resolution: tuple[int, int] | None = None,
    threshold: float = 1.0,
    auc_convention: AucConvention = "densities",
    ensemble_with: Path | None = None,
    ensemble_name: str = "baseline",
    ensemble_fraction: float = 0.15,
    lrc: bool = False,
    limit: int | None = None,
    device: str | torch.device = "auto",
    out_dir: Path | None = None,
    num_panels: int = 4,
    title: str = "Evaluation",
    notes: tuple[str, ...] = (),
    progress: bool = True,
) -> dict:
    """Evaluates checkpoints on a test set; returns (and with ``out_dir`` writes) the metrics.

    Args:
        models: row name -> checkpoint path, in table order.
        dataset: test pairs (:class:`~focused_stereo.data.datasets.StereoSample`), e.g. from
            :func:`~focused_stereo.training.build.build_test_set`.
        dataset_name: recorded in ``metrics.json``.
        resolution: ``(H, W)`` the networks run at; ``None``: each pair's own size.
        threshold: theta of the confidence ROC in pixels (the paper: 1; KITTI often 3).
        auc_convention: how the AUCs integrate the ROC's densities 0.05, ..., 1:
            ``"densities"`` (the paper's: those 20 points only) or ``"from_zero"`` (the first
            point extended to density 0); see :func:`focused_loss.metrics.auc`.
        ensemble_with: a baseline checkpoint; each confidence model gets a row
            ``"<name> + ensemble"`` where its ``ensemble_fraction`` least-confident pixels per
            image take the baseline's disparity. The baseline is a row of its own
            (``ensemble_name``) unless it is one of ``models``.
        lrc: add a row ``"<name> + LRC"`` per model: its disparity with the left-right-
            consistency confidence (two extra passes per image).
        limit: evaluate only the first ``limit`` pairs.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``...
        out_dir: when given, ``metrics.json``, ``report.md``, ``roc.png`` and
            ``panels/*.png`` (the first ``num_panels`` pairs) are written there; nothing is
            replaced until everything has been computed.
        title, notes: heading and extra paragraphs of ``report.md``.
        progress: show a progress bar.

    Returns:
        The ``metrics.json`` content: ``{"models": {name: {"epe", "bad1", "bad3", "bad5",
        "d1_all", ["d1_bg", "d1_fg"], "auc_avr", "auc_opt", "ratio", "checkpoint", ...}},
        "dataset", "resolution", "num_images", "conventions", "provenance"}``, the last from
        :func:`focused_stereo.provenance.provenance`; ``auc_avr``, ``auc_opt`` and ``ratio``
        are ``None`` for rows without confidence, and only rows with confidence have
        ``auc_opt_closed_form``, ``ratio_closed_form``, ``auc_random`` and the ``roc``.

    Raises:
        ConfigError: no model, an argument out of its range, or an ensemble baseline without
            a confidence model besides it (before any evaluation).
        CheckpointError: a missing, corrupt or mismatched checkpoint (before any evaluation).
        DatasetError: a test pair that cannot be read, or no test pair with a valid
            ground-truth pixel (nothing in ``out_dir`` is replaced).
    """
    if not models:
        raise ConfigError("evaluate needs at least one checkpoint")
    if not 0.0 <= ensemble_fraction <= 1.0:
        raise ConfigError(f"ensemble fraction must lie in [0, 1], got {ensemble_fraction}")
    if not (math.isfinite(threshold) and threshold > 0):
        raise ConfigError(f"ROC threshold must be a finite number of pixels > 0, got {threshold}")
    if auc_convention not in get_args(AucConvention):
        raise ConfigError(f"AUC convention must be one of {', '.join(get_args(AucConvention))},"
                          f" got {auc_convention!r}")
    if limit is not None and limit < 1:
        raise ConfigError(f"limit must be >= 1 pair, got {limit}")
    if num_panels < 0:
        raise ConfigError(f"number of panels must be >= 0, got {num_panels}")
    ctx = _context()
    device = resolve_device(str(device), ctx.local_rank)
    loaded = _load_models(models, device)
    baseline = _baseline(loaded, ensemble_with, ensemble_name, device)
    if baseline is not None and baseline not in loaded:
        loaded.append(baseline)
    rows = _make_rows(loaded, baseline, threshold=threshold, convention=auc_convention, lrc=lrc,
                      device=device)
    if baseline is not None and not any(model is not baseline and model.has_confidence
                                        for model in loaded):
        raise ConfigError(f"ensemble baseline {ensemble_with}: no model with confidence heads "
                          "besides it to form an ensemble with")

    count = len(dataset) if limit is None else min(limit, len(dataset))
    if count == 0:
        raise DatasetError(f"dataset '{dataset_name}' has no pairs to evaluate")
    # Rank 0 draws the panels, so it evaluates the first pairs, those of the panels; the ranks
    # share the rest, every WORLD_SIZE-th pair each.
    first = min(num_panels, count) if out_dir is not None else 0
    indices = [*(range(first) if ctx.is_main else ()),
               *range(first + ctx.rank, count, ctx.world_size)]
    staging, lock = (_staging(Path(out_dir)) if out_dir is not None and ctx.is_main
                     else (None, None))
    panels: list[str] = []
    try:
        bar = tqdm(indices, desc="evaluate", unit="pair", disable=not progress or not ctx.is_main,
                   dynamic_ncols=True)
        for index in bar:
            sample = read_sample(dataset, index, f"dataset '{dataset_name}'")
            panel_rows = _evaluate_pair(sample, loaded, rows, baseline,
                                        resolution=resolution, fraction=ensemble_fraction,
                                        lrc=lrc, device=device)
            if staging is not None and len(panels) < num_panels:
                name = _panel_name(sample, index)
                save_panel(staging / _PANELS / name, reference=sample.left,
                           target=sample.disparity, valid=sample.valid, rows=panel_rows,
                           title=str(sample.meta.get("name", index)))
                panels.append(f"panels/{name}")
        _merge_across_ranks(rows, ctx, device)
        # Every row sees the same ground truth; without a valid pixel no metric exists.
        if not float(next(iter(rows.values())).disparity.state_dict()["num_images"]):
            raise DatasetError(f"dataset '{dataset_name}': none of its {count} test pairs has a "
                               "valid ground-truth pixel")
        metrics = _metrics(rows, dataset_name=dataset_name, resolution=resolution,
                           threshold=threshold, convention=auc_convention,
                           fraction=ensemble_fraction)
        if staging is not None:
            _write_outputs(staging, metrics, panels, threshold=threshold, title=title,
                           notes=notes)
            _publish(staging, Path(out_dir))
    except OSError as error:  # a full disk, say
        if staging is None:
            raise
        published = _as_published(error, staging, Path(out_dir))
        if published is error:
            raise
        raise published from error
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if lock is not None:
            os.close(lock)
    return metrics


def _staging(out_dir: Path) -> tuple[Path, int | None]:
    """A new staging folder in ``out_dir`` and the descriptor that holds its lock (None where
    the system has no flock), after removing those of evaluations killed before their clean-up.
    """
    # Next to the destination so the final moves are renames on one file system; a failure
    # names the destination, not the random name mkdtemp tried.
    out_dir.mkdir(parents=True, exist_ok=True)
    _remove_dead_stagings(out_dir)
    with naming(out_dir):
        staging = Path(tempfile.mkdtemp(prefix=".evaluate-", dir=out_dir))
    if fcntl is None:
        return staging, None
    lock = os.open(staging, os.O_RDONLY)
    # Where the file system has no locks (some network ones), no one else can take it either,
    # so the folder is never removed as a dead one's.
    with contextlib.suppress(OSError):
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return staging, lock


# mkdtemp's names; a folder younger than this may be one whose lock is not taken yet.
_STAGING = re.compile(r"\.evaluate-[a-z0-9_]{8}")
_STAGING_MIN_AGE_S = 60.0


def _remove_dead_stagings(out_dir: Path) -> None:
    """Removes the staging folders that no live evaluation holds: the kernel drops a flock when
    its process ends, even by SIGKILL, and only such a process left its staging folder behind.
    """
    if fcntl is None:
        return
    for path in out_dir.iterdir():
        if not _STAGING.fullmatch(path.name) or path.is_symlink() or not path.is_dir():
            continue
        try:
            if time.time() - path.stat().st_mtime < _STAGING_MIN_AGE_S:
                continue
            held = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a live evaluation's, or locks unsupported: kept
            continue
        else:
            shutil.rmtree(path, ignore_errors=True)
        finally:
            os.close(held)


def _as_published(error: OSError, staging: Path, out_dir: Path) -> OSError:
    """``error`` naming, for each staged file it names, the file of ``out_dir`` that it was to
    become: the staging folder is gone when the error is reported. ``error`` itself if it names
    none."""
    names = [name for name in (error.filename, error.filename2) if name is not None]
    published = list(dict.fromkeys(  # os.replace's source and target become one path
        str(out_dir / Path(name).relative_to(staging))
        if isinstance(name, str) and Path(name).is_relative_to(staging) else name
        for name in names))
    if published == names:
        return error
    return OSError(error.errno, error.strerror or str(error), *published[:1], None, *published[1:])


# The outputs an evaluation owns in its folder; what the new one does not write goes, so that an
# earlier run's ROC plot or panels never stand beside a report that does not show them.
_OUTPUTS = ("metrics.json", "report.md", "roc.png")
_PANELS = "panels"


def _publish(staging: Path, out_dir: Path) -> None:
    if (out_dir / "metrics.json").exists():  # a rerun into the same --out must not pass unseen
        logger.info("replacing the earlier evaluation in %s", out_dir)
    for name in _OUTPUTS:
        if not (staging / name).exists():
            (out_dir / name).unlink(missing_ok=True)
    old_panels = out_dir / _PANELS
    if old_panels.is_dir():
        for panel in old_panels.glob("*.png"):
            if not (staging / _PANELS / panel.name).exists():
                panel.unlink()
    for source in sorted(staging.rglob("*")):
        if source.is_file():
            target = out_dir / source.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)


def _load_models(models: Mapping[str, Path], device: torch.device) -> list[_Model]:
    loaded = []
    for name, path in models.items():
        module, cfg = load_model(path, map_location=device)
        loaded.append(_Model(name, Path(path), module, cfg))
    return loaded


def _baseline(loaded: list[_Model], path: Path | None, name: str,
              device: torch.device) -> _Model | None:
    if path is None:
        return None
    for model in loaded:
        if model.path.resolve() == Path(path).resolve():
            return model
    module, cfg = load_model(path, map_location=device)
    if name in {m.name for m in loaded}:
        raise ConfigError(f"ensemble baseline name '{name}' is already a model's name")
    return _Model(name, Path(path), module, cfg)


def _ensembled(loaded: list[_Model], baseline: _Model | None) -> list[_Model]:
    """The models that get an ensemble row with ``baseline``: every other one with confidence.
    Rows are made and filled from this one list, never matched by name (a model named
    "<other> + ensemble" would take the other's ensemble into its own row)."""
    if baseline is None:
        return []
    return [model for model in loaded if model is not baseline and model.has_confidence]


def _make_rows(loaded: list[_Model], baseline: _Model | None, *, threshold: float,
               convention: AucConvention, lrc: bool, device: torch.device) -> dict[str, _Row]:
    rows: dict[str, _Row] = {}

    def add(name: str, model: _Model, source: str | None) -> None:
        if name in rows:
            raise ConfigError(f"two rows are named '{name}': give the checkpoints distinct names")
        # State on the evaluation device, also on a rank that gets no pair: NCCL reduces CUDA
        # tensors only.
        confidence = (ConfidenceEvaluator(threshold=threshold, convention=convention,
                                          device=device) if source else None)
        rows[name] = _Row(str(model.path), describe_model(model.cfg), source,
                          RegressionEvaluator(device=device), confidence)

    for model in loaded:
        add(model.name, model, "model" if model.has_confidence else None)
    for model in loaded if lrc else ():
        add(f"{model.name} + LRC", model, "left-right consistency")
    for model in _ensembled(loaded, baseline):
        add(f"{model.name} + ensemble", model, None)
    return rows


def _update(row: _Row, disparity: Tensor, confidence: Tensor | None, sample_gt: Tensor,
            valid: Tensor, obj_map: Tensor | None, regions: list[Tensor] | None) -> None:
    # Valid means the mask and a finite ground truth, for every metric (the regression
    # evaluator applies the same rule itself); an infinite one would make the error sums NaN.
    valid = valid & torch.isfinite(sample_gt)
    row.disparity.update(disparity, sample_gt, valid,
                         None if obj_map is None else obj_map > 0)  # KITTI: fg = obj_map > 0
    if row.confidence is None:
        confidence = None
    if confidence is None and regions is None:
        return
    error = _absolute_error(disparity, sample_gt, valid)
    if confidence is not None and row.confidence is not None:
        row.confidence.update(confidence, error, mask=valid)
    if regions is not None:
        regions = [mask & valid for mask in regions]
        row.regions = row.regions.to(error.device) + _region_sums(regions, error, confidence)


def _evaluate_pair(sample: StereoSample, loaded: list[_Model], rows: dict[str, _Row],
                   baseline: _Model | None, *, resolution: tuple[int, int] | None,
                   fraction: float, lrc: bool, device: torch.device) -> list[PanelRow]:
    left = sample.left[None].to(device)
    right = sample.right[None].to(device)
    target = sample.disparity[None].to(device)
    valid = sample.valid[None].to(device)
    obj_map = sample.meta.get("obj_map")
    obj_map = obj_map[None].to(device) if isinstance(obj_map, Tensor) else None
    regions = _region_masks(sample.meta, valid)
    predictions = {}
    for model in loaded:
        prediction, consistency = predict_pair(model.module, left, right, resolution=resolution,
                                               lrc=lrc)
        predictions[model.name] = prediction
        _update(rows[model.name], prediction.disparity.float(), prediction.confidence, target,
                valid, obj_map, regions)
        if lrc:
            _update(rows[f"{model.name} + LRC"], prediction.disparity.float(), consistency,
                    target, valid, obj_map, regions)
    if baseline is not None:
        fallback = predictions[baseline.name].disparity
        for model in _ensembled(loaded, baseline):
            own = predictions[model.name]
            ensembled = confidence_guided_ensemble(own.disparity, own.confidence, fallback,
                                                   fraction=fraction)
            _update(rows[f"{model.name} + ensemble"], ensembled.float(), None, target, valid,
                    obj_map, regions)
    return [PanelRow(m.name, predictions[m.name].disparity[0].cpu(),
                     None if predictions[m.name].confidence is None
                     else predictions[m.name].confidence[0].cpu())
            for m in loaded]


def _panel_name(sample: StereoSample, index: int) -> str:
    raw = str(sample.meta.get("name", index))
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in raw)
    return f"{index:04d}_{safe}.png"


def _merge_across_ranks(rows: dict[str, _Row], ctx: DistContext, device: torch.device) -> None:
    if not ctx.distributed:
        return
    # Every evaluator holds fixed-size summed tensors: one all_reduce each, as in validation.
    for row in rows.values():
        row.disparity.all_reduce()
        if row.confidence is not None:
            row.confidence.all_reduce()
        # on the evaluation device: NCCL reduces CUDA tensors only
        row.regions = all_reduce_sum(row.regions.to(device), ctx)


def _metrics(rows: dict[str, _Row], *, dataset_name: str, resolution: tuple[int, int] | None,
             threshold: float, fraction: float,
             convention: AucConvention = "densities") -> dict:
    models = {}
    num_images = 0
    for name, row in rows.items():
        disparity = row.disparity.compute()
        num_images = disparity["num_images"]
        # The evaluator names each per-image mean "<pooled name>_per_image".
        per_image = {key.removesuffix("_per_image"): value for key, value in disparity.items()
                     if key.endswith("_per_image")}
        entry = {key: disparity[key] for key in per_image}
        confidence = row.confidence.compute() if row.confidence is not None else None
        entry.update({
            "auc_avr": confidence["auc_avr"] if confidence else None,
            "auc_opt": confidence["auc_opt"] if confidence else None,
            "ratio": confidence["ratio"] if confidence else None,
            "saturated": confidence["saturated"] if confidence else None,
            "top5_error_rate": confidence["roc"][0] if confidence else None,
            "regions": _region_metrics(row.regions, confidence is not None),
            "checkpoint": row.checkpoint,
            **row.info,
            "confidence": row.confidence_source,
            "per_image": per_image,
        })
        if confidence:
            # The AUC_avr to beat: that of a confidence that carries no information.
            entry["auc_random"] = confidence["auc_random"]
            entry["auc_opt_pooled"] = confidence["auc_opt_pooled"]
            # The paper's closed-form optimum over [0, 1] (optimal_auc), per image and averaged;
            # its tables print optimal_auc(error_rate), one value per model.
            entry["auc_opt_closed_form"] = confidence["auc_opt_closed_form"]
            entry["ratio_closed_form"] = confidence["ratio_closed_form"]
            entry["error_rate"] = confidence["error_rate"]
            entry["roc"] = {"densities": list(confidence["densities"]),
                            "error_rate": list(confidence["roc"])}
        models[name] = entry
    return {
        "models": models,
        "dataset": dataset_name,
        "resolution": list(resolution) if resolution is not None else None,
        "num_images": num_images,
        "conventions": {
            "disparity_reduction": "pooled",
            "disparity_metrics_at": "ground-truth resolution (predictions resized bilinearly, "
                                    "disparity scaled by the width ratio)",
            "auc": "per-image mean (AUC_avr, AUC_opt); roc: whole-dataset curve",
            "auc_convention": convention,
            "auc_opt": "oracle on the same densities and convention (auc_opt_closed_form: "
                       "the paper's closed form over [0, 1])",
            "roc_threshold": threshold,
            "d1": "|d - d_gt| > 3 px and > 0.05 * d_gt",
            "ensemble_fraction": fraction,
            "resolution_order": "[height, width]",
        },
        "provenance": provenance(),
    }


def _write_outputs(staging: Path, metrics: dict, panels: list[str], *,
                   threshold: float, title: str, notes: tuple[str, ...]) -> None:
    curves = {
        name: RocCurve(entry["roc"]["densities"], entry["roc"]["error_rate"],
                       entry["error_rate"])
        for name, entry in metrics["models"].items() if "roc" in entry
    }
    roc_image = None
    if curves:
        save_roc_plot(curves, staging / "roc.png", threshold=threshold,
                      title=f"Confidence ROC: {metrics['dataset'] or 'test set'}")
        roc_image = "roc.png"
    write_metrics_json(staging / "metrics.json", metrics)
    write_report(staging / "report.md", metrics, title=title, roc_image=roc_image,
                 panels=panels, notes=notes)
