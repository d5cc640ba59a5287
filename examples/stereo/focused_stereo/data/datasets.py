"""Stereo datasets: one base class, each dataset declaring its layout and its disparity reader.

Every dataset returns :class:`StereoSample` ``(left, right, disparity, valid, meta)``:

* ``left``, ``right``: ``[3, H, W]`` float32 RGB in [0, 1];
* ``disparity``: ``[1, H, W]`` float32, positive, in left-view pixels; 0 where ``valid`` is False;
* ``valid``: ``[1, H, W]`` bool; never True where the file's disparity is negative or non-finite;
* ``meta``: dict collatable by ``torch.utils.data.default_collate`` (no None), always ``"name"``.

A dataset with a ``transform`` applies it with a :class:`torch.Generator` derived from
``(seed, index, epoch)``, so augmentation is the same whichever DataLoader worker loads an index.
Call :meth:`StereoDataset.set_epoch` before each epoch (as with ``DistributedSampler``); with
``persistent_workers=True`` the workers keep the epoch they were started with.

Adding a dataset is a subclass with a ``layout`` string (shown when folders are missing), an
``index()`` that lists :class:`PairFiles`, and, if needed, a ``read_disparity``. A file that a
listed sample names but that is not there raises :class:`MissingFilesError` naming it; list the
samples from every folder they have files in (:meth:`StereoDataset.sample_keys`), so that one
whose images were deleted is refused rather than left out.
"""

from __future__ import annotations

import numbers
import operator
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from focused_stereo.data.io import (
    MiddleburyCalibration,
    read_image,
    read_kitti_disparity,
    read_middlebury_calibration,
    read_pfm,
    read_png_array,
)

__all__ = [
    "KITTI2015",
    "FlyingThings3D",
    "Middlebury2014",
    "MissingFilesError",
    "PairFiles",
    "StereoDataset",
    "StereoSample",
    "Transform",
]


def is_integer(value: object) -> bool:
    """Whether ``value`` is an integer (NumPy's included) and not a bool: the data's one test for
    counts, sizes and seeds, which ``int()`` would quietly truncate from a float."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


class MissingFilesError(FileNotFoundError, ValueError):
    """Files of listed samples are not there (an incomplete download); the message names them.

    A FileNotFoundError, as a missing folder is; also a ValueError, the type of every other
    problem with the files found, which callers catch to report it with the dataset's name.
    """


class StereoSample(NamedTuple):
    """One rectified stereo pair with left-view ground truth (see the module docstring)."""

    left: torch.Tensor
    right: torch.Tensor
    disparity: torch.Tensor
    valid: torch.Tensor
    meta: dict[str, Any]


class Transform(Protocol):
    """A sample-to-sample callable; random ones draw only from ``generator``."""

    def __call__(
        self, sample: StereoSample, *, generator: torch.Generator | None = None
    ) -> StereoSample: ...


class PairFiles(NamedTuple):
    """The files of one sample. ``disparity`` None means no ground truth (a test split)."""

    name: str
    left: Path
    right: Path
    disparity: Path | None
    extras: dict[str, Path]  # per-pixel integer maps added to meta, e.g. KITTI's obj_map


def _seed_from(*key: int) -> int:
    # SeedSequence hashes the whole key, so nearby (seed, index, epoch) give unrelated streams.
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, np.uint64)[0])


def _by_key(paths: Sequence[Path], key: Callable[[Path], str]) -> dict[str, Path]:
    by_key: dict[str, Path] = {}
    for path in paths:
        name = key(path)
        other = by_key.setdefault(name, path)
        if other != path:
            raise ValueError(f"{other} and {path} have the same sample key {name!r}")
    return by_key


class StereoDataset(Dataset[StereoSample]):
    """Base class: transform, per-index generators, file discovery and loading.

    Subclasses of file-based datasets set ``layout`` and implement :meth:`index`; procedural
    datasets override :meth:`load` and ``__len__`` and pass ``root=None``.

    Args:
        root: dataset root folder, or None for procedural datasets.
        transform: optional :class:`Transform` applied in ``__getitem__``.
        seed: seed of the per-index augmentation generators.
    """

    layout: ClassVar[str] = ""
    # The class's own number in every generator's seed, so that two datasets with the same seed
    # (e.g. concatenated) do not draw the same augmentations; a subclass sets a new one.
    stream: ClassVar[int] = 0

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        *,
        transform: Transform | None = None,
        seed: int = 0,
    ) -> None:
        self.transform = transform
        # numpy's SeedSequence would refuse a bad seed only at the first transformed sample.
        if not is_integer(seed) or seed < 0:
            raise ValueError(f"{type(self).__name__}: seed must be an int >= 0, got {seed!r}")
        self.seed = int(seed)
        self.epoch = 0
        self.root = None if root is None else Path(root)
        self.pairs: list[PairFiles] = [] if self.root is None else self._discover()

    # -- subclass hooks -------------------------------------------------------------------------
    def index(self) -> list[PairFiles]:
        """List the samples under ``self.root`` (file-based datasets)."""
        raise NotImplementedError(f"{type(self).__name__} must implement index() or load()")

    def read_disparity(self, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground truth as ``(disparity [1,H,W], valid [1,H,W])``; default: a one-channel PFM.

        :meth:`~StereoDataset.load` then also marks negative and non-finite (e.g. Middlebury's +inf
        "unknown") disparities invalid and zeroes every invalid pixel, so readers need not.
        """
        disparity = read_pfm(path)
        if disparity.shape[0] != 1:  # a colour PFM is an image, not a disparity map
            raise ValueError(
                f"{path}: a disparity PFM must have 1 channel ('Pf'), got {disparity.shape[0]} "
                "('PF')"
            )
        return disparity, torch.ones_like(disparity, dtype=torch.bool)

    def extra_meta(self, index: int) -> dict[str, Any]:
        """Non-spatial metadata added to every sample (e.g. calibration numbers)."""
        return {}

    # -- shared machinery -----------------------------------------------------------------------
    def missing(self, problem: str) -> FileNotFoundError:
        """A FileNotFoundError that names the problem and prints the expected tree."""
        return FileNotFoundError(
            f"{type(self).__name__}: {problem}\nExpected layout under {self.root}:\n{self.layout}"
        )

    def require_folders(self, *folders: Path) -> None:
        """Raise :meth:`missing` naming each of ``folders`` that is not there: a folder left out
        of a download gets the expected tree, not a list of the files it would have held."""
        absent = [f"{folder} does not exist" for folder in folders if not folder.is_dir()]
        if absent:
            raise self.missing("; ".join(absent))

    def missing_files(self, paths: Sequence[str]) -> MissingFilesError:
        """A :class:`MissingFilesError` naming ``paths`` (the first ten), on one line as the
        command line prints a file's error."""
        more = f" and {len(paths) - 10} more" if len(paths) > 10 else ""
        return MissingFilesError(
            f"{type(self).__name__}: {len(paths)} files of the listed samples are missing: "
            f"{', '.join(paths[:10])}{more}"
        )

    def _discover(self) -> list[PairFiles]:
        if not self.root.is_dir():
            raise self.missing(f"root folder {self.root} does not exist")
        pairs = self.index()
        if not pairs:
            raise self.missing("no samples found")
        # Here, not per dataset: no file that a sample names may fail only when it loads.
        absent = [
            str(path)
            for pair in pairs
            for path in (pair.left, pair.right, pair.disparity, *pair.extras.values())
            if path is not None and not path.is_file()
        ]
        if absent:
            raise self.missing_files(absent)
        return pairs

    @staticmethod
    def sample_keys(listings: Sequence[Sequence[Path]], key: Callable[[Path], str]) -> list[str]:
        """The sorted keys of the files of all ``listings`` (one per folder of a sample's files:
        left images, right images, ground truth...). A sample with any file is listed, so that
        one whose other files are gone is refused by name, not left out; two files of one
        listing with the same key raise ValueError (one would be dropped)."""
        return sorted(set().union(*(_by_key(files, key) for files in listings)))

    @staticmethod
    def match_pairs(
        lefts: Sequence[Path], rights: Sequence[Path], key: Callable[[Path], str]
    ) -> list[tuple[Path, Path]]:
        """Pair left and right files by ``key``; :class:`MissingFilesError` naming the files
        without a partner. A dataset whose ground truth can name a sample that has neither
        image lists its samples with :meth:`sample_keys` instead.

        Two files of one side with the same key raise ValueError too (one would be dropped).
        """
        left_by_key, right_by_key = _by_key(lefts, key), _by_key(rights, key)
        unmatched = sorted(
            [str(left_by_key[k]) for k in left_by_key.keys() - right_by_key.keys()]
            + [str(right_by_key[k]) for k in right_by_key.keys() - left_by_key.keys()]
        )
        if unmatched:
            shown = "\n  ".join(unmatched[:10])
            more = f"\n  ... and {len(unmatched) - 10} more" if len(unmatched) > 10 else ""
            raise MissingFilesError(
                f"{len(lefts)} left vs {len(rights)} right images; without a partner:\n  "
                f"{shown}{more}"
            )
        return [(left_by_key[k], right_by_key[k]) for k in sorted(left_by_key)]

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation stream of ``epoch`` (call before iterating each epoch)."""
        self.epoch = int(epoch)

    def generator(self, index: int) -> torch.Generator:
        """The CPU generator used to transform sample ``index`` in the current epoch."""
        return torch.Generator().manual_seed(_seed_from(self.seed, self.stream, index, self.epoch))

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, index: int) -> StereoSample:
        """The untransformed sample ``index``; checks that all its files agree in size."""
        files = self.pairs[index]
        left, right = read_image(files.left), read_image(files.right)
        shape = left.shape[-2:]
        if files.disparity is None:
            disparity = torch.zeros(1, *shape, dtype=torch.float32)  # not the default dtype
            valid = torch.zeros(1, *shape, dtype=torch.bool)
        else:
            disparity, valid = self.read_disparity(files.disparity)
            # Here, not per dataset: no reader's negative or non-finite value may become a target.
            valid = valid & torch.isfinite(disparity) & (disparity >= 0)
            disparity = torch.where(valid, disparity, torch.zeros_like(disparity))
        meta: dict[str, Any] = {"name": files.name}
        for key, path in files.extras.items():
            meta[key] = torch.from_numpy(read_png_array(path).astype(np.int64))[None]
        sizes = {files.left: shape, files.right: right.shape[-2:]}
        if files.disparity is not None:
            sizes[files.disparity] = disparity.shape[-2:]
        sizes.update({files.extras[k]: meta[k].shape[-2:] for k in files.extras})
        if len(set(sizes.values())) > 1:
            listing = "\n  ".join(f"{path}: {h}x{w}" for path, (h, w) in sizes.items())
            raise ValueError(
                f"{type(self).__name__}: sample {files.name!r} mixes sizes:\n  {listing}"
            )
        meta.update(self.extra_meta(index))
        return StereoSample(left, right, disparity, valid, meta)

    def checked_index(self, index: Any) -> int:
        """``index`` as an int in ``[0, len)``: an integer (NumPy's and 0-d tensors included),
        not a bool (True would load sample 1) or a float.

        Raises:
            TypeError: not an integer.
            IndexError: out of range (negative indices are refused, not counted from the end).
        """
        if isinstance(index, bool) or not hasattr(index, "__index__"):
            raise TypeError(f"{type(self).__name__}: a sample index must be an int, got "
                            f"{type(index).__name__}")
        try:
            index = operator.index(index)
        except TypeError:  # e.g. a float tensor, which has __index__ but refuses it
            raise TypeError(f"{type(self).__name__}: a sample index must be an int, got "
                            f"{index!r}") from None
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        return index

    def __getitem__(self, index: int) -> StereoSample:
        index = self.checked_index(index)
        sample = self.load(index)
        if self.transform is not None:
            sample = self.transform(sample, generator=self.generator(index))
        return sample


def _choice(name: str, value: str, options: Sequence[str]) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value


class FlyingThings3D(StereoDataset):
    """FlyingThings3D (Scene Flow) in its published layout, left-view ground truth.

    Args:
        root: folder holding ``frames_cleanpass``/``frames_finalpass`` and ``disparity``.
        split: ``"train"`` (TRAIN) or ``"test"`` (TEST).
        render_pass: ``"clean"`` or ``"final"``.
        transform, seed: see :class:`StereoDataset`.

    A frame with any of its three files (left, right, left disparity) is a sample: one that
    lacks another raises :class:`MissingFilesError` naming it. Image and disparity sizes are
    checked when a sample loads (a few published files are malformed); a mismatch raises
    ValueError naming the files.
    """

    stream = 2
    #: The published render passes, the values of ``render_pass``.
    render_passes: ClassVar[tuple[str, ...]] = ("clean", "final")
    layout = """\
frames_cleanpass/ (or frames_finalpass/)
  TRAIN/ TEST/
    A/ B/ C/
      0000/ ... NNNN/
        left/0006.png ... 0015.png
        right/0006.png ... 0015.png
disparity/
  TRAIN/ TEST/ (same tree, .pfm files; left/ is used)"""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        render_pass: str = "clean",
        *,
        transform: Transform | None = None,
        seed: int = 0,
    ) -> None:
        self.split = _choice("split", split, ("train", "test"))
        self.render_pass = _choice("render_pass", render_pass, self.render_passes)
        super().__init__(root, transform=transform, seed=seed)

    def index(self) -> list[PairFiles]:
        split = self.split.upper()
        frames = self.root / f"frames_{self.render_pass}pass" / split
        disparities = self.root / "disparity" / split
        self.require_folders(frames, disparities)
        listings = [
            list(frames.glob("*/*/left/*.png")),
            list(frames.glob("*/*/right/*.png")),
            list(disparities.glob("*/*/left/*.pfm")),
        ]
        pairs = []
        for key in self.sample_keys(listings, lambda p: f"{p.parts[-4]}/{p.parts[-3]}/{p.stem}"):
            letter, sequence, frame = key.split("/")
            images = frames / letter / sequence
            disparity = disparities / letter / sequence / "left" / f"{frame}.pfm"
            pairs.append(PairFiles(f"{split}/{key}", images / "left" / f"{frame}.png",
                                   images / "right" / f"{frame}.png", disparity, {}))
        return pairs


_SCENE_FILES = ("im0.png", "im1.png", "calib.txt", "disp0.pfm", "disp0GT.pfm")


class Middlebury2014(StereoDataset):
    """Middlebury 2014 scenes with ``calib.txt`` parsed; unknown disparity (+inf) is invalid.

    Args:
        root: folder holding ``trainingF``/``trainingH``/``trainingQ`` (the MiddEval3 layout:
            full, half, quarter resolution as published). For ``resolution="F"`` the scene
            folders of the full-size 2014 release may also sit directly under ``root``.
        scenes: optional scene names to keep (e.g. ``["Adirondack", "Motorcycle"]``); a name
            that is not found raises FileNotFoundError, a repeated one ValueError, a bare
            string (not a list) TypeError.
        resolution: ``"F"``, ``"H"`` or ``"Q"``; selects the published folder, nothing is
            resampled (use :class:`~focused_stereo.data.transforms.Resize` for other sizes).
        transform, seed: see :class:`StereoDataset`.

    Ground truth is ``disp0.pfm`` (2014 release) or ``disp0GT.pfm`` (MiddEval3). ``meta`` adds
    ``"ndisp"``, ``"baseline"`` and ``"doffs"``; :meth:`calibration` gives the whole record. A
    sample whose images are not the ``width`` x ``height`` of its ``calib.txt`` raises ValueError
    when it loads (its calibration would be that of another resolution).
    """

    stream = 3
    layout = """\
trainingF/ trainingH/ trainingQ/      (or, for resolution "F", the scene folders directly)
  <Scene>/
    im0.png  im1.png  disp0.pfm (or disp0GT.pfm)  calib.txt"""

    def __init__(
        self,
        root: str | os.PathLike,
        scenes: Sequence[str] | None = None,
        resolution: str = "F",
        *,
        transform: Transform | None = None,
        seed: int = 0,
    ) -> None:
        self.resolution = _choice("resolution", resolution, ("F", "H", "Q"))
        if isinstance(scenes, str):  # list() would split it into letters, each "not found"
            raise TypeError(f"scenes must be a list of scene names, got the string {scenes!r}")
        self.scenes = None if scenes is None else list(scenes)
        if self.scenes is not None and len(set(self.scenes)) < len(self.scenes):
            repeated = sorted({s for s in self.scenes if self.scenes.count(s) > 1})
            raise ValueError(f"scenes lists {', '.join(repeated)} more than once")
        super().__init__(root, transform=transform, seed=seed)
        self.calibrations = [
            read_middlebury_calibration(p.left.parent / "calib.txt") for p in self.pairs
        ]

    def index(self) -> list[PairFiles]:
        base = self.root / f"training{self.resolution}"
        if not base.is_dir():
            if self.resolution != "F":
                raise self.missing(f"{base} does not exist")
            base = self.root
        # A folder with any file of a scene is a scene: one that lost its im0.png is reported
        # as incomplete below, not left out of the evaluation unseen.
        folders = sorted({p.parent for n in _SCENE_FILES for p in base.glob(f"*/{n}")})
        if not folders and base == self.root:
            # A MiddEval3 download of the half or quarter size only: name what is there.
            others = [f"training{r}" for r in "HQ" if (self.root / f"training{r}").is_dir()]
            # The root is what the command line can change; resolution only Python can.
            hint = (f"; it holds {' and '.join(others)}: point the root at "
                    f"{self.root / others[0]} (scene folders directly), or pass Middlebury2014 "
                    "resolution='H' or 'Q'" if others else "")
            raise self.missing(f"{base} holds neither trainingF/ nor scene folders{hint}")
        if self.scenes is not None:
            found = {f.name: f for f in folders}
            absent = [s for s in self.scenes if s not in found]
            if absent:
                raise self.missing(f"scenes {absent} not found under {base}")
            folders = [found[s] for s in self.scenes]
        pairs = []
        absent = []
        for folder in folders:
            left, right = folder / "im0.png", folder / "im1.png"
            ground_truth = [
                folder / n for n in ("disp0.pfm", "disp0GT.pfm") if (folder / n).is_file()
            ]
            absent += [str(p) for p in (left, right, folder / "calib.txt") if not p.is_file()]
            if not ground_truth:
                absent.append(f"{folder / 'disp0.pfm'} (or disp0GT.pfm)")
            else:
                pairs.append(PairFiles(folder.name, left, right, ground_truth[0], {}))
        if absent:  # calib.txt and the choice of ground truth are not in PairFiles
            raise self.missing_files(absent)
        return pairs

    def calibration(self, index: int) -> MiddleburyCalibration:
        """The parsed ``calib.txt`` of sample ``index``."""
        return self.calibrations[index]

    def load(self, index: int) -> StereoSample:
        sample = super().load(index)
        calib, (height, width) = self.calibrations[index], sample.left.shape[-2:]
        if (calib.width, calib.height) != (width, height):
            left = self.pairs[index].left
            raise ValueError(
                f"{left.parent / 'calib.txt'}: width={calib.width} height={calib.height}, but "
                f"{left} is {width}x{height}"
            )
        return sample

    def extra_meta(self, index: int) -> dict[str, Any]:
        calib = self.calibrations[index]
        return {"ndisp": calib.ndisp, "baseline": calib.baseline, "doffs": calib.doffs}


class KITTI2015(StereoDataset):
    """KITTI 2015 stereo (frame 10 of each sequence).

    Args:
        root: folder holding ``training/`` and/or ``testing/``.
        split: ``"training"`` or ``"testing"``. The testing split has no public ground truth:
            its samples carry ``disparity`` zeros and ``valid`` all False.
        occ: ground truth with occluded pixels (``disp_occ_0``) or without (``disp_noc_0``).
        transform, seed: see :class:`StereoDataset`.

    When ``training/obj_map`` exists, ``meta["obj_map"]`` is its ``[1, H, W]`` int64 map
    (0 = background, > 0 = foreground object) for the D1-bg / D1-fg split. A ``*_10.png`` in
    any of these folders is a sample: one that lacks another of its files raises
    :class:`MissingFilesError` naming it.
    """

    stream = 4
    layout = """\
training/
  image_2/000000_10.png ...   (left)
  image_3/000000_10.png ...   (right)
  disp_occ_0/000000_10.png ...  disp_noc_0/000000_10.png ...  (uint16, value / 256)
  obj_map/000000_10.png ...   (optional)
testing/
  image_2/  image_3/"""

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "training",
        occ: bool = True,
        *,
        transform: Transform | None = None,
        seed: int = 0,
    ) -> None:
        self.split = _choice("split", split, ("training", "testing"))
        if not isinstance(occ, bool):  # "no" or 0 would read as True or False by truth value
            raise TypeError(f"occ must be True or False, got {occ!r}")
        self.occ = occ
        super().__init__(root, transform=transform, seed=seed)

    def index(self) -> list[PairFiles]:
        base = self.root / self.split
        ground_truth = base / ("disp_occ_0" if self.occ else "disp_noc_0")
        obj_map = base / "obj_map"
        has_gt = self.split == "training"
        images = (base / "image_2", base / "image_3")
        folders = [*images, *([ground_truth] if has_gt else [])]
        self.require_folders(*folders)
        if has_gt and obj_map.is_dir():
            folders.append(obj_map)
        names = self.sample_keys([list(f.glob("*_10.png")) for f in folders], lambda p: p.name)
        if not names:
            raise self.missing(f"no *_10.png images in {images[0]} and {images[1]}")
        return [
            PairFiles(
                Path(name).stem, images[0] / name, images[1] / name,
                ground_truth / name if has_gt else None,
                {"obj_map": obj_map / name} if obj_map in folders else {},
            )
            for name in names
        ]

    def read_disparity(self, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
        return read_kitti_disparity(path)
