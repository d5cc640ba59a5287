"""Training checkpoints: their schema, atomic writes, validated reads, loading a trained model.

A checkpoint holds plain containers and tensors (readable with ``weights_only=True``, so loading
never runs pickled code); :func:`training_state` builds it and :func:`restore_training_state`
reads it back into the training objects::

    {"format": "focused-stereo-checkpoint", "version": 2, "step": int,
     "config": {...},                     # the resolved TrainConfig as plain types
     "model": state_dict, "optimizer": state_dict, "scheduler": state_dict,
     "scaler": state_dict | None,         # fp16 GradScaler
     "rng": {"python", "numpy", "torch", "cuda"},   # global generator states
     "data": {"seed", "epoch", "batch", "world_size"},  # position in the data stream (a
                                          # function of the step) and the number of processes
     "metrics": {...},                    # the last validation's metrics
     "metrics_step": int | None,          # the step they were measured at (None: unknown)
     "log_window": {"loss", "steps", "epe"}}  # sums of the steps since the last train record

``torch.load`` does not check the CRCs of the zip file ``torch.save`` writes, so damaged bytes
would load as wrong weights. The file is therefore an envelope around the ``torch.save`` bytes of
that dict (the *payload*) and their SHA-256, verified on every read::

    {"format": "focused-stereo-checkpoint", "version": 2, "sha256": hex, "payload": uint8 tensor}

(a tensor rather than ``bytes``, which ``weights_only`` loading refuses before torch 2.5).

Version 1 files (the dict itself, without checksum) are still read, with a warning.

Files are written with :func:`focused_stereo.files.atomic_write` (a temporary file
``.<name>.<random>.tmp`` in the same folder, renamed over the target), so a crash while saving
leaves the previous checkpoint intact; a process killed while saving leaves the temporary, which
:func:`remove_stale_temporaries` deletes.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import re
import time
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from focused_stereo.errors import CheckpointError
from focused_stereo.files import TEMPORARY_PATTERN, atomic_write
from focused_stereo.training.config import (
    ConfigError,
    TrainConfig,
    config_from_dict,
    config_to_dict,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "CheckpointError",
    "atomic_save",
    "capture_rng",
    "config_differences",
    "load_model",
    "load_state_into",
    "read_checkpoint",
    "remove_stale_temporaries",
    "restore_rng",
    "restore_training_state",
    "training_state",
]

FORMAT = "focused-stereo-checkpoint"
VERSION = 2
_UNCHECKED_VERSION = 1  # the payload dict itself, without checksum; still read
_REQUIRED = ("step", "config", "model", "optimizer", "scheduler", "rng", "data")
_TEMPORARY = re.compile(TEMPORARY_PATTERN)


def atomic_save(obj: dict[str, Any], path: Path) -> None:
    """Save ``obj`` as the payload of a checksummed envelope (see the module docstring).

    It goes to a temporary file next to ``path``, is fsynced, then renamed over ``path``.
    """
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    payload = buffer.getvalue()
    envelope = {
        "format": FORMAT,
        "version": VERSION,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": torch.frombuffer(bytearray(payload), dtype=torch.uint8),
    }
    atomic_write(path, lambda file: torch.save(envelope, file))


def remove_stale_temporaries(folder: str | os.PathLike, min_age_s: float = 60.0, *,
                             of: Sequence[str] | None = None) -> list[Path]:
    """Delete the temporaries of atomic writes left in ``folder`` by killed processes.

    Only files named as :mod:`focused_stereo.files` names them and not modified for
    ``min_age_s`` seconds are removed (a live writer touches its file as it writes); with
    ``of``, only the temporaries of the files of these names (in a folder that holds others'
    files too, a user's own ``.notes.20240101.tmp`` is not one). Call it before a run writes
    again.
    Returns the removed paths; a missing folder has none.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    owned = None if of is None else {f".{name}" for name in of}
    removed = []
    now = time.time()
    with os.scandir(folder) as entries:
        for entry in entries:
            if not (_TEMPORARY.fullmatch(entry.name) and entry.is_file(follow_symlinks=False)):
                continue
            if owned is not None and entry.name.rsplit(".", 2)[0] not in owned:
                continue
            try:
                if now - entry.stat(follow_symlinks=False).st_mtime < min_age_s:
                    continue
                os.unlink(entry.path)
            except FileNotFoundError:  # renamed into place or removed meanwhile
                continue
            removed.append(Path(entry.path))
    return sorted(removed)


def capture_rng() -> dict[str, Any]:
    """The states of the global Python, NumPy, torch CPU and CUDA generators."""
    # The legacy global generator is saved on purpose: user code (a custom transform) may use it.
    numpy_state = np.random.get_state(legacy=False)  # noqa: NPY002
    return {
        "python": random.getstate(),
        "numpy": {
            "key": torch.from_numpy(numpy_state["state"]["key"].astype(np.int64)),
            "pos": int(numpy_state["state"]["pos"]),
            "has_gauss": int(numpy_state["has_gauss"]),
            "gauss": float(numpy_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng` (CUDA states only when this machine has as many GPUs)."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy_state = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        {
            "bit_generator": "MT19937",
            "state": {
                "key": numpy_state["key"].numpy().astype(np.uint32),
                "pos": numpy_state["pos"],
            },
            "has_gauss": numpy_state["has_gauss"],
            "gauss": numpy_state["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if (
        state["cuda"]
        and torch.cuda.is_available()
        and torch.cuda.device_count() == len(state["cuda"])
    ):
        torch.cuda.set_rng_state_all(state["cuda"])


def training_state(
    *,
    step: int,
    config: TrainConfig,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    scaler: torch.amp.GradScaler,
    batches_per_epoch: int,
    world_size: int,
    metrics: dict[str, float],
    metrics_step: int | None = None,
    log_window: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint payload of a run after ``step`` optimiser steps (see the module docstring);
    the global generators are captured now."""
    epoch, batch = divmod(step, batches_per_epoch)
    return {
        "format": FORMAT,
        "version": VERSION,
        "step": step,
        "config": config_to_dict(config),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else None,
        "rng": capture_rng(),
        "data": {"seed": config.train.seed, "epoch": epoch, "batch": batch,
                 "world_size": world_size},
        "metrics": metrics,
        "metrics_step": metrics_step,
        "log_window": log_window,
    }


def restore_training_state(
    state: dict[str, Any],
    path: Path,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    scaler: torch.amp.GradScaler,
) -> int:
    """Load a :func:`read_checkpoint` payload into the training objects and the global
    generators; returns its step.

    Raises:
        CheckpointError: a bad step, weights of another architecture, or parts that do not fit
            these objects (a checksummed file written by other code); one line naming ``path``.
    """
    step = state["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CheckpointError(f"{path}: checkpoint step must be an integer >= 0, got {step!r}")
    load_state_into(model, state["model"], path)
    try:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if state["scaler"] is not None:
            scaler.load_state_dict(state["scaler"])
        restore_rng(state["rng"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        if isinstance(error, KeyError):
            reason = f"no {reason}"
        raise CheckpointError(
            f"{path}: cannot restore the training state ({reason[:200]})"
        ) from None
    return step


def _load(source: Path | io.BytesIO, path: Path, map_location: Any) -> Any:
    try:
        return torch.load(source, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for damaged files; all mean "unreadable"
        text = str(error).strip()
        # The exception's type and its first sentence: some errors say only a pickle key
        # (KeyError '105'), others a paragraph of advice after the cause.
        first = text.splitlines()[0].split(". ")[0].rstrip(".") if text else ""
        reason = f"{type(error).__name__}: {first}" if first else type(error).__name__
        marker = "WeightsUnpickler error:"
        if marker in text:
            # Only the cause: torch's first line advises weights_only=False, which would run
            # whatever code the file holds.
            cause = text.split(marker, 1)[1].strip().splitlines()
            reason = "torch.load(weights_only=True) refused it" + (f": {cause[0]}" if cause else "")
        if len(reason) > 200:
            reason = reason[:197] + "..."
        raise CheckpointError(f"{path}: not a readable checkpoint ({reason})") from None


def read_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint's payload; its ``"config"`` becomes a
    :class:`~focused_stereo.training.config.TrainConfig`.

    A version 1 file (no checksum) is read with a warning.

    Raises:
        CheckpointError: the file is missing, unreadable, damaged (its SHA-256 does not match),
            not a checkpoint of this format, or holds an invalid configuration. The message is
            one line naming the file.
    """
    path = Path(path)
    if path.is_dir():  # a run folder, most likely: name the file inside it
        last = path / "checkpoints" / "last.pt"
        hint = f"; its run's newest checkpoint is {last}" if last.is_file() else ""
        raise CheckpointError(f"{path}: a folder, not a checkpoint file{hint}")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:  # torch.load would say only "EOFError"
        raise CheckpointError(f"{path}: not a readable checkpoint (an empty file); copy it again "
                              "or use another")
    # The envelope stays on the CPU (its payload is bytes); version 1 files load as they are.
    state = _load(path, path, "cpu")
    if isinstance(state, dict) and state.get("version") == _UNCHECKED_VERSION:
        state = _load(path, path, map_location)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a focused-stereo checkpoint")
    if state.get("version") == _UNCHECKED_VERSION:
        warnings.warn(
            f"{path}: checkpoint format version 1 has no checksum; damage would go unnoticed",
            stacklevel=2,
        )
    elif state.get("version") == VERSION:
        payload, digest = state.get("payload"), state.get("sha256")
        if not (isinstance(payload, torch.Tensor) and payload.dtype == torch.uint8
                and payload.dim() == 1 and isinstance(digest, str)):
            raise CheckpointError(f"{path}: checkpoint lacks its payload or SHA-256")
        payload = payload.numpy().tobytes()
        if hashlib.sha256(payload).hexdigest() != digest:
            raise CheckpointError(f"{path}: checkpoint is damaged (SHA-256 does not match)")
        state = _load(io.BytesIO(payload), path, map_location)
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: checkpoint payload is not a dict")
    else:
        version = state.get("version")
        newer = isinstance(version, int) and version > VERSION
        raise CheckpointError(
            f"{path}: checkpoint format version {version!r}, this code reads "
            f"{_UNCHECKED_VERSION} and {VERSION}"
            + ("; it was written by a newer focused-stereo: upgrade to read it" if newer else "")
        )
    absent = [key for key in _REQUIRED if key not in state]
    if absent:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(absent)}")
    try:
        # Written by this package, maybe before a key was renamed: nothing for the user to fix.
        state["config"] = config_from_dict(state["config"], saved=True)
    except ConfigError as error:
        raise CheckpointError(f"{path}: checkpoint holds an invalid config ({error})") from None
    return state


# What only a model with confidence heads, trained with a focused loss, reads.
_CONFIDENCE_KEYS = (("model", "confidence_hidden"), *(
    ("loss", key) for key in ("prior", "gamma", "k", "a", "alpha", "beta", "logit_penalty")))


def config_differences(
    saved: TrainConfig, current: TrainConfig, sections: Iterable[str],
    ignore: Iterable[str] = (),
) -> list[str]:
    """``"section.key: saved -> current"`` for every differing key in the given sections, less
    the ``"section.key"`` names in ``ignore``.

    Keys that configure only the confidence heads and the focused loss (the head shape, the prior,
    the variance map, the logit penalty) are left out when either side has no heads: an L1
    baseline resumes, or starts a model with heads, whatever they say. (Where one side has heads
    and the other not, ``loss.name`` differs, and is reported when ``loss`` is compared.)
    """
    from focused_stereo.training.build import uses_confidence

    saved_dict, current_dict = config_to_dict(saved), config_to_dict(current)
    if not (uses_confidence(saved) and uses_confidence(current)):
        for config in (saved_dict, current_dict):
            for section, key in _CONFIDENCE_KEYS:
                config[section].pop(key)
    ignored = set(ignore)
    return [
        f"{section}.{key}: {saved_dict[section][key]!r} -> {current_dict[section][key]!r}"
        for section in sections
        for key in saved_dict[section]
        if saved_dict[section][key] != current_dict[section][key]
        and f"{section}.{key}" not in ignored
    ]


def load_state_into(
    model: nn.Module,
    state_dict: dict[str, Any],
    path: Path,
    *,
    allow_missing_confidence: bool = False,
) -> list[str]:
    """Load weights, raising CheckpointError when they were made for another architecture or
    are not finite.

    With ``allow_missing_confidence`` a checkpoint without confidence heads (a baseline) may
    initialise a model with them; the heads keep their initialisation. Returns the keys left out.
    """
    model_keys = model.state_dict()
    missing = [k for k in model_keys if k not in state_dict]
    unexpected = [k for k in state_dict if k not in model_keys]
    tolerated = [
        k for k in missing if allow_missing_confidence and k.startswith("confidence_heads.")
    ]
    untolerated = [k for k in missing if k not in tolerated]
    mismatched = [
        k
        for k in state_dict
        if k in model_keys and tuple(state_dict[k].shape) != tuple(model_keys[k].shape)
    ]
    if untolerated or unexpected or mismatched:
        details = (
            [f"missing {k}" for k in untolerated[:2]]
            + [f"unexpected {k}" for k in unexpected[:2]]
            + [
                f"shape of {k} {tuple(state_dict[k].shape)} vs {tuple(model_keys[k].shape)}"
                for k in mismatched[:2]
            ]
        )
        raise CheckpointError(
            f"{path}: weights were made for another model configuration ({'; '.join(details)})"
        )
    # A model with NaN or infinite weights predicts NaN everywhere: refused here, by name, rather
    # than by the metrics deep inside an evaluation (or not at all in a prediction's files).
    broken = [k for k, v in state_dict.items()
              if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if broken:
        more = f" and {len(broken) - 1} more" if len(broken) > 1 else ""
        raise CheckpointError(f"{path}: the weights are not finite ({broken[0]}{more})")
    model.load_state_dict(state_dict, strict=not tolerated)
    return tolerated


def load_model(
    path: str | os.PathLike, map_location: Any = "cpu", *, expected: TrainConfig | None = None
) -> tuple[nn.Module, TrainConfig]:
    """Rebuild the trained model of a checkpoint, in eval mode, with its configuration.

    Args:
        path: a checkpoint written by :func:`focused_stereo.training.train.train`.
        map_location: where the weights go (as in :func:`torch.load`).
        expected: when given, the architecture it configures (the ``model`` section and whether
            the loss needs confidence heads) must be the checkpoint's.

    Raises:
        CheckpointError: missing or corrupt file, a configuration this version cannot build,
            weights that do not fit the configuration stored with them or are not finite, or a
            configuration other than ``expected``.
    """
    # build imports the model and the datasets; only loading a model needs them.
    from focused_stereo.training.build import build_model, uses_confidence

    path = Path(path)
    state = read_checkpoint(path, map_location=map_location)
    cfg: TrainConfig = state["config"]
    if expected is not None:
        differences = config_differences(cfg, expected, ("model",))
        if uses_confidence(cfg) != uses_confidence(expected):
            differences.append(f"loss.name: {cfg.loss.name!r} -> {expected.loss.name!r}")
        if differences:
            raise CheckpointError(
                f"{path}: checkpoint made for another model configuration "
                f"({'; '.join(differences)})"
            )
    try:
        model = build_model(cfg)
    except ConfigError as error:  # e.g. a model name this version does not know
        raise CheckpointError(f"{path}: {error}") from None
    load_state_into(model, state["model"], path)
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    return model.eval(), cfg
