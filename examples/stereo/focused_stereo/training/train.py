"""Training loop: deterministic data stream, exact resume, AMP, DDP, validation and checkpoints.

``train(cfg, run_dir)`` writes into ``run_dir``::

    config.yaml              the resolved configuration
    log.jsonl                one JSON record a line: {"kind": "train"|"val"|"resume", "step", ...}
    checkpoints/last.pt      the newest checkpoint (see focused_stereo.training.checkpoint)
    checkpoints/step_XXXXXXX.pt   the newest ``train.keep_checkpoints`` snapshots
    tensorboard/             the same scalars, when TensorBoard is installed

Determinism: batch ``b`` of epoch ``e`` holds the samples at positions ``b*B*W ... (b+1)*B*W - 1``
of the permutation of epoch ``e`` (``DistributedSampler`` with ``seed=train.seed``; rank ``r``
takes every ``W``-th of them), and each sample is augmented with a generator of
``(seed, index, e)``. Step ``t`` is therefore batch ``t mod E`` of epoch ``t // E``
(``E`` = batches per epoch) whatever the process history, so a resumed run trains on exactly the
batches an uninterrupted one would; on CPU its weights are bit-identical. The data loaders draw
nothing from the global generators (saved in checkpoints for code that uses them, such as a
custom transform), so those continue as in an uninterrupted run too.

Distributed (``torchrun --nproc_per_node=W``): the global batch is ``train.batch_size * W``. Each
process computes every scale's loss as a *sum* over its pixels, divided by the number of valid
pixels of that scale summed over *all* processes and multiplied by ``W``; DDP's gradient average
then equals the gradient of the per-scale mean over the global batch, which is what one process
with batch ``train.batch_size * W`` computes (up to floating-point summation order), even when
the processes hold different numbers of valid pixels (sparse ground truth). Rank 0 writes logs and
checkpoints; validation is split across the processes and merged.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
import warnings
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm.auto import tqdm

from focused_loss.metrics import ConfidenceEvaluator, RegressionEvaluator
from focused_stereo.errors import CheckpointError, ConfigError, TrainingError, UserError
from focused_stereo.files import atomic_copy, atomic_write_text, naming
from focused_stereo.training.build import build_dataset, build_loss, build_model, uses_confidence
from focused_stereo.training.checkpoint import (
    atomic_save,
    config_differences,
    load_state_into,
    read_checkpoint,
    remove_stale_temporaries,
    restore_training_state,
    training_state,
)
from focused_stereo.training.config import TrainConfig, save_config
from focused_stereo.training.distributed import (
    DistContext,
    all_reduce_sum,
    barrier,
    init_distributed,
    shutdown_distributed,
)

__all__ = ["TrainResult", "rank_weights", "train", "weights_at"]

logger = logging.getLogger(__name__)

# Sections that fix what a step computes: resuming with other values would not continue the run.
_RESUME_SECTIONS = ("data", "model", "loss", "optim")
# Keys that choose only the validation samples: the weights do not depend on them, so a resume
# may change them (e.g. more validation scenes), and the run then validates again at its end.
_VALIDATION_KEYS = ("data.val_split", "data.val_limit", "data.val_length", "data.val_resize")


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        checkpoint: the final checkpoint (``run_dir/checkpoints/last.pt``).
        metrics: the last validation's metrics (``epe``, ``bad1``, ``bad3``, ``bad5``, and for
            confidence models ``auc_avr``, ``auc_opt``, ``ratio``); empty without validation.
        step: the number of optimiser steps done.
        run_dir: the run folder.
        main_process: whether this is the main process (rank 0, the one that writes files and
            reports); always ``True`` without ``torchrun``.
    """

    checkpoint: Path
    metrics: dict[str, float] = field(default_factory=dict)
    step: int = 0
    run_dir: Path = Path(".")
    main_process: bool = True


def weights_at(schedule: Sequence[tuple[int, Sequence[float]]], step: int) -> list[float]:
    """The multi-scale weights in force at ``step`` (those of the last entry starting <= step)."""
    current = schedule[0][1]
    for start, weights in schedule:
        if start > step:
            break
        current = weights
    return list(current)


def rank_weights(
    weights: Sequence[float], counts: torch.Tensor | Sequence[float], world_size: int
) -> torch.Tensor:
    """Per-scale weights that turn one process's *summed* loss into its share of the global mean.

    With ``n_s`` the valid pixels of scale ``s`` over all ``W`` processes, a process whose summed
    scale losses are ``S_s`` uses ``w_s * W / n_s``: DDP's average of the ``W`` gradients is then
    the gradient of ``sum_s w_s * (sum over processes of S_s) / n_s``, the global-batch mean.
    A scale without valid pixels contributes 0. A float64 tensor on the counts' device, so that
    the step needs no wait for the device (``MultiScaleLoss.combine`` takes tensor weights).
    """
    counts = torch.as_tensor(counts, dtype=torch.float64)
    if len(weights) != counts.numel():
        raise ValueError(f"rank_weights: {len(weights)} weights for {counts.numel()} counts")
    scheduled = torch.tensor(weights, dtype=torch.float64)
    if counts.device.type == "cuda":
        # A plain copy to the device would wait for the work queued before it; a pinned one
        # with non_blocking takes its place in the queue instead.
        scheduled = scheduled.pin_memory().to(counts.device, non_blocking=True)
    return scheduled * world_size / counts.clamp(min=1.0)


class _Log:
    """Rank 0's JSONL log (and TensorBoard writer when the package is installed)."""

    def __init__(self, run_dir: Path, enabled: bool) -> None:
        self.run_dir = run_dir
        self.path = run_dir / "log.jsonl"
        self.enabled = enabled
        self.tensorboard = None

    def open_tensorboard(self, resumed_at: int | None) -> None:
        """Start the TensorBoard writer (after the run folder passed its checks); a run resumed
        at step ``resumed_at`` drops the events of later steps, which it redoes, as
        :meth:`truncate_after` does for the JSONL log."""
        if not self.enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional
            return
        purge_step = None if resumed_at is None else resumed_at + 1
        self.tensorboard = SummaryWriter(str(self.run_dir / "tensorboard"), purge_step=purge_step)

    def truncate_after(self, step: int) -> None:
        """Drop records of steps after ``step`` (work a resumed run redoes), and a last line cut
        short (a process killed, or a disk filled, while appending it)."""
        if not self.enabled or not self.path.exists():
            return
        # Every record ends with its newline: the text after the last one is a torn write.
        *lines, _ = self.path.read_text().split("\n")
        kept = []
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                raise UserError(f"{self.path}, line {number}: not a JSON record ({line[:40]!r}); "
                                "remove the line to resume") from None
            if record.get("step", 0) <= step:
                kept.append(line)
        atomic_write_text(self.path, "".join(line + "\n" for line in kept))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with naming(self.path), self.path.open("a") as file:
            file.write(json.dumps(record) + "\n")
        if self.tensorboard is not None:
            for key, value in record.items():
                if key not in ("kind", "step") and isinstance(value, (int, float)):
                    self.tensorboard.add_scalar(f"{record['kind']}/{key}", value, record["step"])

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def _epoch_indices(
    dataset: Dataset, epoch: int, ctx: DistContext, batch_size: int, batches: int, seed: int
) -> list[int]:
    """This rank's sample indices for the first ``batches`` batches of ``epoch``."""
    sampler = DistributedSampler(
        dataset,
        num_replicas=ctx.world_size,
        rank=ctx.rank,
        shuffle=True,
        seed=seed,
        drop_last=True,
    )
    sampler.set_epoch(epoch)
    return list(sampler)[: batches * batch_size]


def _loader(
    dataset: Dataset,
    indices: list[int],
    batch_size: int,
    cfg: TrainConfig,
    ctx: DistContext,
    seed: int,
) -> DataLoader:
    # Without a generator of its own, every iterator draws its workers' base seed from the global
    # RNG, which checkpoints save: a resumed run, which starts its iterators at other steps than
    # an uninterrupted one, would continue with another global RNG state.
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=indices,
        num_workers=cfg.train.workers,
        pin_memory=ctx.device.type == "cuda",
        drop_last=False,
        generator=torch.Generator().manual_seed(seed),
    )


def _inputs(batch: Any, ctx: DistContext, channels_last: bool) -> tuple[torch.Tensor, ...]:
    left, right, disparity, valid, _ = batch
    memory = torch.channels_last if channels_last else torch.contiguous_format
    left = left.to(ctx.device, non_blocking=True).contiguous(memory_format=memory)
    right = right.to(ctx.device, non_blocking=True).contiguous(memory_format=memory)
    return (
        left,
        right,
        disparity.to(ctx.device, non_blocking=True),
        valid.to(ctx.device, non_blocking=True),
    )


def _gradient_norm(parameters: Any) -> torch.Tensor:
    """The total L2 norm of the parameters' gradients (a 0-d tensor; 0 if none has one)."""
    grads = [p.grad.detach() for p in parameters if p.grad is not None]
    if not grads:
        return torch.zeros(())
    # One multi-tensor pass, as clip_grad_norm_ takes it: 1.2 ms for the demo's model on one
    # CPU thread, against 1.9 ms norm by norm (about 1 % of its step).
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))


class _Trainer:
    """State of one run; :func:`train` is its public face."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, ctx: DistContext, progress: bool) -> None:
        self.cfg, self.run_dir, self.ctx = cfg, run_dir, ctx
        self.checkpoint_dir = run_dir / "checkpoints"
        self.last = self.checkpoint_dir / "last.pt"
        run = cfg.train
        self.amp = run.amp and ctx.device.type == "cuda"
        if run.amp and not self.amp:
            warnings.warn("train.amp applies to CUDA only; training in float32", stacklevel=3)
        self.amp_dtype = torch.bfloat16 if run.amp_dtype == "bfloat16" else torch.float16
        # Build everything before anything is written, so bad input leaves the run folder alone.
        torch.manual_seed(run.seed)
        model = build_model(cfg, generator=torch.Generator().manual_seed(run.seed))
        self.confidence = uses_confidence(cfg)
        self.loss_fn = build_loss(cfg, reduction="sum")
        self.train_set = build_dataset(cfg, "train")
        self.val_set = build_dataset(cfg, "val")
        self.global_batch = run.batch_size * ctx.world_size
        self.batches_per_epoch = len(self.train_set) // self.global_batch
        if self.batches_per_epoch == 0:
            raise ConfigError(
                f"the training set has {len(self.train_set)} samples, fewer than one global batch "
                f"(train.batch_size {run.batch_size} x {ctx.world_size} processes)"
            )
        memory = torch.channels_last if run.channels_last else torch.contiguous_format
        self.model = model.to(ctx.device, memory_format=memory)
        self.optimizer = torch.optim.Adam(
            self.model.parameters(),
            lr=cfg.optim.lr,
            betas=cfg.optim.betas,
            weight_decay=cfg.optim.weight_decay,
        )
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=cfg.optim.milestones, gamma=cfg.optim.lr_decay
        )
        self.scaler = torch.amp.GradScaler(
            ctx.device.type, enabled=self.amp and self.amp_dtype == torch.float16
        )
        self.step = 0
        self.metrics: dict[str, float] = {}
        # The step self.metrics were measured at; None: none yet, or unknown (a checkpoint
        # written before checkpoints recorded it).
        self.metrics_step: int | None = None
        self.step_lr = cfg.optim.lr  # the learning rate of the newest step
        # The steps since the last train record: their summed loss (the same on every process),
        # their count, and this process's summed EPE terms; checkpoints keep them.
        self.window_loss, self.window_steps = 0.0, 0
        self.window_epe = torch.zeros(2, dtype=torch.float64, device=ctx.device)
        self.log = _Log(run_dir, ctx.is_main)
        self.progress = progress and ctx.is_main

    # -- start / resume --------------------------------------------------------------------------
    def start(self, resume: bool) -> None:
        cfg, ctx = self.cfg, self.ctx
        if ctx.is_main:  # what a process killed while saving left behind
            remove_stale_temporaries(self.checkpoint_dir)
            # --run-dir may be a folder with the user's files: only those of the run's own
            remove_stale_temporaries(self.run_dir, of=("config.yaml", self.log.path.name))
        self.resumed = resume
        if resume:
            self._resume()
        else:
            if self.last.exists():
                raise UserError(
                    f"{self.run_dir} already holds a run ({self.last}); resume it or choose "
                    "another run folder"
                )
            if cfg.train.init_from is not None:
                self._init_from(Path(cfg.train.init_from))
            if ctx.is_main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                save_config(cfg, self.run_dir / "config.yaml")
                atomic_write_text(self.log.path, "")
        self.log.open_tensorboard(self.step if resume else None)
        if ctx.distributed:
            device_ids = [ctx.device.index] if ctx.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.model, device_ids=device_ids)
            if ctx.is_main:
                logger.info("DistributedDataParallel over %d process%s (%s)", ctx.world_size,
                            "" if ctx.world_size == 1 else "es",
                            torch.distributed.get_backend())
        barrier(ctx)

    def _resume(self) -> None:
        cfg = self.cfg
        # On the CPU: RNG states must stay there; weights and moments are copied to the device.
        state = read_checkpoint(self.last, map_location="cpu")
        saved: TrainConfig = state["config"]
        differences = config_differences(saved, cfg, _RESUME_SECTIONS, ignore=_VALIDATION_KEYS)
        revalidate = bool(config_differences(saved, cfg, ("data",)))
        for key, old, new in (
            ("train.batch_size", saved.train.batch_size, cfg.train.batch_size),
            ("train.seed", saved.train.seed, cfg.train.seed),
            ("world size", state["data"]["world_size"], self.ctx.world_size),
        ):
            if old != new:
                differences.append(f"{key}: {old!r} -> {new!r}")
        if differences:
            raise CheckpointError(
                f"{self.last}: cannot resume with another configuration ({'; '.join(differences)})"
            )
        self.step = restore_training_state(
            state,
            self.last,
            model=self.model,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            scaler=self.scaler,
        )
        self.metrics = {} if revalidate else dict(state.get("metrics", {}))
        self.metrics_step = None if revalidate else state.get("metrics_step")
        window = state.get("log_window")
        if window is not None:
            self.window_loss, self.window_steps = float(window["loss"]), int(window["steps"])
            # Saved as the sum over processes: the main process carries it, the others 0, so
            # the next record's all-reduce gives what an uninterrupted run would log.
            if self.ctx.is_main:
                self.window_epe = torch.tensor(window["epe"], dtype=torch.float64,
                                               device=self.ctx.device)
        if self.ctx.is_main:
            save_config(cfg, self.run_dir / "config.yaml")
            self.log.truncate_after(self.step)
            self.log.write({"kind": "resume", "step": self.step})

    def _init_from(self, path: Path) -> None:
        state = read_checkpoint(path, map_location="cpu")
        differences = config_differences(state["config"], self.cfg, ("model",))
        if differences:
            raise CheckpointError(
                f"{path}: made for another model configuration ({'; '.join(differences)})"
            )
        load_state_into(self.model, state["model"], path, allow_missing_confidence=True)

    # -- one step --------------------------------------------------------------------------------
    def _autocast(self) -> Any:
        if not self.amp:
            return nullcontext()
        return torch.autocast(self.ctx.device.type, dtype=self.amp_dtype)

    def _step_loss(
        self, output: Any, target: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """This process's loss of one step from the model's output, and the finest prediction
        in float32. Apart from :meth:`_train_step` so that ``benchmarks/bench_step.py`` times the
        loss exactly as training computes it."""
        predictions = [p.float() for p in output.disparities]
        logits = None if output.logits is None else [c.float() for c in output.logits]
        terms = self.loss_fn.terms(predictions, target, logits=logits, mask=valid)
        # Every scale's valid pixels over all processes, from the pyramid the loss was computed
        # on; rank_weights turns them into this step's weights (see the module docstring).
        counts = torch.stack([term.mask.sum().to(torch.float64) for term in terms])
        scheduled = weights_at(self.cfg.loss.weight_schedule, self.step)
        # As tensors on the device, in the terms' dtype as numbers would be: nothing here waits
        # for the device before backward() is queued.
        weights = rank_weights(scheduled, all_reduce_sum(counts, self.ctx), self.ctx.world_size)
        return self.loss_fn.combine(terms, weights.to(terms[0].loss.dtype)), predictions[0]

    def _train_step(self, batch: Any) -> tuple[float, torch.Tensor]:
        ctx, world = self.ctx, self.ctx.world_size
        left, right, target, valid = _inputs(batch, ctx, self.cfg.train.channels_last)
        with self._autocast():
            output = self.model(left, right)
        loss, finest = self._step_loss(output, target, valid)
        # The sum over processes of these per-process losses / W is the global-batch loss; every
        # process sees the same value, so all stop together on a non-finite one. It is read
        # after backward() is queued and before the optimizer step, which a non-finite loss
        # must not reach.
        summed_loss = all_reduce_sum(loss.detach(), ctx)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        global_loss = float(summed_loss) / world
        if not math.isfinite(global_loss):
            raise TrainingError(
                f"non-finite loss ({global_loss}) at step {self.step + 1}; training stopped, "
                + self._kept()
            )
        max_norm = self.cfg.optim.clip_grad_norm
        norm = None
        if max_norm is not None:
            # Clip the true gradients: undo the fp16 loss scale first (a no-op without scaling).
            # Under DDP the gradients are already averaged, so every process clips alike.
            self.scaler.unscale_(self.optimizer)
            norm = nn.utils.clip_grad_norm_(self.model.parameters(), max_norm)
        if not self.scaler.is_enabled():
            # A finite loss can still have an inf or NaN gradient. The fp16 scaler skips such a
            # step itself; otherwise Adam would apply it, and the run would stop a step later
            # blaming that step's loss. Averaged under DDP: every process stops together.
            if norm is None:
                norm = _gradient_norm(self.model.parameters())
            if not math.isfinite(float(norm)):
                raise TrainingError(
                    f"non-finite gradient (norm {float(norm)}) at step {self.step + 1}, with a "
                    f"finite loss ({global_loss}); training stopped before the step, "
                    + self._kept()
                )
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step_lr = self.optimizer.param_groups[0]["lr"]  # this step's, for the log
        self.scheduler.step()
        with torch.no_grad():
            error = (finest - target).abs() * valid
            epe_terms = torch.stack([error.sum().double(), valid.sum().double()])
        return global_loss, epe_terms

    # -- checkpoints -----------------------------------------------------------------------------
    def _kept(self) -> str:
        """What a failed run leaves to resume from, for its error message (a new run refuses a
        folder with a checkpoint, so one that exists is this run's)."""
        if not self.last.exists():
            return "no checkpoint had been written yet"
        return f"the last good checkpoint {self.last} is kept"

    def _module(self) -> nn.Module:
        model = self.model
        return model.module if isinstance(model, DistributedDataParallel) else model

    def save(self) -> None:
        """Write ``last.pt`` (and a numbered snapshot) atomically; rank 0 only."""
        finite = torch.stack([torch.isfinite(p).all() for p in self._module().parameters()])
        if not bool(finite.all()):
            raise TrainingError(
                f"non-finite weights after step {self.step}; training stopped, " + self._kept()
            )
        window_epe = all_reduce_sum(self.window_epe, self.ctx).tolist()  # every process
        if not self.ctx.is_main:
            return
        state = training_state(
            step=self.step,
            config=self.cfg,
            model=self._module(),
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            scaler=self.scaler,
            batches_per_epoch=self.batches_per_epoch,
            world_size=self.ctx.world_size,
            metrics=self.metrics,
            metrics_step=self.metrics_step,
            log_window={"loss": self.window_loss, "steps": self.window_steps,
                        "epe": window_epe},
        )
        atomic_save(state, self.last)
        keep = self.cfg.train.keep_checkpoints
        if keep > 0:
            atomic_copy(self.last, self.checkpoint_dir / f"step_{self.step:07d}.pt")
            for old in sorted(self.checkpoint_dir.glob("step_*.pt"))[:-keep]:
                old.unlink()

    # -- validation ------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Metrics of the validation set, split across processes and merged, in float32."""
        ctx, run = self.ctx, self.cfg.train
        module = self._module()
        module.eval()
        indices = list(range(ctx.rank, len(self.val_set), ctx.world_size))
        # The core's summed states, on this rank's device even if it gets no image (NCCL
        # reduces CUDA tensors only); merged below with one all_reduce each, as in evaluation.
        disparity = RegressionEvaluator(device=ctx.device)
        confidence = (ConfidenceEvaluator(threshold=1.0, device=ctx.device)
                      if self.confidence else None)
        for batch in _loader(self.val_set, indices, run.val_batch_size, self.cfg, ctx, run.seed):
            left, right, target, valid = _inputs(batch, ctx, run.channels_last)
            # In float32 even when training under AMP, as `evaluate` measures: a half-precision
            # confidence has a few hundred distinct values per image, whose ties move its AUC.
            prediction = module(left, right)
            estimate = prediction.disparity.float()
            disparity.update(estimate, target, valid)
            if confidence is not None:
                confidence.update(
                    prediction.confidence.float(), (estimate - target).abs(), mask=valid
                )
        module.train()
        if ctx.distributed:
            disparity.all_reduce()
            if confidence is not None:
                confidence.all_reduce()
        result = disparity.compute()
        metrics = {key: result[key] for key in ("epe", "bad1", "bad3", "bad5")}  # pooled
        if confidence is not None:
            summary = confidence.compute()
            metrics.update(
                auc_avr=summary["auc_avr"], auc_opt=summary["auc_opt"], ratio=summary["ratio"]
            )
        return metrics

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> None:
        cfg, ctx, run = self.cfg, self.ctx, self.cfg.train
        bar = tqdm(
            total=run.iterations,
            initial=self.step,
            disable=not self.progress,
            desc="train",
            dynamic_ncols=True,
        )
        started, started_step = time.perf_counter(), self.step
        # The step whose state the newest checkpoint holds, as this process knows it: never read
        # from the file system, where rank 0 may still be writing last.pt while another rank
        # looks (a rank that then saved again would wait in a collective rank 0 never joins).
        saved_at: int | None = self.step if self.resumed else None
        try:
            while self.step < run.iterations:
                epoch, skip = divmod(self.step, self.batches_per_epoch)
                self.train_set.set_epoch(epoch)
                indices = _epoch_indices(
                    self.train_set, epoch, ctx, run.batch_size, self.batches_per_epoch, run.seed
                )
                batches = _loader(
                    self.train_set,
                    indices[skip * run.batch_size :],
                    run.batch_size,
                    cfg,
                    ctx,
                    run.seed + epoch,
                )
                for batch in batches:
                    loss, epe_terms = self._train_step(batch)
                    self.step += 1
                    self.window_loss += loss
                    self.window_steps += 1
                    self.window_epe += epe_terms
                    bar.update(1)
                    if run.log_every and self.step % run.log_every == 0:
                        total, count = all_reduce_sum(self.window_epe, ctx).tolist()
                        record = {
                            "kind": "train",
                            "step": self.step,
                            "epoch": epoch,
                            "loss": self.window_loss / self.window_steps,
                            "epe": total / count if count else None,
                            "lr": self.step_lr,
                            "steps_per_s": (self.step - started_step)
                            / (time.perf_counter() - started),
                        }
                        self.log.write(record)
                        bar.set_postfix(
                            loss=f"{record['loss']:.3f}",
                            lr=f"{record['lr']:.2e}",
                            epe=f"{record['epe']:.3f}" if count else "n/a",
                        )
                        self.window_loss, self.window_steps = 0.0, 0
                        self.window_epe.zero_()
                    if run.val_every and self.step % run.val_every == 0:
                        self._validate_and_log()
                    if run.ckpt_every and self.step % run.ckpt_every == 0:
                        self.save()
                        saved_at = self.step
                    if self.step >= run.iterations:
                        break
            # From the step the metrics were measured at, not the step resumed at: a run killed
            # in its final validation resumes from a checkpoint of that step with older metrics.
            if self.metrics_step != self.step or not self.metrics:
                self._validate_and_log()
                saved_at = None  # the last checkpoint must carry these metrics
            if saved_at != self.step:
                self.save()
        finally:
            bar.close()
        barrier(ctx)

    def _validate_and_log(self) -> None:
        if len(self.val_set) == 0:
            return
        self.metrics = self.validate()
        self.metrics_step = self.step
        self.log.write({"kind": "val", "step": self.step, **self.metrics})
        if self.ctx.is_main:
            # Beside a progress bar, as it always was; without one (progress=False, e.g.
            # --no-progress) only at debug level, for -v.
            logger.log(
                logging.INFO if self.progress else logging.DEBUG,
                "step %d: %s",
                self.step,
                ", ".join(f"{k} {v:.4f}" for k, v in self.metrics.items() if v is not None),
            )


def train(
    cfg: TrainConfig,
    run_dir: str | os.PathLike,
    *,
    resume: bool = False,
    progress: bool = True,
) -> TrainResult:
    """Train a stereo model as configured; see the module docstring for the files and guarantees.

    Args:
        cfg: the configuration (e.g. from :func:`focused_stereo.training.config.load_config`).
        run_dir: the run folder (created if needed).
        resume: continue from ``run_dir/checkpoints/last.pt`` (the ``data``, ``model``, ``loss``
            and ``optim`` sections, the batch size, the seed and the number of processes must be
            those of the checkpoint; ``train.iterations`` may grow).
        progress: show a progress bar (rank 0).

    Returns:
        :class:`TrainResult` with the final checkpoint and the last validation metrics.

    Raises:
        ConfigError: unknown names or impossible values in ``cfg``.
        DeviceError: ``train.device`` is a CUDA device this machine lacks.
        CheckpointError: nothing to resume, a damaged checkpoint, or another configuration.
        TrainingError: a non-finite loss, or gradient outside fp16 AMP (naming the step;
            checkpoints written stay intact).
        UserError: ``run_dir`` already holds a run and ``resume`` is False.

    Under ``torchrun`` every process calls ``train`` with the same arguments; on several machines
    ``run_dir`` must be on a file system they share (every process reads the checkpoint it resumes
    from, rank 0 writes).
    """
    run_dir = Path(run_dir)
    ctx = init_distributed(cfg.train.device, what="train.device")
    trainer = None
    try:
        trainer = _Trainer(cfg, run_dir, ctx, progress)
        trainer.start(resume)
        trainer.run()
        return TrainResult(
            checkpoint=trainer.last,
            metrics=dict(trainer.metrics),
            step=trainer.step,
            run_dir=run_dir,
            main_process=ctx.is_main,
        )
    finally:
        if trainer is not None:
            trainer.log.close()
        shutdown_distributed(ctx)
