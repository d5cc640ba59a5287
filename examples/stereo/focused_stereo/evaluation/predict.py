"""Inference on rectified pairs: disparity (and confidence) at the images' own resolution.

The network may run at another resolution than the images (the paper tests FlyingThings3D at
960x576, KITTI at 1280x375): the pair is resized bilinearly to ``resolution``, and the outputs
are resized back bilinearly, disparity multiplied by ``W_image / W_network`` because disparity is
measured in pixels of the width it was predicted at.

Many pairs (:func:`find_pairs`, :func:`read_pair_list`, :func:`predict_many`) are matched in
sorted order. Each pair's files are named after its left image, in the sub-folder of ``out_dir``
that mirrors where that image lies below the deepest folder common to all left images: one pair,
or one folder of images, writes straight into ``out_dir``; ``scenes/*/im0.png`` writes
``out_dir/<scene>/im0_*``, so equal file names in different folders do not collide.
"""

from __future__ import annotations

import logging
import os
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from glob import glob
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from focused_stereo.data.io import read_image, write_kitti_disparity, write_pfm
from focused_stereo.errors import UserError
from focused_stereo.evaluation.plots import confidence_to_gray, disparity_to_color, save_png
from focused_stereo.models import Prediction, left_right_consistency
from focused_stereo.training.checkpoint import remove_stale_temporaries

__all__ = ["PredictionFiles", "find_pairs", "parse_resolution", "predict_files", "predict_many",
           "predict_pair", "read_pair_list", "resize_prediction"]

logger = logging.getLogger(__name__)

# The files a folder contributes: image suffixes Pillow reads (a folder may hold other files).
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff", ".webp"}
# Disparity range of the KITTI 16-bit PNG: value = round(256 d), 0 = invalid.
_KITTI_RANGE = (1 / 256, 65535 / 256)


# The smallest size the networks run at: DispFullNet's coarsest scale is 1/64.
_MIN_RESOLUTION = 64


def parse_resolution(text: str) -> tuple[int, int]:
    """``"576x960"`` -> ``(576, 960)``: HEIGHTxWIDTH, the order of every size in this project.

    (The paper writes width first: its "960x576" is ``576x960`` here.) Each side is at least 64,
    the factor of DispFullNet's coarsest scale: a smaller input holds less than one pixel there.
    """
    height, sep, width = text.lower().partition("x")
    try:
        size = (int(height), int(width))
    except ValueError:
        size = (0, 0)
    if not sep or min(size) <= 0:
        raise UserError(f"resolution {text!r}: expected HEIGHTxWIDTH, e.g. 576x960")
    if min(size) < _MIN_RESOLUTION:
        raise UserError(f"resolution {text!r}: each side must be at least {_MIN_RESOLUTION} "
                        "(the network's coarsest scale is 1/64)")
    return size


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def resize_prediction(disparity: Tensor, size: tuple[int, int]) -> Tensor:
    """Resizes a ``[B,1,h,w]`` disparity to ``size`` (H, W), rescaling its values with the width."""
    if tuple(disparity.shape[-2:]) == tuple(size):
        return disparity
    return _resize(disparity, size) * (size[1] / disparity.shape[-1])


@torch.no_grad()
def predict_pair(
    model: nn.Module,
    left: Tensor,
    right: Tensor,
    *,
    resolution: tuple[int, int] | None = None,
    lrc: bool = False,
) -> tuple[Prediction, Tensor | None]:
    """Runs ``model`` on ``[B,3,H,W]`` pairs, at ``resolution`` (H, W) when given.

    Returns:
        ``(prediction, lrc_confidence)``: the model's :class:`~focused_stereo.models.Prediction`
        at the input's ``H,W`` (confidence ``None`` for a model without confidence heads) and,
        when ``lrc``, the left-right-consistency confidence of the same model at ``H,W`` (else
        ``None``).
    """
    size = tuple(left.shape[-2:])
    if resolution is not None and tuple(resolution) != size:
        left, right = _resize(left, resolution), _resize(right, resolution)
    model.eval()
    prediction = model(left, right)
    disparity = resize_prediction(prediction.disparity, size)
    confidence = prediction.confidence
    if confidence is not None and tuple(confidence.shape[-2:]) != size:
        confidence = _resize(confidence, size).clamp(0.0, 1.0)
    consistency = None
    if lrc:
        consistency = left_right_consistency(model, left, right)
        if tuple(consistency.shape[-2:]) != size:
            consistency = _resize(consistency, size).clamp(0.0, 1.0)
    return Prediction(disparity=disparity, confidence=confidence), consistency


@dataclass(frozen=True)
class PredictionFiles:
    """What :func:`predict_files` wrote; the confidence files are ``None`` for a model without
    confidence heads."""

    disparity_pfm: Path
    disparity_png: Path
    disparity_kitti_png: Path
    confidence_png: Path | None
    confidence_pfm: Path | None


def _read(path: Path, what: str) -> Tensor:
    if not Path(path).is_file():
        raise UserError(f"{what} image not found: {path}")
    try:
        return read_image(path)
    except ValueError as error:
        raise UserError(str(error)) from None


def predict_files(
    model: nn.Module,
    left_path: Path,
    right_path: Path,
    out_dir: Path,
    *,
    resolution: tuple[int, int] | None = None,
    device: torch.device | str = "cpu",
) -> PredictionFiles:
    """Predicts one pair of image files and writes into ``out_dir``, named by the left stem:

    - ``<stem>_disparity.pfm``: float32 disparity in pixels;
    - ``<stem>_disparity.png``: the disparity in colour, to look at;
    - ``<stem>_disparity_16bit.png``: KITTI's uint16 PNG, ``round(256 d)``, clipped to
      ``[1, 65535]`` (every predicted pixel is valid; 0, KITTI's "invalid", only where the
      prediction is not finite);
    - for a model with confidence, ``<stem>_confidence.png`` (8-bit grey, 255 = confidence 1)
      and ``<stem>_confidence.pfm`` (float32 in ``[0, 1]``); for one without, such files left
      by an earlier prediction into ``out_dir`` are removed.
    """
    left, right = _read(left_path, "left"), _read(right_path, "right")
    if left.shape != right.shape:
        raise UserError(f"left {left_path} is {tuple(left.shape[1:])} but right {right_path} is "
                        f"{tuple(right.shape[1:])}: a rectified pair has one size")
    prediction, _ = predict_pair(model, left[None].to(device), right[None].to(device),
                                 resolution=resolution)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = Path(left_path).stem
    disparity = prediction.disparity[0, 0].float().cpu()
    has_confidence = prediction.confidence is not None
    files = PredictionFiles(
        out_dir / f"{stem}_disparity.pfm", out_dir / f"{stem}_disparity.png",
        out_dir / f"{stem}_disparity_16bit.png",
        out_dir / f"{stem}_confidence.png" if has_confidence else None,
        out_dir / f"{stem}_confidence.pfm" if has_confidence else None,
    )
    write_pfm(files.disparity_pfm, disparity)
    save_png(files.disparity_png, disparity_to_color(disparity))
    # clipped where finite: a non-finite prediction (+inf included) is written as 0, "invalid"
    finite = torch.isfinite(disparity)
    write_kitti_disparity(files.disparity_kitti_png,
                          torch.where(finite, disparity.clamp(*_KITTI_RANGE), disparity))
    if has_confidence:
        confidence = prediction.confidence[0, 0].float().cpu()
        save_png(files.confidence_png, confidence_to_gray(confidence))
        write_pfm(files.confidence_pfm, confidence)
    else:  # an earlier model's maps beside this one's disparity would read as this model's
        for stale in (f"{stem}_confidence.png", f"{stem}_confidence.pfm"):
            (out_dir / stale).unlink(missing_ok=True)
    return files


_OUTPUT_SUFFIXES = ("_disparity.pfm", "_disparity.png", "_disparity_16bit.png",
                    "_confidence.png", "_confidence.pfm")


def _images(spec: str, what: str) -> list[Path]:
    """A file (existing or not: reading it reports a missing one), a folder's images, or a glob."""
    path = Path(spec)
    if path.is_dir():
        found = sorted(p for p in path.iterdir()
                       if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file())
        if not found:
            raise UserError(f"{what}: no images in folder {spec}")
        return found
    if path.is_file() or not any(c in spec for c in "*?["):
        return [path]
    found = sorted(Path(p) for p in glob(spec, recursive=True) if Path(p).is_file())
    if not found:
        raise UserError(f"{what}: no files match {spec!r}")
    return found


def find_pairs(left: str, right: str) -> list[tuple[Path, Path]]:
    """Pairs from two image files, two folders or two globs (``**`` included), matched in sorted
    order; raises :class:`~focused_stereo.errors.UserError` when a folder or glob finds nothing
    or the counts differ."""
    lefts, rights = _images(left, "left"), _images(right, "right")
    if len(lefts) != len(rights):
        raise UserError(f"{len(lefts)} left images ({left}) but {len(rights)} right images "
                        f"({right}); pairs are matched in sorted order")
    pairs = _checked_pairs(list(zip(lefts, rights, strict=True)))
    # Sorted lists line up only when each pair's images sit at the same place in their trees
    # (scene/im0.png with scene/im1.png): a scene missing one view shifts every later pair.
    places = [[Path(os.path.relpath(p.parent, os.path.commonpath([q.parent for q in side])))
               for p in side] for side in (lefts, rights)]
    for (left_file, right_file), a, b in zip(pairs, *places, strict=True):
        if a != b:
            logger.warning("pair %s, %s: the images sit in different folders of their trees "
                           "(%s, %s); sorted lists may not line up", left_file, right_file, a, b)
            break
    return pairs


def _checked_pairs(pairs: list[tuple[Path, Path]]) -> list[tuple[Path, Path]]:
    """Refuses a pair whose two views are one file (e.g. LEFT and RIGHT the same folder)."""
    for left, right in pairs:
        if os.path.abspath(left) == os.path.abspath(right):
            raise UserError(f"{left} is given as both the left and the right image")
    return pairs


def _without_comment(line: str) -> str:
    """``line`` up to a ``#`` that begins a word outside quotes, where a POSIX shell's comment
    begins. (shlex's own comments begin at any ``#``, in a path such as ``scene#1/im0.png``.)"""
    quote, escaped, word_start = None, False, True
    for i, char in enumerate(line):
        if escaped:  # a backslash's character is part of a word, whatever it is
            escaped, word_start = False, False
        elif quote is not None:
            quote = None if char == quote else quote
            escaped = char == "\\" and quote == '"'
        elif char == "#" and word_start:
            return line[:i]
        else:
            escaped = char == "\\"
            quote = char if char in "'\"" else None
            word_start = char.isspace()
    return line


def read_pair_list(path: Path) -> list[tuple[Path, Path]]:
    """Pairs from a text file of ``LEFT RIGHT`` lines (shell quoting for spaces, ``#`` comments,
    blank lines skipped); relative paths are relative to the list file's folder."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"pair list not found: {path}")
    try:  # utf-8-sig: the byte-order mark that Notepad writes is not part of the first path
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        raise UserError(f"pair list {path} is not UTF-8 text ({error.reason} at byte "
                        f"{error.start})") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        try:
            fields = shlex.split(_without_comment(line))
        except ValueError as error:  # an unclosed quote
            raise UserError(f"{path}:{number}: {error}") from None
        if not fields:
            continue
        if len(fields) != 2:
            raise UserError(f"{path}:{number}: expected two paths, LEFT RIGHT, got {len(fields)}")
        pairs.append((path.parent / fields[0], path.parent / fields[1]))
    if not pairs:
        raise UserError(f"pair list {path} has no pairs")
    return _checked_pairs(pairs)


def _output_dirs(lefts: Sequence[Path], out_dir: Path) -> list[Path]:
    """Each pair's folder under ``out_dir`` (the rule in the module docstring); raises
    :class:`UserError` where two pairs would still write the same files."""
    parents = [Path(os.path.abspath(p)).parent for p in lefts]
    common = Path(os.path.commonpath(parents))
    dirs = [out_dir / parent.relative_to(common) for parent in parents]
    seen: dict[Path, Path] = {}
    for left, folder in zip(lefts, dirs, strict=True):
        key = folder / left.stem
        if key in seen:
            raise UserError(f"left images {seen[key]} and {left} would write the same files "
                            f"{key}_*; rename one")
        seen[key] = left
    return dirs


def predict_many(
    model: nn.Module,
    pairs: Sequence[tuple[Path, Path]],
    out_dir: Path,
    *,
    resolution: tuple[int, int] | None = None,
    device: torch.device | str = "cpu",
    progress: bool = True,
) -> list[PredictionFiles]:
    """:func:`predict_files` for every pair, each into its folder under ``out_dir`` (see the
    module docstring), with a progress bar over the pairs when there are several."""
    dirs = _output_dirs([left for left, _ in pairs], Path(out_dir))
    # What a predict killed while writing these files left; once per folder, not per pair (a
    # scan of a folder of thousands), and only of these files (it may hold the user's own).
    owned: dict[Path, list[str]] = {}
    for (left, _), folder in zip(pairs, dirs, strict=True):
        owned.setdefault(folder, []).extend(f"{left.stem}{end}" for end in _OUTPUT_SUFFIXES)
    for folder, names in owned.items():
        remove_stale_temporaries(folder, of=names)
    written = []
    bar = tqdm(zip(pairs, dirs, strict=True), total=len(pairs), unit="pair", desc="predict",
               disable=not progress or len(pairs) < 2)
    for (left, right), folder in bar:
        written.append(predict_files(model, left, right, folder, resolution=resolution,
                                     device=device))
        logger.debug("%s, %s -> %s_*", left, right, folder / left.stem)
    return written
