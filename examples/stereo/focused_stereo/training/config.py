"""Typed training configuration: nested dataclasses, YAML presets and ``key=value`` overrides.

A configuration is a :class:`TrainConfig` with one section per concern: ``data``
(:class:`DataConfig`), ``model`` (:class:`ModelConfig`), ``loss`` (:class:`LossConfig`), ``optim``
(:class:`OptimConfig`) and ``train`` (:class:`TrainSection`). It is read from a preset name (a YAML
file shipped in ``focused_stereo/configs``) or a YAML path, then overridden by dotted
``section.key=value`` strings (the command line's ``--set``) whose values are parsed as YAML (1.1,
less its octal, base-60 and date forms: ``010`` is ten) and coerced to the field's declared type
(a text key keeps the text as written: ``data.root=1.10`` is the folder ``1.10``)::

    cfg = load_config("cpu-small", overrides=["loss.gamma=0.0", "data.crop=[64, 128]"])

Code changes a configuration with Python values instead, checked by the same rules::

    cfg = updated_config(cfg, loss={"gamma": 0.0}, data={"crop": (64, 128)})

Unknown keys and presets raise :class:`~focused_stereo.errors.ConfigError` naming the key and what
is valid. A YAML file may leave keys out; they keep the defaults below. Those are the paper's
hyper-parameters (optimiser and its schedule, batch, steps, ``k``, ``a``, ``gamma``) but for three
choices of this package: a weak ridge on the confidence logit (``loss.logit_penalty``; 0 is the
paper's loss), a hidden layer in each confidence head (``model.confidence_hidden``; 0 is the
paper's single convolution), and the scale weights and the weight decay (0), which the paper
does not give. The data section defaults to the synthetic FlyingShapes. Renamed keys
(``optim.gamma``, now ``optim.lr_decay``) are still read, with a ``DeprecationWarning`` naming the
new key. Sizes are always ``[height, width]``.

The reading and coercion are written here rather than taken from a configuration library; the
reasons, with the measurements, are in the "Configuration files" section of ``docs/stereo.rst``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

import yaml

from focused_loss import BetaPrior, FocusedL1, LinearVariance, PowerPrior
from focused_loss.functional import DEFAULT_LOGIT_PENALTY
from focused_stereo.data.datasets import FlyingThings3D
from focused_stereo.data.flying_shapes import available_difficulties
from focused_stereo.errors import ConfigError
from focused_stereo.files import atomic_write_text
from focused_stereo.training.distributed import is_device_name

__all__ = [
    "ConfigError",
    "DataConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "TrainSection",
    "available_presets",
    "config_from_dict",
    "config_to_dict",
    "config_to_yaml",
    "load_config",
    "parse_difficulty",
    "preset_path",
    "save_config",
    "updated_config",
]

# Finest scale first, as the model returns them. DispNet-family schedules move the weight from the
# coarse to the fine scales as training goes on; CRL published none, so this one is our choice.
PAPER_WEIGHT_SCHEDULE: list[tuple[int, list[float]]] = [
    (0, [0.32, 0.16, 0.08, 0.04, 0.02, 0.01, 0.005]),
    (50_000, [0.5, 0.32, 0.16, 0.08, 0.04, 0.0, 0.0]),
    (100_000, [1.0, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0]),
    (150_000, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
]


@dataclass
class DataConfig:
    """Training and validation data.

    Attributes:
        dataset: registered dataset name (``focused_stereo.training.build.available_datasets()``).
        root: dataset folder (unused by ``flying-shapes``, which renders its scenes).
        train_split: split the training samples come from.
        val_split: split of the held-out validation samples; ``None``: the dataset's own,
            ``"val"`` for ``flying-shapes`` (scenes that neither training nor ``evaluate``, which
            tests on ``"test"``, sees), ``"test"`` for ``flyingthings3d``.
        holdout: when > 0, the last ``holdout`` samples of ``train_split`` are the validation set
            (and are not trained on) instead of ``val_split``: for datasets without a labelled
            test split, such as KITTI 2015.
        val_limit: validate on at most this many samples (the first ones); ``None``: all.
        crop: random training crop ``[height, width]`` (for ``flying-shapes``, at most
            ``size``); ``None``: whole images.
        val_resize: validation images resized to ``[height, width]`` (disparity scaled
            accordingly); ``None``: native size.
        photometric: random photometric augmentation of training pairs.
        render_pass: FlyingThings3D render pass, ``"clean"`` or ``"final"``.
        size: FlyingShapes image size ``[height, width]``.
        length: number of FlyingShapes training scenes.
        val_length: number of FlyingShapes validation scenes, and of its test scenes.
        max_disparity: largest FlyingShapes disparity in pixels.
        difficulty: FlyingShapes scene difficulty: a preset name (``"easy"``, ``"medium"``...,
            see ``focused_stereo.data.flying_shapes.available_difficulties()``) or a level in
            [0, 1].
    """

    dataset: str = "flying-shapes"
    root: str | None = None
    train_split: str = "train"
    val_split: str | None = None
    holdout: int = 0
    val_limit: int | None = None
    crop: tuple[int, int] | None = None
    val_resize: tuple[int, int] | None = None
    photometric: bool = False
    render_pass: str = "clean"
    size: tuple[int, int] = (64, 128)
    length: int = 1024
    val_length: int = 64
    max_disparity: float = 16.0
    difficulty: str = "medium"


@dataclass
class ModelConfig:
    """The network (its confidence heads follow from the loss).

    Attributes:
        name: registered model name (``focused_stereo.training.build.available_models()``).
        width: channel multiplier (1.0 is the published network).
        max_displacement: correlation range at 1/4 resolution (40 is +-160 px at full resolution).
        confidence_hidden: hidden channels of each confidence head (``0``: the paper's single
            conv; see :class:`~focused_stereo.models.DispFullNet`). A checkpoint written before
            this key existed has single-conv heads and reads as ``0``.
    """

    name: str = "dispfullnet"
    width: float = 1.0
    max_displacement: int = 40
    confidence_hidden: int = 32


@dataclass
class LossConfig:
    """Multi-scale training loss.

    Attributes:
        name: ``"l1"`` (baseline, no confidence), ``"focused-l1"`` or ``"focused-l2"``.
        prior: confidence prior of the focused losses: ``"power"``, ``"uniform"`` or ``"beta"``.
        gamma: exponent of the power prior ``p(c) ~ c**gamma``.
        k: slope of the variance map ``b(c) = a - k * c``.
        a: intercept of the variance map (``a > k`` keeps ``b > 0``).
        alpha, beta: parameters of the ``"beta"`` prior ``p(c) ~ c**(alpha-1) (1-c)**(beta-1)``.
        logit_penalty: weight of the focused losses' ridge on the confidence logit, which keeps
            the confidence from saturating (``0``: the paper's loss exactly; see
            :func:`focused_loss.functional.focused_l1_loss`).
        weight_schedule: ``[step, weights]`` pairs, weights finest scale first; from ``step`` on
            (until the next pair) the scales are weighted by ``weights``. The first step is 0.
    """

    name: str = "focused-l1"
    prior: str = "power"
    gamma: float = 1.0
    k: float = 4.0
    a: float = 5.0
    alpha: float = 2.0
    beta: float = 1.0
    logit_penalty: float = DEFAULT_LOGIT_PENALTY
    weight_schedule: list[tuple[int, list[float]]] = field(
        default_factory=lambda: [(step, list(w)) for step, w in PAPER_WEIGHT_SCHEDULE]
    )


@dataclass
class OptimConfig:
    """Adam with a multi-step learning-rate schedule (stepped once per iteration).

    Attributes:
        lr: initial learning rate.
        betas: Adam's ``(beta1, beta2)``.
        weight_decay: L2 penalty added by Adam.
        milestones: iterations at which the learning rate is multiplied by ``lr_decay``.
        lr_decay: learning-rate factor at each milestone (``gamma`` of PyTorch's
            ``MultiStepLR``; the key was ``optim.gamma`` before, which is still read with a
            deprecation warning).
        clip_grad_norm: largest total L2 norm of the gradient (over all parameters) before the
            Adam step; larger gradients are scaled down to it, so that one bad batch cannot throw
            the model far off. ``None``: no clipping.
    """

    lr: float = 5e-5
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    milestones: list[int] = field(default_factory=lambda: [50_000, 100_000, 150_000])
    lr_decay: float = 0.5
    clip_grad_norm: float | None = None


@dataclass
class TrainSection:
    """The ``train`` section: how training runs.

    Attributes:
        batch_size: samples per step *per process*; under ``torchrun`` the global batch is
            ``batch_size * WORLD_SIZE``.
        iterations: optimiser steps in total.
        seed: seeds the initialisation and, with the epoch and sample index, the data order and
            augmentation (so a resumed run sees the same batches).
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        amp: mixed precision of the training steps on CUDA (ignored, with a warning, on CPU);
            validation runs in float32.
        amp_dtype: ``"bfloat16"`` or ``"float16"`` (the latter with gradient scaling).
        channels_last: channels-last memory format for the model and inputs.
        workers: DataLoader worker processes.
        log_every: steps between log records (and progress-bar updates of loss / EPE); 0:
            no training records (validations are still logged).
        val_every: steps between validations (0: only at the end).
        val_batch_size: validation batch size.
        ckpt_every: steps between checkpoints (0: only at the end).
        keep_checkpoints: numbered ``step_XXXXXXX.pt`` snapshots kept besides ``last.pt``.
        init_from: checkpoint whose model weights initialise training (fine-tuning; a baseline
            checkpoint may start a confidence model, whose heads then start untrained);
            ``None``: random initialisation. Ignored when resuming.
    """

    batch_size: int = 8
    iterations: int = 170_000
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    amp_dtype: str = "bfloat16"
    channels_last: bool = False
    workers: int = 4
    log_every: int = 100
    val_every: int = 10_000
    val_batch_size: int = 1
    ckpt_every: int = 5_000
    keep_checkpoints: int = 2
    init_from: str | None = None


@dataclass
class TrainConfig:
    """The whole configuration of a training run; see each section's class."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainSection = field(default_factory=TrainSection)


# torch.Generator.manual_seed takes at most 64 bits; the data order seeds one with seed + epoch,
# so the signed half leaves room for the epoch.
_MAX_SEED = 2**63 - 1

# Old key -> new key. Files and checkpoints written before a rename still load: the old key is
# read as the new one, with a DeprecationWarning.
_RENAMED = {"optim.gamma": "optim.lr_decay"}

# Key added later -> the value that files written before it were made with (their missing key
# must not take today's default: the weights would not fit).
_ADDED = {"model.confidence_hidden": 0}

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}
_NONE = {"none", "null", "~", ""}


def _type_name(tp: Any) -> str:
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert a YAML value to the field type ``tp``; ConfigError naming ``key`` if it cannot."""

    def fail() -> ConfigError:
        return ConfigError(f"config key '{key}': expected {_type_name(tp)}, got {value!r}")

    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):
        members = [a for a in args if a is not type(None)]
        if type(None) in args and (
            value is None or (isinstance(value, str) and value.strip().lower() in _NONE)
        ):
            return None
        (member,) = members  # fields are at most "X | None"
        return _coerce(value, member, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise fail()
    if tp is int:
        if isinstance(value, bool):
            raise fail()
        if isinstance(value, int):
            return int(value)  # a plain int, not the reader's _ReadInt
        if isinstance(value, str):
            try:
                return int(value)  # exactly: float() would round a long one ("010" is ten)
            except ValueError:
                pass
        try:
            number = float(value)  # "5e4" (a string to YAML) or 50000.0
        except (TypeError, ValueError, OverflowError):
            raise fail() from None
        if not number.is_integer():
            raise fail()
        return int(number)
    if tp is float:
        if isinstance(value, bool):
            raise fail()
        try:
            return float(value)  # YAML reads "5e-5" (no dot) as a string
        except (TypeError, ValueError, OverflowError):  # an int beyond float's range
            raise fail() from None
    if tp is str:
        if isinstance(value, (_ReadInt, _ReadFloat)):
            return value.text  # "1.10" is a folder's name, not the number 1.1
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise fail()
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise fail()
        if origin is list:
            return [_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
        if len(value) != len(args):
            raise ConfigError(
                f"config key '{key}': expected {len(args)} values, got {len(value)} ({value!r})"
            )
        return tuple(
            _coerce(v, t, f"{key}[{i}]") for i, (v, t) in enumerate(zip(value, args, strict=True))
        )
    raise TypeError(f"unsupported config field type {tp!r} for '{key}'")


def _renamed(key: str, where: str, warn: bool = True) -> str:
    """The current name of ``key`` (warning, naming ``where`` it came from, if it is an old one)."""
    new = _RENAMED.get(key)
    if new is None or not warn:
        return new or key
    warnings.warn(
        f"{where}: config key '{key}' is deprecated, use '{new}' instead (it was renamed so "
        f"that it is not mistaken for loss.gamma, the prior's exponent)",
        DeprecationWarning,
        stacklevel=4,
    )
    return new


def _rename_old_keys(data: dict[str, Any], where: str, warn: bool = True) -> dict[str, Any]:
    """``data`` (nested section mappings) with renamed keys under their current names."""
    data = dict(data)
    for old, new in _RENAMED.items():
        section, old_key = old.split(".")
        values = data.get(section)
        if not isinstance(values, dict) or old_key not in values:
            continue
        new_key = _renamed(old, where, warn).split(".")[1]
        if new_key in values:
            raise ConfigError(f"{where}: config keys '{old}' and '{new}' are the same; give one")
        data[section] = {new_key if k == old_key else k: v for k, v in values.items()}
    return data


def _with_added_keys(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with every key of ``_ADDED`` it lacks set to the value it was written with."""
    data = dict(data)
    for key, value in _ADDED.items():
        section, name = key.split(".")
        values = data.get(section)
        if isinstance(values, dict) and name not in values:
            data[section] = {**values, name: value}
    return data


def _from_mapping(cls: type, data: Any, prefix: str) -> Any:
    """Build dataclass ``cls`` from a mapping, strictly: unknown keys raise ConfigError."""
    where = prefix.removesuffix(".") or "the config"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"'{where}' must be a mapping of keys to values, got {data!r}")
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(
            f"unknown config key '{prefix}{unknown[0]}'; valid keys in {where}: {', '.join(names)}"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _from_mapping(tp, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _coerce(value, tp, f"{prefix}{name}")
    return cls(**kwargs)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def config_to_dict(cfg: TrainConfig) -> dict[str, dict[str, Any]]:
    """The configuration as plain YAML-able types (tuples become lists)."""
    return _plain(dataclasses.asdict(cfg))


def config_from_dict(data: dict[str, Any], *, saved: bool = False) -> TrainConfig:
    """Build and validate a :class:`TrainConfig` from nested mappings (missing keys: defaults).

    Renamed keys are read as their new names, with a DeprecationWarning. ``saved`` marks a config
    this package wrote itself (a checkpoint's): renamed keys are read silently, as the user has
    nothing to rename, and a key added since it was written takes the value it was made with.
    """
    if isinstance(data, dict):
        data = _rename_old_keys(data, "config", warn=not saved)
        if saved:
            data = _with_added_keys(data)
    cfg = _from_mapping(TrainConfig, data, "")
    _validate(cfg)
    return cfg


def updated_config(cfg: TrainConfig, **sections: dict[str, Any]) -> TrainConfig:
    """``cfg`` with some values replaced, e.g. ``updated_config(cfg, optim={"lr": 5e-4})``.

    Values are Python objects (sizes as tuples or lists); each is coerced and validated as if it
    came from a YAML file, and unknown sections or keys raise
    :class:`~focused_stereo.errors.ConfigError` naming them.
    """
    data: dict[str, Any] = config_to_dict(cfg)
    for section, values in sections.items():
        data[section] = {**data.get(section, {}), **values}
    return config_from_dict(data)


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping: PyYAML keeps the last
    copy, so a repeated section would silently drop every key of the first."""


def _unique_key_mapping(loader: _StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    first_line: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # "<<: *anchor": construct_mapping merges
            continue  # it, under the keys given here
        key = loader.construct_object(key_node)
        try:
            seen = first_line.get(key)
        except TypeError:  # an unhashable key: PyYAML's own error below names it
            continue
        line = key_node.start_mark.line + 1
        if seen is not None:
            raise ConfigError(f"line {line}: key {key!r} is given twice (first on line {seen}); "
                              "give each key once")
        first_line[key] = line
    return loader.construct_mapping(node)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_key_mapping)

# PyYAML reads YAML 1.1, where a leading zero means octal ("seed: 010" is 8), digits joined by
# colons are base 60 ("1:30" is 90) and "2024-01-01" is a date. No config value means any of
# them, so those scalars stay text: an int key then reads "010" as 10, a path keeps its name.
_DROPPED_TAGS = {f"tag:yaml.org,2002:{name}" for name in ("int", "float", "timestamp")}
_StrictLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag not in _DROPPED_TAGS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:int",
    re.compile(r"^[-+]?(?:0|[1-9][0-9_]*|0b[01_]+|0x[0-9a-fA-F_]+)$"),
    list("-+0123456789"),
)
_StrictLoader.add_implicit_resolver(  # YAML 1.1's floats less base 60
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+][0-9]+)?
                    |\.[0-9][0-9_]*(?:[eE][-+][0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


class _ReadInt(int):
    """An int read from YAML, with the text it was written as (``text``)."""

    text: str


class _ReadFloat(float):
    """A float read from YAML, with the text it was written as (``text``)."""

    text: str


def _keeping_text(kind: type[_ReadInt] | type[_ReadFloat],
                  construct: Callable[[Any, yaml.ScalarNode], Any]) -> Callable[..., Any]:
    """A constructor of ``kind`` that also keeps the scalar's text: YAML cannot know that a key
    is text, so it reads ``root: 1.10`` as 1.1, whose spelling is another folder's; _coerce
    gives a text key the text as written."""

    def construct_keeping_text(loader: _StrictLoader, node: yaml.ScalarNode) -> Any:
        value = kind(construct(loader, node))
        value.text = node.value
        return value

    return construct_keeping_text


_StrictLoader.add_constructor("tag:yaml.org,2002:int",
                              _keeping_text(_ReadInt, yaml.SafeLoader.construct_yaml_int))
_StrictLoader.add_constructor("tag:yaml.org,2002:float",
                              _keeping_text(_ReadFloat, yaml.SafeLoader.construct_yaml_float))


def _read_yaml(text: str) -> Any:
    """``text`` parsed as YAML (safe types only), a repeated key refused with ConfigError."""
    return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass


def _yaml_problem(error: yaml.YAMLError) -> str:
    """What PyYAML found, and where, on one line: its own message spans several."""
    if not isinstance(error, yaml.MarkedYAMLError):
        return str(error).splitlines()[0]
    mark = error.problem_mark
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
    return f"{where}{error.problem}{f' {error.context}' if error.context else ''}"


def _apply_override(data: dict[str, Any], override: str) -> None:
    key, sep, raw = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {override!r} is not of the form section.key=value")
    key = _renamed(key, f"override {override!r}")
    parts = key.split(".")
    cls: Any = TrainConfig
    node = data
    for depth, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(cls)]
        where = ".".join(parts[:depth]) or "the config"
        if part not in names:
            raise ConfigError(
                f"unknown config key '{key}'; valid keys in {where}: {', '.join(names)}"
            )
        tp = get_type_hints(cls)[part]
        last = depth == len(parts) - 1
        if dataclasses.is_dataclass(tp) != (not last):
            kind = "a section" if last else "a value, not a section"
            raise ConfigError(f"config key '{'.'.join(parts[: depth + 1])}' is {kind}")
        if last:
            try:
                node[part] = _read_yaml(raw)
            except ConfigError as error:
                raise ConfigError(f"override {override!r}: {error}") from None
            except yaml.YAMLError as error:
                raise ConfigError(
                    f"override {override!r}: value is not valid YAML ({_yaml_problem(error)})"
                ) from None
        else:
            if node.get(part) is None:  # absent, or an empty section in the YAML file
                node[part] = {}
            child = node[part]
            if not isinstance(child, dict):
                raise ConfigError(f"'{'.'.join(parts[: depth + 1])}' must be a mapping")
            node, cls = child, tp


def _presets_dir() -> Any:
    return resources.files("focused_stereo") / "configs"


def available_presets() -> list[str]:
    """Names of the shipped presets (``load_config`` accepts each)."""
    return sorted(
        entry.name.removesuffix(".yaml")
        for entry in _presets_dir().iterdir()
        if entry.name.endswith(".yaml")
    )


def preset_path(name: str) -> Path:
    """Path of the shipped preset ``name``; ConfigError listing the presets if there is none."""
    if name not in available_presets():
        raise ConfigError(
            f"unknown preset '{name}'; available presets: {', '.join(available_presets())} "
            "(or give the path of a YAML file)"
        )
    return Path(str(_presets_dir() / f"{name}.yaml"))


def load_config(name_or_path: str | Path, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a preset (by name) or a YAML file, apply ``section.key=value`` overrides, validate.

    Args:
        name_or_path: a name from :func:`available_presets` or the path of a YAML file.
        overrides: dotted assignments such as ``"loss.gamma=0.5"``; values are parsed as YAML
            (``[384, 768]``, ``null``, ``true``) and coerced to the field's type.

    Raises:
        ConfigError: unknown preset, unreadable file, unknown key, bad value.
    """
    text = str(name_or_path)
    path = Path(text)
    looks_like_path = (
        isinstance(name_or_path, Path) or text.endswith((".yaml", ".yml")) or "/" in text
    )
    if not looks_like_path:
        path = preset_path(text)
    if not path.is_file():
        raise ConfigError(
            f"config file not found: {path} (presets: {', '.join(available_presets())})"
        )
    try:
        data = _read_yaml(path.read_text(encoding="utf-8")) or {}  # not the locale's
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not a readable YAML config ({_yaml_problem(error)})") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: not a readable YAML config ({error})".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: a config must be a mapping of sections, got {type(data).__name__}"
        )
    data = _rename_old_keys(data, str(path))
    for override in overrides:
        _apply_override(data, override)
    try:
        return config_from_dict(data)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def config_to_yaml(cfg: TrainConfig) -> str:
    """The fully resolved configuration as YAML (``load_config`` of a file with it reads it
    back)."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def save_config(cfg: TrainConfig, path: Path) -> None:
    """Write :func:`config_to_yaml` to ``path`` (atomically: a resume rewrites it)."""
    atomic_write_text(path, config_to_yaml(cfg))


def _check_loss_parts(loss: LossConfig) -> None:
    """Builds the loss's parts once, so each value is checked by the rule of the object that
    uses it (the library's constructors), not by a copy of that rule here."""
    parts = (
        ("loss.k, loss.a", lambda: LinearVariance(k=loss.k, a=loss.a)),
        ("loss.gamma", lambda: PowerPrior(gamma=loss.gamma)),
        ("loss.alpha, loss.beta", lambda: BetaPrior(alpha=loss.alpha, beta=loss.beta)),
        ("loss.logit_penalty", lambda: FocusedL1(logit_penalty=loss.logit_penalty)),
    )
    for keys, build in parts:
        try:
            build()
        except (TypeError, ValueError) as error:
            raise ConfigError(f"config key {keys}: {error}") from None


def _finite(value: Any) -> bool:
    """No infinite or NaN number in ``value`` (a number, or lists and tuples of them)."""
    if isinstance(value, (list, tuple)):
        return all(map(_finite, value))
    return not isinstance(value, float) or math.isfinite(value)


def _check(condition: bool, key: str, requirement: str, value: Any) -> None:
    """Refuse ``value`` unless ``condition`` holds, and any infinite or NaN number in it: every
    number of a config is finite, and ``inf > 0`` would pass most range tests."""
    if not _finite(value):
        raise ConfigError(f"config key '{key}' must be finite, got {value!r}")
    if not condition:
        raise ConfigError(f"config key '{key}' must be {requirement}, got {value!r}")


def parse_difficulty(text: str) -> str | float:
    """``data.difficulty`` (a preset name or a level in [0, 1], kept as text by the config) as
    :class:`~focused_stereo.data.flying_shapes.FlyingShapes` takes it.

    Loading a config checks the key with it, and training and evaluation both build FlyingShapes
    through it; one parser keeps them agreeing.

    Raises:
        ConfigError: neither a preset name nor a number in [0, 1].
    """
    if text in available_difficulties():
        return text
    try:
        level = float(text)
    except ValueError:
        level = -1.0
    if not 0.0 <= level <= 1.0:
        raise ConfigError(
            f"config key 'data.difficulty' must be a level in [0, 1] or one of "
            f"{', '.join(available_difficulties())}, got {text!r}"
        )
    return level


def _validate(cfg: TrainConfig) -> None:
    """Range checks that do not need the registries (names are checked when building)."""
    data, loss, optim, run = cfg.data, cfg.loss, cfg.optim, cfg.train
    for key, size in (
        ("data.crop", data.crop),
        ("data.val_resize", data.val_resize),
        ("data.size", data.size),
    ):
        _check(size is None or min(size) > 0, key, "positive [height, width]", size)
    # FlyingShapes renders every scene at data.size: a larger crop would fail at the first batch,
    # after the run folder is written.
    _check(
        data.dataset != "flying-shapes" or data.crop is None
        or all(c <= s for c, s in zip(data.crop, data.size, strict=True)),
        "data.crop",
        f"within data.size {list(data.size)} for flying-shapes",
        data.crop,
    )
    _check(data.holdout >= 0, "data.holdout", ">= 0", data.holdout)
    _check(
        data.val_limit is None or data.val_limit > 0,
        "data.val_limit",
        "> 0 or null",
        data.val_limit,
    )
    _check(data.length > 0, "data.length", "> 0", data.length)
    _check(data.val_length > 0, "data.val_length", "> 0", data.val_length)
    _check(data.max_disparity > 0, "data.max_disparity", "> 0", data.max_disparity)
    # A dataset's own keys are checked whichever dataset the config names: a run on another
    # dataset ignores them, but evaluation, a continued study or the next edit of data.dataset
    # reads them.
    parse_difficulty(data.difficulty)
    passes = FlyingThings3D.render_passes
    _check(data.render_pass in passes, "data.render_pass",
           " or ".join(map(repr, passes)), data.render_pass)
    _check(cfg.model.width > 0, "model.width", "> 0", cfg.model.width)
    _check(
        cfg.model.max_displacement >= 0,
        "model.max_displacement",
        ">= 0",
        cfg.model.max_displacement,
    )
    _check(
        cfg.model.confidence_hidden >= 0,
        "model.confidence_hidden",
        ">= 0",
        cfg.model.confidence_hidden,
    )
    _check_loss_parts(loss)
    schedule = loss.weight_schedule
    _check(
        len(schedule) > 0 and schedule[0][0] == 0,
        "loss.weight_schedule",
        "a non-empty list of [step, weights] starting at step 0",
        schedule,
    )
    steps = [step for step, _ in schedule]
    _check(steps == sorted(set(steps)), "loss.weight_schedule", "in increasing step order", steps)
    for step, weights in schedule:
        _check(
            len(weights) == len(schedule[0][1]),
            "loss.weight_schedule",
            "lists of weights of one length",
            schedule,
        )
        _check(
            all(w >= 0 for w in weights) and sum(weights) > 0,
            f"loss.weight_schedule (step {step})",
            "finite, >= 0 and not all 0",
            weights,
        )
    _check(optim.lr > 0, "optim.lr", "finite and > 0", optim.lr)
    _check(all(0 <= b < 1 for b in optim.betas), "optim.betas", "in [0, 1)", optim.betas)
    _check(optim.weight_decay >= 0, "optim.weight_decay", ">= 0", optim.weight_decay)
    _check(
        optim.clip_grad_norm is None
        or optim.clip_grad_norm > 0,
        "optim.clip_grad_norm",
        "finite and > 0, or null",
        optim.clip_grad_norm,
    )
    _check(
        optim.lr_decay > 0,
        "optim.lr_decay",
        "finite and > 0",
        optim.lr_decay,
    )
    _check(
        optim.milestones == sorted(set(optim.milestones)) and min(optim.milestones, default=0) >= 0,
        "optim.milestones",
        "increasing steps >= 0",
        optim.milestones,
    )
    _check(run.batch_size > 0, "train.batch_size", "> 0", run.batch_size)
    _check(run.val_batch_size > 0, "train.val_batch_size", "> 0", run.val_batch_size)
    _check(run.iterations >= 0, "train.iterations", ">= 0", run.iterations)
    _check(0 <= run.seed <= _MAX_SEED, "train.seed", "in [0, 2**63 - 1]", run.seed)
    _check(
        is_device_name(run.device),
        "train.device",
        "'auto', 'cpu', 'cuda' or 'cuda:N'",
        run.device,
    )
    _check(
        run.amp_dtype in ("bfloat16", "float16"),
        "train.amp_dtype",
        "'bfloat16' or 'float16'",
        run.amp_dtype,
    )
    for key, value in (
        ("workers", run.workers),
        ("log_every", run.log_every),
        ("val_every", run.val_every),
        ("ckpt_every", run.ckpt_every),
        ("keep_checkpoints", run.keep_checkpoints),
    ):
        _check(value >= 0, f"train.{key}", ">= 0", value)
