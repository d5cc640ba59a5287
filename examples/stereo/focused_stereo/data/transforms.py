"""Transforms on :class:`~focused_stereo.data.datasets.StereoSample`.

A transform is called as ``transform(sample, generator=g)`` and returns a new sample. Random
transforms draw only from the generator given at the call, else from the one given at
construction, else from torch's default generator. Datasets always pass a per-index generator
(see :class:`~focused_stereo.data.datasets.StereoDataset`). A generator given at construction
suits a single process only: every ``DataLoader`` worker gets its own copy of it, and the workers
would then repeat each other's draws.

Geometric transforms also apply to the per-pixel entries of ``meta``: every tensor whose last two
dimensions equal the image size (e.g. ``"occluded"``, ``"obj_map"``). Its other entries describe
the sample as it was loaded; e.g. Middlebury's ``"ndisp"`` and ``"doffs"`` stay in pixels of the
original resolution after :class:`Resize`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

from focused_stereo.data.datasets import StereoSample, Transform, is_integer

__all__ = [
    "Compose",
    "PadInfo",
    "PhotometricAugment",
    "RandomCrop",
    "Resize",
    "Transform",
    "pad_to_multiple",
    "unpad",
]


def _rand(generator: torch.Generator | None, *shape: int) -> torch.Tensor:
    device = generator.device if generator is not None else "cpu"
    return torch.rand(shape, generator=generator, device=device)


def _spatial_meta(
    sample: StereoSample, apply: Callable[[torch.Tensor], torch.Tensor]
) -> dict[str, Any]:
    size = sample.left.shape[-2:]
    return {
        key: apply(value) if isinstance(value, torch.Tensor) and value.shape[-2:] == size else value
        for key, value in sample.meta.items()
    }


class Compose:
    """Apply transforms in order, all drawing from the same generator."""

    def __init__(self, transforms: Sequence[Transform]) -> None:
        self.transforms = list(transforms)

    def __call__(
        self, sample: StereoSample, *, generator: torch.Generator | None = None
    ) -> StereoSample:
        for transform in self.transforms:
            sample = transform(sample, generator=generator)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r})"


# Per-pixel meta that marks left pixels without a match in the right view (FlyingShapes' maps):
# a crop of both views adds the pixels whose match x - d now falls outside the cropped right view.
_NO_MATCH_KEYS = ("occluded", "out_of_frame")


def _mark_no_match(meta: dict[str, Any], disparity: torch.Tensor) -> dict[str, Any]:
    """Add to the no-match maps of ``meta`` the pixels whose match ``x - d`` falls outside
    ``[0, width - 1]`` of a right view as wide as ``disparity``: a crop or a resize moves the edges
    of the frame relative to the matches."""
    if any(key in meta for key in _NO_MATCH_KEYS):
        width = disparity.shape[-1]
        match = torch.arange(width, dtype=disparity.dtype) - disparity
        leaves = (match < 0) | (match > width - 1)
        for key in _NO_MATCH_KEYS:
            if key in meta:
                meta[key] = meta[key] | leaves
    return meta


def _positive_size(what: str, size: tuple[int, int]) -> tuple[int, int]:
    """``(height, width)`` as ints; ValueError unless both are positive (an empty output) ints
    (int() would quietly truncate a fraction)."""
    ints = all(map(is_integer, size))
    if len(size) != 2 or not ints or min(size) <= 0:
        raise ValueError(f"{what} size must be a positive [height, width] of ints, got {size!r}")
    return int(size[0]), int(size[1])


class RandomCrop:
    """Crop the same random ``(height, width)`` window from both views and all per-pixel maps.

    The no-match maps ``meta["occluded"]`` and ``meta["out_of_frame"]``, where present, also gain
    the pixels whose match ``x - d`` falls outside ``[0, width - 1]`` of the cropped right view.
    Raises ValueError when the size is not positive (an empty crop), and when the sample is
    smaller than the crop.
    """

    def __init__(self, size: tuple[int, int], *, generator: torch.Generator | None = None) -> None:
        self.size = _positive_size("crop", size)
        self.generator = generator

    def __call__(
        self, sample: StereoSample, *, generator: torch.Generator | None = None
    ) -> StereoSample:
        generator = generator if generator is not None else self.generator
        height, width = sample.left.shape[-2:]
        crop_h, crop_w = self.size
        if crop_h > height or crop_w > width:
            raise ValueError(f"crop {crop_h}x{crop_w} larger than sample {height}x{width}")
        u = _rand(generator, 2)
        top = min(int(u[0] * (height - crop_h + 1)), height - crop_h)
        left = min(int(u[1] * (width - crop_w + 1)), width - crop_w)

        def crop(x: torch.Tensor) -> torch.Tensor:
            return x[..., top : top + crop_h, left : left + crop_w]

        disparity = crop(sample.disparity)
        meta = _mark_no_match(_spatial_meta(sample, crop), disparity)
        return StereoSample(crop(sample.left), crop(sample.right), disparity, crop(sample.valid),
                            meta)

    def __repr__(self) -> str:
        return f"RandomCrop({self.size})"


class PhotometricAugment:
    """Random colour changes drawn independently for each view (asymmetric by default).

    Per view: ``x = clamp(((x ** gamma) * brightness * colour[c] - m) * contrast + m + noise)``
    with ``m`` the view's mean, ``gamma``, ``brightness``, ``contrast`` uniform in
    ``[1 - magnitude, 1 + magnitude]``, per-channel ``colour`` likewise, and Gaussian noise of a
    standard deviation uniform in ``[0, noise]``.

    Args:
        brightness, contrast, gamma, colour: magnitudes in [0, 1).
        noise: largest noise standard deviation.
        asymmetric: draw separate parameters for the right view (stereo matchers must cope with
            views that differ photometrically); False applies the left view's parameters to
            both, noise level included, while each view still gets its own noise field (sensor
            noise is not shared between two cameras).
        generator: default generator when none is passed at the call.
    """

    def __init__(
        self,
        *,
        brightness: float = 0.2,
        contrast: float = 0.2,
        gamma: float = 0.2,
        colour: float = 0.1,
        noise: float = 0.02,
        asymmetric: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        for name, value in (
            ("brightness", brightness),
            ("contrast", contrast),
            ("gamma", gamma),
            ("colour", colour),
        ):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} magnitude must be in [0, 1), got {value}")
        if not 0 <= noise < math.inf:  # NaN would quietly add no noise, inf binarise the views
            raise ValueError(f"noise must be finite and >= 0, got {noise}")
        self.brightness, self.contrast, self.gamma = brightness, contrast, gamma
        self.colour, self.noise, self.asymmetric = colour, noise, asymmetric
        self.generator = generator

    def _draw(self, generator: torch.Generator | None) -> torch.Tensor:
        # [gamma, brightness, contrast, colour r, g, b, noise std] for one view
        u = _rand(generator, 7) * 2 - 1
        scale = torch.tensor(
            [
                self.gamma,
                self.brightness,
                self.contrast,
                self.colour,
                self.colour,
                self.colour,
                0.0,
            ],
            device=u.device,
        )
        params = 1 + u * scale
        params[6] = (u[6] + 1) / 2 * self.noise
        return params

    def _apply(
        self, image: torch.Tensor, params: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        params = params.to(image.device, image.dtype)
        image = image.clamp(0, 1) ** params[0]
        image = image * params[1] * params[3:6].view(3, 1, 1)
        mean = image.mean(dim=(-3, -2, -1), keepdim=True)
        image = (image - mean) * params[2] + mean
        if self.noise > 0:
            device = generator.device if generator is not None else image.device
            noise = torch.randn(image.shape, generator=generator, device=device)
            image = image + params[6] * noise.to(image.device, image.dtype)
        return image.clamp(0, 1)

    def __call__(
        self, sample: StereoSample, *, generator: torch.Generator | None = None
    ) -> StereoSample:
        generator = generator if generator is not None else self.generator
        left_params = self._draw(generator)
        right_params = self._draw(generator) if self.asymmetric else left_params
        left = self._apply(sample.left, left_params, generator)
        right = self._apply(sample.right, right_params, generator)
        return sample._replace(left=left, right=right)

    def __repr__(self) -> str:
        return (
            f"PhotometricAugment(brightness={self.brightness}, contrast={self.contrast}, "
            f"gamma={self.gamma}, colour={self.colour}, noise={self.noise}, "
            f"asymmetric={self.asymmetric})"
        )


def _resize_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    dtype = x.dtype
    flat = x.reshape(-1, 1, *x.shape[-2:]).to(
        torch.float64 if dtype == torch.int64 else torch.float32
    )
    out = F.interpolate(flat, size=size, mode="nearest-exact")
    return out.reshape(*x.shape[:-2], *size).to(dtype)


class Resize:
    """Resize to ``(height, width)``, scaling disparity by the width ratio.

    Images use bilinear interpolation (antialiased when shrinking). Disparity, the valid mask and
    per-pixel meta use nearest-neighbour sampling ("nearest-exact"), so every output disparity is
    a scaled input disparity of the same pixel and invalid entries never blend into valid ones.
    Nearest sampling moves a pixel's match ``x - d`` by up to half a pixel, so the no-match maps
    ``meta["occluded"]`` and ``meta["out_of_frame"]``, where present, also gain the pixels whose
    match falls outside ``[0, width - 1]`` of the resized right view, as after :class:`RandomCrop`.
    """

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = _positive_size("resize", size)

    def __call__(
        self, sample: StereoSample, *, generator: torch.Generator | None = None
    ) -> StereoSample:
        width = sample.left.shape[-1]
        if sample.left.shape[-2:] == self.size:
            return sample

        def image(x: torch.Tensor) -> torch.Tensor:
            shrink = self.size[0] < x.shape[-2] or self.size[1] < x.shape[-1]
            out = F.interpolate(
                x[None], size=self.size, mode="bilinear", align_corners=False, antialias=shrink
            )
            return out[0].clamp(0, 1)

        disparity = _resize_nearest(sample.disparity, self.size) * (self.size[1] / width)
        valid = _resize_nearest(sample.valid, self.size)
        disparity = torch.where(valid, disparity, torch.zeros_like(disparity))
        meta = _spatial_meta(sample, lambda x: _resize_nearest(x, self.size))
        return StereoSample(
            image(sample.left), image(sample.right), disparity, valid,
            _mark_no_match(meta, disparity),
        )

    def __repr__(self) -> str:
        return f"Resize({self.size})"


class PadInfo(NamedTuple):
    """What :func:`unpad` needs: the size before padding (padding is at the bottom and right)."""

    height: int
    width: int


def pad_to_multiple(
    x: torch.Tensor, multiple: int = 64, *, mode: str = "replicate"
) -> tuple[torch.Tensor, PadInfo]:
    """Pad the last two dimensions of ``x`` at the bottom and right up to a multiple.

    Padding only the bottom and right leaves pixel coordinates, hence disparities, unchanged.
    Floating tensors use ``mode`` (``"replicate"``, ``"reflect"`` or ``"constant"`` zeros);
    other dtypes (masks) are padded with zeros / False.

    Returns:
        ``(padded, info)``; ``unpad(padded, info)`` gives back ``x``.
    """
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    height, width = x.shape[-2:]
    pad_h, pad_w = -height % multiple, -width % multiple
    info = PadInfo(height, width)
    if pad_h == 0 and pad_w == 0:
        return x, info
    flat = x.reshape(-1, 1, height, width)
    if x.is_floating_point():
        padded = F.pad(flat, (0, pad_w, 0, pad_h), mode=mode)
    else:
        padded = F.pad(
            flat.to(torch.uint8) if x.dtype == torch.bool else flat, (0, pad_w, 0, pad_h)
        )
        padded = padded.to(x.dtype)
    return padded.reshape(*x.shape[:-2], height + pad_h, width + pad_w), info


def unpad(x: torch.Tensor, info: PadInfo) -> torch.Tensor:
    """Crop a padded tensor (or a network output at the padded size) back to ``info``'s size."""
    return x[..., : info.height, : info.width]
