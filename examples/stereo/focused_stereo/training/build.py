"""Build the model, the datasets and the loss of a training configuration.

Each name in a config resolves through an explicit registry below (``available_models()``,
``available_datasets()``, ``available_losses()``); an unknown name raises
:class:`~focused_stereo.errors.ConfigError` listing the known ones. Adding a dataset or a loss is
one entry in its registry.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, TypeVar

import torch
from torch import nn
from torch.utils.data import Dataset, Subset

from focused_loss import (
    BetaPrior,
    FocusedL1,
    FocusedL2,
    LinearVariance,
    MaskedL1,
    MultiScaleLoss,
    PowerPrior,
    Prior,
    UniformPrior,
)
from focused_stereo.data import transforms as T
from focused_stereo.data.datasets import (
    KITTI2015,
    FlyingThings3D,
    Middlebury2014,
    StereoDataset,
    StereoSample,
)
from focused_stereo.data.flying_shapes import FlyingShapes
from focused_stereo.errors import ConfigError, DatasetError, read_sample
from focused_stereo.models import DispFullNet
from focused_stereo.training.config import DataConfig, LossConfig, TrainConfig, parse_difficulty

__all__ = [
    "NUM_SCALES",
    "available_datasets",
    "available_losses",
    "available_models",
    "available_priors",
    "available_test_sets",
    "settings_of_test_set",
    "build_dataset",
    "build_loss",
    "build_model",
    "build_test_set",
    "check_names",
    "trained_pairs",
    "uses_confidence",
]

NUM_SCALES = 7  # DispFullNet predicts at 1/1 ... 1/64


V = TypeVar("V")


def _lookup(registry: Mapping[str, V], name: str, key: str) -> V:
    if name not in registry:
        raise ConfigError(f"unknown {key} '{name}'; available: {', '.join(sorted(registry))}")
    return registry[name]


def check_names(cfg: TrainConfig) -> None:
    """Refuse a configuration naming a model, loss, prior or training dataset that this version
    cannot build, or with loss weights that do not fit the model's scales, without building
    anything (``train --print-config`` prints only what
    :func:`~focused_stereo.training.train.train` would run).

    A dataset that needs no files (FlyingShapes) is built, which checks its parameters and
    renders nothing.

    Raises:
        ConfigError: the first unknown name, with the available ones, or the weight count.
        DatasetError: a parameter that such a dataset refuses.
    """
    _lookup(_MODELS, cfg.model.name, "model.name")
    _lookup(_LOSSES, cfg.loss.name, "loss.name")
    _lookup(_PRIORS, cfg.loss.prior, "loss.prior")
    entry = _lookup({name: _DATASETS[name] for name in available_datasets()}, cfg.data.dataset,
                    "data.dataset")
    _check_weight_count(cfg)
    if not entry.needs_root:
        build_dataset(cfg, "train")
        build_dataset(cfg, "val")


def _check_weight_count(cfg: TrainConfig) -> None:
    # The config checks that every step has as many weights as the first.
    weights = cfg.loss.weight_schedule[0][1]
    if len(weights) != NUM_SCALES:
        raise ConfigError(
            f"config key 'loss.weight_schedule' needs {NUM_SCALES} weights per step (finest "
            f"scale first), got {len(weights)} ({weights!r})"
        )


# -- models ------------------------------------------------------------------------------------
ModelFactory = Callable[[TrainConfig, bool, "torch.Generator | None"], nn.Module]

_MODELS: dict[str, ModelFactory] = {
    "dispfullnet": lambda cfg, confidence, generator: DispFullNet(
        width=cfg.model.width,
        confidence=confidence,
        confidence_hidden=cfg.model.confidence_hidden,
        max_displacement=cfg.model.max_displacement,
        generator=generator,
    ),
}


def available_models() -> list[str]:
    return sorted(_MODELS)


def build_model(cfg: TrainConfig, *, generator: torch.Generator | None = None) -> nn.Module:
    """The configured network, with confidence heads when the loss needs them.

    Args:
        cfg: the configuration (``model`` section; ``loss.name`` decides the heads).
        generator: random generator of the initialisation (``None``: torch's global one).
    """
    factory = _lookup(_MODELS, cfg.model.name, "model.name")
    return factory(cfg, uses_confidence(cfg), generator)


# -- losses ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _LossEntry:
    """How to build the per-scale loss of one ``loss.name``, and whether it needs confidence."""

    factory: Callable[[LossConfig, str], nn.Module]
    confidence: bool


_PRIORS: dict[str, Callable[[LossConfig], Prior]] = {
    "power": lambda loss: PowerPrior(gamma=loss.gamma),
    "uniform": lambda loss: UniformPrior(),
    "beta": lambda loss: BetaPrior(alpha=loss.alpha, beta=loss.beta),
}


def _prior(loss: LossConfig) -> Prior:
    return _lookup(_PRIORS, loss.prior, "loss.prior")(loss)


_LOSSES: dict[str, _LossEntry] = {
    "l1": _LossEntry(lambda loss, reduction: MaskedL1(reduction=reduction), confidence=False),
    "focused-l1": _LossEntry(
        lambda loss, reduction: FocusedL1(
            variance=LinearVariance(k=loss.k, a=loss.a), prior=_prior(loss), reduction=reduction,
            logit_penalty=loss.logit_penalty,
        ),
        confidence=True,
    ),
    "focused-l2": _LossEntry(
        lambda loss, reduction: FocusedL2(
            variance=LinearVariance(k=loss.k, a=loss.a), prior=_prior(loss), reduction=reduction,
            logit_penalty=loss.logit_penalty,
        ),
        confidence=True,
    ),
}


def available_losses() -> list[str]:
    return sorted(_LOSSES)


def available_priors() -> list[str]:
    return sorted(_PRIORS)


def uses_confidence(cfg: TrainConfig) -> bool:
    """Whether ``cfg.loss.name`` trains confidence heads (the baseline ``l1`` does not)."""
    return _lookup(_LOSSES, cfg.loss.name, "loss.name").confidence


def build_loss(cfg: TrainConfig, *, reduction: str = "mean") -> MultiScaleLoss:
    """The multi-scale loss with the weights of step 0 of ``loss.weight_schedule``.

    Args:
        cfg: the configuration (``loss`` section).
        reduction: reduction of each scale's loss (training uses ``"sum"`` and normalises by the
            valid-pixel counts of all processes itself).
    """
    entry = _lookup(_LOSSES, cfg.loss.name, "loss.name")
    # Checked for every loss, the baseline's too: a misspelt prior would otherwise be saved in
    # the run's config and surface only when a later run fine-tunes with a focused loss.
    _lookup(_PRIORS, cfg.loss.prior, "loss.prior")
    _check_weight_count(cfg)
    weights = cfg.loss.weight_schedule[0][1]
    return MultiScaleLoss(entry.factory(cfg.loss, reduction), weights=weights)


# -- datasets ----------------------------------------------------------------------------------
# make(data, root, split, transform, seed, validation): ``validation`` picks FlyingShapes' length.
DatasetFactory = Callable[
    [DataConfig, "Path | None", str, "T.Transform | None", int, bool], StereoDataset
]


class DatasetEntry(NamedTuple):
    """A registered dataset, for training and for testing.

    Attributes:
        make: builds it (see ``DatasetFactory``).
        test_split: the split :func:`build_test_set` reads.
        val_split: the split validation reads when ``data.val_split`` is null.
        needs_root: read from files under a root folder (FlyingShapes renders its scenes).
        trains: False for a dataset that is only tested on.
        test_settings: the config values its test set is built from, by ``section.key``.
    """

    make: DatasetFactory
    test_split: str
    val_split: str = "test"
    needs_root: bool = True
    trains: bool = True
    test_settings: Callable[[TrainConfig], dict[str, object]] = lambda cfg: {}


def _root(data: DataConfig) -> Path:
    if data.root is None:
        raise DatasetError(
            f"dataset '{data.dataset}' needs a folder: set data.root (e.g. --set data.root=DIR)"
        )
    return Path(data.root)


# The one registry of datasets. A test set is the test split of the same entry: FlyingShapes
# renders the held-out scenes of the config's data section (size, disparity range, difficulty,
# seed) and validates on scenes of a split of their own, so that what training monitors is not
# the test (FlyingThings3D has no such split: it validates on its test pairs); KITTI 2015 has no
# public test ground truth, so its labelled "training" pairs are tested, less those a run trained
# on (build_test_set); Middlebury 2014 is only tested on.
_DATASETS: dict[str, DatasetEntry] = {
    "flying-shapes": DatasetEntry(
        lambda data, root, split, transform, seed, validation: FlyingShapes(
            split=split,
            length=data.val_length if validation else data.length,
            size=data.size,
            max_disparity=data.max_disparity,
            difficulty=parse_difficulty(data.difficulty),
            seed=seed,
            transform=transform,
        ),
        test_split="test",
        val_split="val",
        needs_root=False,
        test_settings=lambda cfg: {
            "data.size": cfg.data.size, "data.val_length": cfg.data.val_length,
            "data.max_disparity": cfg.data.max_disparity,
            # the level, not its spelling: 0.50 and 0.5 render the same scenes
            "data.difficulty": parse_difficulty(cfg.data.difficulty), "train.seed": cfg.train.seed,
        },
    ),
    "flyingthings3d": DatasetEntry(
        lambda data, root, split, transform, seed, validation: FlyingThings3D(
            root, split=split, render_pass=data.render_pass, transform=transform, seed=seed
        ),
        test_split="test",
        test_settings=lambda cfg: {"data.render_pass": cfg.data.render_pass},
    ),
    "kitti2015": DatasetEntry(
        lambda data, root, split, transform, seed, validation: KITTI2015(
            root, split=split, transform=transform, seed=seed
        ),
        test_split="training",
    ),
    "middlebury2014": DatasetEntry(
        lambda data, root, split, transform, seed, validation: Middlebury2014(
            root, transform=transform
        ),
        test_split="all",
        trains=False,
    ),
}


def available_datasets() -> list[str]:
    """The dataset names a config can train on (``data.dataset``), sorted."""
    return sorted(name for name, entry in _DATASETS.items() if entry.trains)


def available_test_sets() -> list[str]:
    """The dataset names that :func:`build_test_set` accepts, sorted."""
    return sorted(_DATASETS)


def _test_entry(name: str) -> DatasetEntry:
    if name not in _DATASETS:
        known = ", ".join(available_test_sets())
        raise ConfigError(f"unknown dataset '{name}'; available: {known}")
    return _DATASETS[name]


def settings_of_test_set(name: str, cfg: TrainConfig) -> dict[str, object]:
    """The values of ``cfg`` that the test set of dataset ``name`` is built from
    (:func:`build_test_set`), by ``section.key``; empty for a dataset read as it is.

    Raises:
        ConfigError: an unknown name.
    """
    return _test_entry(name).test_settings(cfg)


def trained_pairs(name: str, cfg: TrainConfig, count: int) -> range:
    """The pairs of the test split of dataset ``name`` (``count`` of them) that a run of ``cfg``
    trained on: all but the last ``data.holdout`` when it trained on that very split (KITTI
    2015's labelled pairs, say), else none.

    Raises:
        ConfigError: an unknown name.
    """
    split = _test_entry(name).test_split
    if cfg.data.dataset != name or cfg.data.train_split != split:
        return range(0)
    return range(max(count - cfg.data.holdout, 0))


def build_test_set(
    name: str, root: Path | None, cfg: TrainConfig, *,
    trained_by: Sequence[TrainConfig] | None = None,
) -> Dataset:
    """The test split of dataset ``name`` (see :func:`available_test_sets`), built from the
    same registry entry as its training set, less the pairs that a run of any config of
    ``trained_by`` (default: ``cfg``) trained on (:func:`trained_pairs`).

    KITTI 2015 has no public test ground truth, so a model fine-tuned on it is tested on the
    pairs it held out (``data.holdout``, the paper's "KITTI Val"); a model that never saw KITTI,
    tested together with fine-tuned ones, is tested on the same pairs.

    Raises:
        ConfigError: an unknown name.
        DatasetError: no root where one is needed, a root where none is read, files the loader
            rejects, or no pair left that was not trained on.
        FileNotFoundError: a root without the dataset's layout.
    """
    entry = _test_entry(name)
    if entry.needs_root:
        if root is None:
            raise DatasetError(f"dataset '{name}' needs its folder: pass --root DIR")
        if not Path(root).is_dir():
            raise DatasetError(f"dataset '{name}': root {root} is not a folder")
    elif root is not None:  # a folder that would be ignored: the user meant another dataset?
        raise DatasetError(f"dataset '{name}' renders its scenes and reads no folder: drop "
                           f"--root {root}")
    try:
        dataset = entry.make(cfg.data, root, entry.test_split, None, cfg.train.seed, True)
    except ValueError as error:  # the loaders' checks of what they found (missing files...)
        raise DatasetError(f"dataset '{name}' at {root}: {error}") from None
    count = len(dataset)
    # Every run trains on the first pairs of the split, so together they trained on the longest.
    seen = max((len(trained_pairs(name, run, count)) for run in trained_by or (cfg,)), default=0)
    if seen == 0:
        return dataset
    if seen >= count:
        raise DatasetError(
            f"dataset '{name}': a checkpoint trained on all {count} pairs of split "
            f"'{entry.test_split}' (data.holdout 0), so none is left to test on; train with "
            "data.holdout > 0, or evaluate on another dataset"
        )
    return Subset(dataset, range(seen, count))


class _EpochSubset(Subset):
    """A :class:`~torch.utils.data.Subset` that forwards ``set_epoch`` to its dataset and reads
    its samples through :func:`~focused_stereo.errors.read_sample` (``label`` names the dataset
    and split in the message)."""

    def __init__(self, dataset: StereoDataset, indices: Sequence[int], label: str) -> None:
        super().__init__(dataset, indices)
        self.label = label

    def __getitem__(self, index):  # type: ignore[override]
        return read_sample(self.dataset, self.indices[index], self.label)

    def __getitems__(self, indices: list[int]) -> list:
        # Subset's batched read would go around __getitem__ (torch refuses the override alone).
        return [self[index] for index in indices]

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)


def _transform(steps: list[T.Transform]) -> T.Transform | None:
    return T.Compose(steps) if steps else None


def build_dataset(cfg: TrainConfig, role: str) -> Dataset[StereoSample]:
    """The training (``role="train"``) or validation (``role="val"``) dataset.

    Every returned dataset has ``set_epoch(epoch)`` (select the augmentation of that epoch).

    Training samples get the random crop and photometric augmentation of the config, drawn from
    a generator of ``(train.seed, index, epoch)``; validation samples are resized to
    ``data.val_resize`` when set. Validation reads ``data.val_split``, by default the dataset's
    validation split (FlyingShapes ``"val"``, FlyingThings3D ``"test"``). With
    ``data.holdout > 0`` both come from ``data.train_split``: the last ``holdout`` samples
    validate, the others train. ``data.val_limit`` keeps the first samples of the validation
    set.

    Raises:
        ConfigError: unknown dataset name or role, or validation on the training split without
            ``data.holdout``.
        DatasetError: a dataset that needs ``data.root`` without one, a bad split or parameter,
            or files that do not pair up (the dataset's message, on one line).
        FileNotFoundError: a root without the dataset's layout (the message shows it).
    """
    data = cfg.data
    entry = _lookup({name: _DATASETS[name] for name in available_datasets()}, data.dataset,
                    "data.dataset")
    root = _root(data) if entry.needs_root else None
    if role == "train":
        steps: list[T.Transform] = []
        if data.crop is not None:
            steps.append(T.RandomCrop(data.crop))
        if data.photometric:
            steps.append(T.PhotometricAugment())
        dataset = _make(
            entry.make, data, root, data.train_split, _transform(steps), cfg.train.seed, False
        )
        label = f"dataset '{data.dataset}' (split '{data.train_split}')"
        if data.holdout:
            _check_holdout(dataset, data)
            return _EpochSubset(dataset, range(len(dataset) - data.holdout), label)
        return _EpochSubset(dataset, range(len(dataset)), label)
    if role == "val":
        transform = _transform([T.Resize(data.val_resize)] if data.val_resize else [])
        if data.holdout:
            split = data.train_split
        else:
            split = entry.val_split if data.val_split is None else data.val_split
            if split == data.train_split:  # it would report the fit to the training samples
                raise ConfigError(
                    f"data.val_split '{split}' is the split training reads (data.train_split): "
                    "validate on another split, or hold samples out with data.holdout"
                )
        dataset = _make(entry.make, data, root, split, transform, cfg.train.seed,
                        not data.holdout)
        if data.holdout:
            _check_holdout(dataset, data)
            indices = range(len(dataset) - data.holdout, len(dataset))
        else:
            indices = range(len(dataset))
        if data.val_limit is not None:
            indices = indices[: data.val_limit]
        # A split without public ground truth (KITTI's testing) would fail only at the end of
        # training, when validation finds no valid pixel.
        if dataset.pairs and indices and all(dataset.pairs[i].disparity is None for i in indices):
            raise DatasetError(
                f"dataset '{data.dataset}': split '{split}' has no ground truth to validate on; "
                "set data.val_split to a labelled split, or data.holdout"
            )
        return _EpochSubset(dataset, indices, f"dataset '{data.dataset}' (split '{split}')")
    raise ConfigError(f"unknown dataset role '{role}'; available: train, val")


def _make(
    factory: DatasetFactory,
    data: DataConfig,
    root: Path | None,
    split: str,
    transform: T.Transform | None,
    seed: int,
    validation: bool,
) -> StereoDataset:
    try:
        return factory(data, root, split, transform, seed, validation)
    except ValueError as error:  # a bad argument (split, size...) or inconsistent files
        message = "; ".join(line.strip() for line in str(error).splitlines() if line.strip())
        raise DatasetError(f"dataset '{data.dataset}' (split '{split}'): {message}") from None


def _check_holdout(dataset: Dataset, data: DataConfig) -> None:
    if data.holdout >= len(dataset):
        raise ConfigError(
            f"config key 'data.holdout' ({data.holdout}) must be smaller than the "
            f"{len(dataset)} samples of split '{data.train_split}'"
        )
