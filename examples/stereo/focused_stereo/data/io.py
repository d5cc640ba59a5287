r"""Readers and writers for the file formats of the stereo benchmarks.

Every reader returns tensors in the layout of :class:`~focused_stereo.data.datasets.StereoSample`
(channels first, float32) and raises :class:`ValueError` naming the file and the problem when a
file is malformed or truncated. Missing files raise :class:`FileNotFoundError` as usual.

* PFM (FlyingThings3D, Middlebury): ``Pf`` (1 channel) or ``PF`` (3 channels), then width and
  height, then a scale whose sign gives the byte order (negative = little-endian), then float32
  rows stored bottom-to-top. The header is parsed by whitespace-separated tokens, so writers that
  put width and height on separate lines are read too. The format ends the header with one
  whitespace byte after the scale; the scale's line end may also be spaces, then ``\n``,
  ``\r\n`` or ``\r``. Where the two differ (data whose first byte is whitespace), the one after
  which the data fill the rest of the file exactly is taken; the one byte only if the longer
  line end is not one the header's other lines end with (a ``\r\n`` header cut short by a byte
  is refused, not read shifted). The rest of the file must be exactly the data.
  ``+inf`` (Middlebury's "unknown") is kept.
* KITTI disparity PNG: uint16, disparity = value / 256, value 0 = no ground truth.
* Images: any 8- or 16-bit PNG/JPEG, or float TIFF with values in [0, 1], that Pillow reads,
  returned as RGB in [0, 1].
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from focused_stereo.files import atomic_write

__all__ = [
    "MiddleburyCalibration",
    "read_image",
    "read_kitti_disparity",
    "read_middlebury_calibration",
    "read_pfm",
    "read_png_array",
    "write_kitti_disparity",
    "write_pfm",
]

PathLike = str | os.PathLike

# magic, width, height, scale with the whitespace between them (by tokens: some writers put
# width and height on two lines)
_PFM_HEADER = re.compile(rb"\A(\S+)(\s+)(\S+)(\s+)(\S+)(\s+)(\S+)")
# The scale's line end as writers put it: spaces, then one line end ("\r\n" counts as one).
_PFM_LINE_END = re.compile(rb"[ \t]*(\r\n|\n|\r)")
_PFM_CHANNELS = {b"Pf": 1, b"PF": 3}
_KITTI_SCALE = 256.0
# Single-channel modes read directly, as convert("RGB") would cast them to uint8 (0.5 -> 0);
# each maps to the value that becomes 1.
_GREY_SCALES = {"F": 1.0, "I;16": 65535.0, "I;16B": 65535.0, "I;16L": 65535.0, "I": 65535.0}


def read_pfm(path: PathLike) -> torch.Tensor:
    """Read a PFM file as a float32 tensor ``[C, H, W]`` (C = 1 for ``Pf``, 3 for ``PF``).

    Rows are flipped to top-to-bottom order; the scale's magnitude is not applied (it only
    carries the byte order in the files of the stereo benchmarks).
    """
    path = Path(path)
    data = path.read_bytes()
    header = _PFM_HEADER.match(data)
    if header is None:
        raise ValueError(f"{path}: PFM header is incomplete (need magic, width, height, scale)")
    magic, width_tok, height_tok, scale_tok = header.group(1, 3, 5, 7)
    if magic not in _PFM_CHANNELS:
        raise ValueError(f"{path}: not a PFM file: magic {magic!r}, expected b'Pf' or b'PF'")
    if not (width_tok.isdigit() and height_tok.isdigit()):  # int() would take "+3" or "1_0"
        raise ValueError(
            f"{path}: PFM width/height must be integers, got {width_tok!r} {height_tok!r}"
        )
    width, height = int(width_tok), int(height_tok)
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: PFM width/height must be positive, got {width}x{height}")
    try:
        scale = float(scale_tok)
    except ValueError:
        raise ValueError(f"{path}: PFM scale must be a number, got {scale_tok!r}") from None
    if scale == 0.0 or not np.isfinite(scale):
        raise ValueError(f"{path}: PFM scale must be finite and non-zero, got {scale}")
    channels = _PFM_CHANNELS[magic]
    size = 4 * width * height * channels
    # The data must fill the rest of the file exactly: a file cut short, or a header misread,
    # is refused rather than read shifted by a byte or two. The format's one whitespace byte
    # after the scale is where the data start when a line end would take data bytes with it
    # (a "\r" then data starting with 0x0a), but not where the header's lines end with that
    # line end: "\r\n" there, then a byte too few, is a cut file.
    line_end = _PFM_LINE_END.match(data, header.end())
    starts = [line_end.end()] if line_end else []
    if line_end is None or not any(line_end[1] in header[n] for n in (2, 4, 6)):
        starts.append(header.end() + 1)
    offset = next((start for start in starts if len(data) - start == size), starts[0])
    found = len(data) - offset
    if found < size:
        raise ValueError(
            f"{path}: PFM data truncated: {width}x{height}x{channels} float32 need {size} "
            f"bytes after the header, found {max(found, 0)}"
        )
    if found > size:
        raise ValueError(
            f"{path}: PFM data size does not match the header: {width}x{height}x{channels} "
            f"float32 need {size} bytes after the line end that ends the header, found {found}"
        )
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    values = np.frombuffer(data, dtype=dtype, count=size // 4, offset=offset)
    image = values.reshape(height, width, channels)[::-1]  # stored bottom-to-top
    return torch.from_numpy(image.astype(np.float32).transpose(2, 0, 1).copy())


def write_pfm(
    path: PathLike, data: torch.Tensor | np.ndarray, *, byteorder: str = "little"
) -> None:
    """Write ``[H, W]``, ``[1, H, W]`` or ``[3, H, W]`` float data as a PFM file.

    Args:
        path: destination file.
        data: tensor or array; converted to float32.
        byteorder: ``"little"`` (scale -1, the common choice) or ``"big"`` (scale 1).
    """
    if byteorder not in ("little", "big"):
        raise ValueError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
    array = data.detach().cpu().numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[0] not in (1, 3):
        raise ValueError(f"PFM data must be [H, W], [1, H, W] or [3, H, W], got {array.shape}")
    channels, height, width = array.shape
    magic = "Pf" if channels == 1 else "PF"
    dtype = np.dtype("<f4" if byteorder == "little" else ">f4")
    scale = -1.0 if byteorder == "little" else 1.0
    rows = np.ascontiguousarray(array.transpose(1, 2, 0)[::-1], dtype=dtype)
    header = f"{magic}\n{width} {height}\n{scale}\n".encode("ascii")
    atomic_write(path, lambda file: file.write(header + rows.tobytes()))


def _open_image(path: Path) -> Image.Image:
    try:
        image = Image.open(path)
        image.load()  # decode now so that truncation surfaces here, with the file name
    except FileNotFoundError:
        raise
    except Exception as error:  # Pillow raises many types (DecompressionBombError, EOFError...)
        raise ValueError(f"{path}: cannot decode image: {error}") from None
    return image


def read_png_array(path: PathLike) -> np.ndarray:
    """Read an image file as the numpy array Pillow decodes (no conversion)."""
    return np.asarray(_open_image(Path(path)))


def read_image(path: PathLike) -> torch.Tensor:
    """Read an image as RGB float32 ``[3, H, W]`` in [0, 1] (grey and 16-bit images included).

    Grey 16-bit and 32-bit integer images keep their precision (divided by 65535); colour ones
    with 16 bits per channel come at the 8 bits Pillow decodes them to. Float images (mode ``F``,
    e.g. float TIFF) keep their values, which must lie in [0, 1]. An EXIF orientation tag is
    not applied: the two views of a rectified pair must keep their pixel grid.
    """
    path = Path(path)
    image = _open_image(path)
    scale = _GREY_SCALES.get(image.mode)
    if scale is not None:
        raw = np.asarray(image).astype(np.float32)
        if not (np.isfinite(raw).all() and raw.min() >= 0 and raw.max() <= scale):
            raise ValueError(
                f"{path}: {image.mode!r} image values must lie in [0, {scale:g}], "
                f"got [{raw.min():g}, {raw.max():g}]"
            )
        array = np.repeat((raw / scale)[..., None], 3, axis=2)
    else:
        array = np.asarray(image.convert("RGB")).astype(np.float32) / 255.0
    return torch.from_numpy(array.transpose(2, 0, 1).copy())


def read_kitti_disparity(path: PathLike) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a KITTI uint16 disparity PNG as ``(disparity [1, H, W] float32, valid [1, H, W] bool)``.

    Disparity is value / 256; value 0 marks pixels without ground truth (disparity 0, invalid).
    """
    path = Path(path)
    image = _open_image(path)
    if image.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise ValueError(f"{path}: KITTI disparity must be a 16-bit PNG, got mode {image.mode!r}")
    raw = np.asarray(image).astype(np.int64)
    if raw.ndim != 2:
        raise ValueError(f"{path}: KITTI disparity must have one channel, got shape {raw.shape}")
    if raw.min() < 0 or raw.max() > 65535:
        raise ValueError(f"{path}: KITTI disparity values outside uint16 range")
    valid = torch.from_numpy(raw > 0)[None]
    disparity = torch.from_numpy((raw / _KITTI_SCALE).astype(np.float32))[None]
    return disparity, valid


def write_kitti_disparity(
    path: PathLike,
    disparity: torch.Tensor | np.ndarray,
    valid: torch.Tensor | np.ndarray | None = None,
) -> None:
    """Write disparity ``[H, W]`` or ``[1, H, W]`` as a KITTI uint16 PNG.

    Values are rounded to 1/256 px. Invalid pixels (``valid`` False, or non-finite) are written as
    0. Valid disparities must lie in [0, 65535 / 256]; a valid disparity that rounds to 0 cannot
    be told from "invalid" in this format and raises ValueError.
    """
    array = (
        disparity.detach().cpu().numpy()
        if isinstance(disparity, torch.Tensor)
        else np.asarray(disparity)
    ).astype(np.float64)
    array = array.reshape(array.shape[-2:]) if array.ndim == 3 and array.shape[0] == 1 else array
    if array.ndim != 2:
        raise ValueError(f"KITTI disparity must be [H, W] or [1, H, W], got {array.shape}")
    mask = np.isfinite(array)
    if valid is not None:
        mask_in = (
            valid.detach().cpu().numpy() if isinstance(valid, torch.Tensor) else np.asarray(valid)
        )
        if mask_in.shape not in (array.shape, (1, *array.shape)):  # a reshape would scramble it
            raise ValueError(f"KITTI valid mask of shape {mask_in.shape} does not match the "
                             f"disparity's {array.shape}")
        mask &= mask_in.reshape(array.shape).astype(bool)
    raw = np.zeros(array.shape, dtype=np.int64)
    raw[mask] = np.rint(array[mask] * _KITTI_SCALE).astype(np.int64)
    if (raw[mask] < 1).any() or (raw[mask] > 65535).any():
        raise ValueError(
            f"{path}: valid KITTI disparities must lie in [1/256, 65535/256], "
            f"got range [{array[mask].min()}, {array[mask].max()}]"
        )
    image = Image.fromarray(raw.astype(np.uint16))
    atomic_write(path, lambda file: image.save(file, format="PNG"))


@dataclass(frozen=True)
class MiddleburyCalibration:
    """The ``calib.txt`` of a Middlebury 2014 scene.

    ``cam0``/``cam1`` are the 3x3 intrinsics (row-major); ``doffs`` the x-difference of the
    principal points; ``baseline`` in mm; ``ndisp`` a bound on the disparity range; ``isint``
    whether the GT disparities are integer; ``vmin``/``vmax`` the tight disparity bounds;
    ``dyavg``/``dymax`` the average/maximum vertical disparity (rectification error).
    Depth in mm is ``baseline * f / (d + doffs)``.
    """

    cam0: tuple[tuple[float, float, float], ...]
    cam1: tuple[tuple[float, float, float], ...]
    doffs: float
    baseline: float
    width: int
    height: int
    ndisp: int
    isint: bool
    vmin: float
    vmax: float
    dyavg: float
    dymax: float


def _parse_matrix(path: Path, key: str, text: str) -> tuple[tuple[float, float, float], ...]:
    rows = text.strip().strip("[]").split(";")
    try:
        matrix = tuple(tuple(float(v) for v in row.split()) for row in rows)
    except ValueError:
        raise ValueError(f"{path}: {key} is not a numeric 3x3 matrix: {text!r}") from None
    if len(matrix) != 3 or any(len(row) != 3 for row in matrix):
        raise ValueError(
            f"{path}: {key} must be a 3x3 matrix '[a b c; d e f; g h i]', got {text!r}"
        )
    return matrix


def read_middlebury_calibration(path: PathLike) -> MiddleburyCalibration:
    """Parse a Middlebury 2014 ``calib.txt`` (``key=value`` lines) into a typed record."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")  # some editors write a byte-order mark
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: calib.txt is not UTF-8 text ({error})") from None
    entries: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise ValueError(f"{path}: line {number} is not 'key=value': {line!r}")
        entries[key.strip()] = value.strip()
    fields = (
        "cam0",
        "cam1",
        "doffs",
        "baseline",
        "width",
        "height",
        "ndisp",
        "isint",
        "vmin",
        "vmax",
        "dyavg",
        "dymax",
    )
    missing = [key for key in fields if key not in entries]
    if missing:
        raise ValueError(f"{path}: calib.txt lacks {', '.join(missing)}")

    def number(key: str, kind: type) -> float | int:
        try:
            value = float(entries[key])
        except ValueError:
            raise ValueError(f"{path}: {key} must be a number, got {entries[key]!r}") from None
        # int(inf) would raise an OverflowError that does not name the file; int(2.5) is 2.
        if not np.isfinite(value) or (kind is int and not value.is_integer()):
            what = "an integer" if kind is int else "a finite number"
            raise ValueError(f"{path}: {key} must be {what}, got {entries[key]!r}")
        return kind(value)

    return MiddleburyCalibration(
        cam0=_parse_matrix(path, "cam0", entries["cam0"]),
        cam1=_parse_matrix(path, "cam1", entries["cam1"]),
        doffs=number("doffs", float),
        baseline=number("baseline", float),
        width=number("width", int),
        height=number("height", int),
        ndisp=number("ndisp", int),
        isint=bool(number("isint", int)),
        vmin=number("vmin", float),
        vmax=number("vmax", float),
        dyavg=number("dyavg", float),
        dymax=number("dymax", float),
    )
