"""FlyingShapes: procedural stereo pairs with exact disparity, a download-free FlyingThings3D.

A scene is a stack of planar layers seen by a rectified camera pair: a slanted background plane
covering the frame and a random number of foreground polygons and ellipses, each a slanted plane
``d(x, y) = a + b*x + c*y`` at its own disparity. Shapes and textures live in left-image
coordinates of the surface, so both views show the same surface. A surface point at left pixel
``(u, y)`` appears in the right view at ``(u - d(u, y), y)``; for a plane this is affine along
the row, so each right pixel is inverse-mapped into every layer
(``u = (x_r + a + c*y) / (1 - b)``) and the layer with the largest disparity wins (a z-buffer).
The left disparity is therefore exact, not estimated.

Hard cases the paper discusses are built in: occlusions at object borders, pixels whose match
leaves the frame, textureless (flat-colour) objects and smooth gradients, fine repetitive stripes
and checkers, sensor noise, and a photometric difference (gain, bias, gamma) of the right view.

``meta`` holds, besides ``"name"``:

* ``"occluded"`` ``[1, H, W]`` bool: left pixels without a visible match in the right view,
  i.e. another surface lies in front of the match, or the match ``x - d`` falls outside the
  interpolable range ``[0, W - 1]``;
* ``"out_of_frame"`` ``[1, H, W]`` bool: the second kind alone (a subset of ``"occluded"``);
* ``"textureless"`` ``[1, H, W]`` bool: pixels where the noise-free left image varies by less
  than 0.01 (RMS distance of the RGB colours in the 7x7 window from their mean), i.e. there is
  nothing to match on: flat objects, smooth gradients, the flat parts of coarse noise.

Every left pixel has ground truth, so ``valid`` is all True.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol

import numpy as np
import torch

from focused_stereo.data.datasets import StereoDataset, StereoSample, Transform, is_integer

__all__ = [
    "Checkers",
    "ConvexPolygon",
    "Difficulty",
    "Ellipse",
    "FlyingShapes",
    "Gradient",
    "Layer",
    "Plane",
    "Scene",
    "Stripes",
    "Texture",
    "ValueNoise",
    "available_difficulties",
    "render_scene",
    "resolve_difficulty",
    "sample_scene",
    "visible_surface",
]

# One seed stream per split; "val" was added after the others, so their scenes keep their seeds.
_SPLITS = MappingProxyType({"train": 0, "test": 1, "val": 2})
_LEVELS = MappingProxyType({"easy": 0.0, "medium": 0.5, "hard": 1.0})
_TEXTURELESS_WINDOW = 7
_TEXTURELESS_STD = 0.01
# px; margin by which another surface must be in front (geometry runs in float32, error ~1e-4)
_OCCLUSION_EPS = 1e-3


# ----------------------------------------------------------------------------------------------
# Difficulty
@dataclass(frozen=True)
class Difficulty:
    """Knobs of the scene generator.

    Attributes:
        objects: (min, max) number of foreground objects.
        object_radius: (min, max) object radius as a fraction of ``min(H, W)``.
        slant: largest disparity gradient of a plane along x and along y, as a fraction of
            ``max_disparity / W`` per pixel, and at most 0.5 (0 gives fronto-parallel planes).
        noise_std: standard deviation of the sensor noise added to each view (independent,
            zero-mean, uniform: as cheap as possible to draw).
        photometric: magnitude of the right view's gain / bias / gamma difference.
        textureless: probability that a foreground object has a flat colour.
        repetitive: probability that a layer that is not flat carries a fine periodic pattern
            (so ``(1 - textureless) * repetitive`` for a foreground object).
        min_texture_scale: finest texture period / noise spacing in pixels.
        contrast: (min, max) colour contrast of a texture.
    """

    objects: tuple[int, int]
    object_radius: tuple[float, float]
    slant: float
    noise_std: float
    photometric: float
    textureless: float
    repetitive: float
    min_texture_scale: float
    contrast: tuple[float, float]

    @classmethod
    def at(cls, level: float) -> Difficulty:
        """Interpolate between the easiest (0) and hardest (1) settings."""
        if not 0.0 <= level <= 1.0:
            raise ValueError(f"difficulty level must be in [0, 1], got {level}")
        return cls(
            objects=(round(2 + 2 * level), round(4 + 8 * level)),
            object_radius=(0.08, 0.25),
            slant=0.2 + 0.6 * level,
            noise_std=0.005 + 0.02 * level,
            photometric=0.02 + 0.1 * level,
            textureless=0.05 + 0.25 * level,
            repetitive=0.05 + 0.25 * level,
            min_texture_scale=4.0 - 2.0 * level,
            contrast=(0.3 - 0.15 * level, 0.8),
        )

    def __post_init__(self) -> None:
        # NaN fails no comparison below: NaN noise_std would quietly give noise-free views
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not all(map(math.isfinite, value if isinstance(value, tuple) else (value,))):
                raise ValueError(f"{field.name} must be finite, got {value}")
        low, high = self.objects
        integers = all(map(is_integer, self.objects))
        if not (integers and 0 <= low <= high):
            raise ValueError(f"objects must be integers 0 <= min <= max, got {self.objects}")
        if not 0 < self.object_radius[0] <= self.object_radius[1]:
            raise ValueError(f"object_radius must be 0 < min <= max, got {self.object_radius}")
        if self.slant < 0 or self.noise_std < 0:
            raise ValueError(
                f"slant and noise_std must be >= 0, got {self.slant} and {self.noise_std}"
            )
        if not 0 <= self.photometric < 1:
            raise ValueError(f"photometric must be in [0, 1), got {self.photometric}")
        if not (0 <= self.textureless <= 1 and 0 <= self.repetitive <= 1):
            raise ValueError(
                "textureless and repetitive are probabilities in [0, 1], got "
                f"{self.textureless} and {self.repetitive}"
            )
        if self.min_texture_scale < 1:
            raise ValueError(f"min_texture_scale must be >= 1 px, got {self.min_texture_scale}")
        if not 0 <= self.contrast[0] <= self.contrast[1] <= 1:
            raise ValueError(f"contrast must be 0 <= min <= max <= 1, got {self.contrast}")


def available_difficulties() -> list[str]:
    """Names accepted by :func:`resolve_difficulty`."""
    return list(_LEVELS)


def resolve_difficulty(difficulty: str | float | Difficulty) -> Difficulty:
    """A :class:`Difficulty` from a preset name, a level in [0, 1], or an instance."""
    if isinstance(difficulty, Difficulty):
        return difficulty
    if isinstance(difficulty, str):
        if difficulty not in _LEVELS:
            names = ", ".join(available_difficulties())
            raise ValueError(f"unknown difficulty {difficulty!r}; available: {names}")
        return Difficulty.at(_LEVELS[difficulty])
    return Difficulty.at(float(difficulty))


# ----------------------------------------------------------------------------------------------
# Geometry
@dataclass(frozen=True)
class Plane:
    """Disparity plane ``d(x, y) = a + b*x + c*y`` in left-image pixels (``b < 1``)."""

    a: float
    b: float
    c: float

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.a + self.b * x + self.c * y

    def source(self, x_view: np.ndarray, y: np.ndarray, shift: float) -> np.ndarray:
        """Left coordinate ``u`` of the surface point seen at ``x_view`` (shift 0 left, 1 right)."""
        return (x_view + shift * (self.a + self.c * y)) / (1.0 - shift * self.b)


class Shape(Protocol):
    """A foreground outline in surface coordinates (:class:`Ellipse`, :class:`ConvexPolygon`):
    ``contains`` tells which points lie inside, ``bounds`` is ``(x0, x1, y0, y1)``."""

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def bounds(self) -> tuple[float, float, float, float]: ...  # x0, x1, y0, y1


@dataclass(frozen=True)
class Ellipse:
    cx: float
    cy: float
    rx: float
    ry: float
    angle: float

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        dx, dy = x - self.cx, y - self.cy
        return ((dx * cos + dy * sin) / self.rx) ** 2 + ((dy * cos - dx * sin) / self.ry) ** 2 <= 1

    def bounds(self) -> tuple[float, float, float, float]:
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        half_w = math.hypot(self.rx * cos, self.ry * sin)
        half_h = math.hypot(self.rx * sin, self.ry * cos)
        return self.cx - half_w, self.cx + half_w, self.cy - half_h, self.cy + half_h


@dataclass(frozen=True)
class ConvexPolygon:
    """Convex polygon whose vertices run so that the interior lies left of each edge
    (``cross(edge, point - start) >= 0``)."""

    vertices: tuple[tuple[float, float], ...]

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        inside = np.ones(np.broadcast_shapes(np.shape(x), np.shape(y)), dtype=bool)
        points = self.vertices
        for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1], strict=True):
            inside &= (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) >= 0
        return inside

    def bounds(self) -> tuple[float, float, float, float]:
        xs, ys = zip(*self.vertices, strict=True)
        return min(xs), max(xs), min(ys), max(ys)


# ----------------------------------------------------------------------------------------------
# Textures: scalar patterns in [0, 1] of surface coordinates, mapped to a two-colour ramp
class Pattern(Protocol):
    """A scalar pattern in [0, 1] of the surface coordinates ``(u, v)``: :class:`ValueNoise`,
    :class:`Stripes`, :class:`Checkers` or :class:`Gradient`."""

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ValueNoise:
    """Lattice noise with smoothstep interpolation (a low-pass filtered white noise)."""

    lattice: np.ndarray  # [rows, cols] uniform values; node (i, j) sits at (origin + j*s, i*s)
    spacing: float
    origin: float

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        rows, cols = self.lattice.shape
        gx = np.clip((u - self.origin) / self.spacing, 0, cols - 1.001)
        gy = np.clip(v / self.spacing, 0, rows - 1.001)
        x_floor, y_floor = np.floor(gx), np.floor(gy)  # float floors: float32 stays float32
        fx, fy = gx - x_floor, gy - y_floor
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        # v may be a column [R, 1] broadcast against u [R, C]
        base = y_floor.astype(np.int32) * cols + x_floor.astype(np.int32)
        flat = self.lattice.ravel()
        corner = flat.take(base)
        top = corner + fx * (flat.take(base + 1) - corner)
        corner = flat.take(base + cols)
        bottom = corner + fx * (flat.take(base + cols + 1) - corner)
        return top + fy * (bottom - top)


@dataclass(frozen=True)
class Stripes:
    angle: float
    period: float
    phase: float

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        t = u * math.cos(self.angle) + v * math.sin(self.angle)
        return 0.5 + 0.5 * np.sin(t * (2 * np.pi / self.period) + self.phase)


@dataclass(frozen=True)
class Checkers:
    angle: float
    period: float

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        k = np.pi / self.period
        wave = np.sin((u * cos + v * sin) * k) * np.sin((v * cos - u * sin) * k)
        return 0.5 + 0.5 * np.tanh(4 * wave)  # smooth edges: squares without aliasing


@dataclass(frozen=True)
class Gradient:
    angle: float
    length: float
    offset: float

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        t = u * math.cos(self.angle) + v * math.sin(self.angle)
        return np.clip(0.5 + (t - self.offset) / self.length, 0, 1)


@dataclass(frozen=True)
class Texture:
    """``colour = low + (high - low) * clip(bias + sum(w * pattern), 0, 1)``.

    No patterns gives the flat colour ``low``.
    """

    low: tuple[float, float, float]
    high: tuple[float, float, float]
    patterns: tuple[Pattern, ...] = ()
    weights: tuple[float, ...] = ()
    bias: float = 0.0

    @property
    def flat(self) -> bool:
        return not self.patterns

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Colours ``[3, *shape]`` float32 at surface coordinates ``u, v`` (broadcast together)."""
        shape = np.broadcast_shapes(np.shape(u), np.shape(v))
        low = np.asarray(self.low, dtype=np.float32).reshape(3, *[1] * len(shape))
        if self.flat:
            return np.broadcast_to(low, (3, *shape)).copy()
        u32, v32 = u.astype(np.float32, copy=False), v.astype(np.float32, copy=False)
        value = self.bias + sum(
            w * p(u32, v32) for p, w in zip(self.patterns, self.weights, strict=True)
        )
        value = np.clip(np.broadcast_to(value, shape), 0, 1).astype(np.float32, copy=False)
        high = np.asarray(self.high, dtype=np.float32).reshape(low.shape)
        return low + (high - low) * value[None]


@dataclass(frozen=True)
class Layer:
    """A textured planar surface; ``shape`` None covers the whole plane (the background)."""

    plane: Plane
    texture: Texture
    shape: Shape | None = None


@dataclass(frozen=True)
class Scene:
    """Layers (background first) and the right camera's photometric response."""

    height: int
    width: int
    layers: tuple[Layer, ...]
    right_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    right_bias: float = 0.0
    right_gamma: float = 1.0
    noise_std: float = 0.0


# ----------------------------------------------------------------------------------------------
# Rendering
def visible_surface(
    scene: Scene, x_view: np.ndarray, rows: np.ndarray, shift: float, *, grid: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Z-buffer the layers at view positions ``(x_view[i, j], rows[i])``.

    Args:
        scene: the scene.
        x_view: ``[R, C]`` float32 x coordinates in the view (any values).
        rows: ``[R]`` ascending y coordinates of the rows of ``x_view``.
        shift: 0 for the left view, 1 for the right view.
        grid: True when every row of ``x_view`` is the same ascending grid (lets a layer be
            evaluated on its bounding box only).

    Returns:
        ``(disparity, label, u)``: the disparity of the nearest surface, the index of its layer
        and the left-image x coordinate of the surface point, each ``[R, C]``.
    """
    y = rows[:, None]
    background = scene.layers[0]
    u = background.plane.source(x_view, y, shift)
    disparity = background.plane(u, y)
    label = np.zeros(x_view.shape, dtype=np.int16)
    for index, layer in enumerate(scene.layers[1:], start=1):
        x0, x1, y0, y1 = layer.shape.bounds()
        r0, r1 = np.searchsorted(rows, y0, "left"), np.searchsorted(rows, y1, "right")
        if r0 >= r1:
            continue
        if grid:
            columns = x_view[0]
            plane = layer.plane  # an affine disparity is extreme at the corners of the box
            low_d = plane.a + min(plane.b * x0, plane.b * x1) + min(plane.c * y0, plane.c * y1)
            high_d = plane.a + max(plane.b * x0, plane.b * x1) + max(plane.c * y0, plane.c * y1)
            lo, hi = x0 - shift * high_d, x1 - shift * low_d
            c0, c1 = np.searchsorted(columns, lo, "left"), np.searchsorted(columns, hi, "right")
            if c0 >= c1:
                continue
            window = (slice(r0, r1), slice(c0, c1))
        else:
            window = (slice(r0, r1), slice(None))
        yw = y[window[0]]
        u_layer = layer.plane.source(x_view[window], yw, shift)
        d_layer = layer.plane(u_layer, yw)
        wins = layer.shape.contains(u_layer, yw) & (d_layer > disparity[window])
        np.copyto(disparity[window], d_layer, where=wins)
        np.copyto(u[window], u_layer, where=wins)
        np.copyto(label[window], np.int16(index), where=wins)
    return disparity, label, u


def _shade(scene: Scene, label: np.ndarray, u: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Colours ``[3, R, C]`` of the surface points ``(u, rows)`` of the labelled layers."""
    image = np.empty((3, *u.shape), dtype=np.float32)
    for index, layer in enumerate(scene.layers):
        mine = label == index
        row_hits, col_hits = np.flatnonzero(mine.any(1)), np.flatnonzero(mine.any(0))
        if row_hits.size == 0:
            continue
        # dense evaluation on the layer's bounding window beats gathering scattered pixels
        window = (slice(row_hits[0], row_hits[-1] + 1), slice(col_hits[0], col_hits[-1] + 1))
        colours = layer.texture(u[window], rows[window[0], None])
        np.copyto(image[:, window[0], window[1]], colours, where=mine[window])
    return image


def _local_deviation(image: np.ndarray, window: int) -> np.ndarray:
    """RMS distance of the colours in a ``window`` box (edge-replicated) from their mean."""
    height, width = image.shape[1:]
    half = window // 2
    planes = np.concatenate([image, (image * image).sum(0, keepdims=True)])
    planes = np.pad(planes, ((0, 0), (half, half), (half, half)), mode="edge")
    rows = planes[:, :height].copy()
    for offset in range(1, window):
        rows += planes[:, offset : offset + height]
    box = rows[:, :, :width].copy()
    for offset in range(1, window):
        box += rows[:, :, offset : offset + width]
    box /= window * window
    variance = box[3] - (box[:3] ** 2).sum(0)
    return np.sqrt(np.maximum(variance, 0))


def render_scene(scene: Scene, rng: np.random.Generator | None = None) -> StereoSample:
    """Render both views, the exact left disparity and the occlusion / textureless masks.

    ``rng`` draws the sensor noise (none when ``rng`` is None or ``scene.noise_std`` is 0).
    """
    height, width = scene.height, scene.width
    rows = np.arange(height, dtype=np.float32)
    columns = np.broadcast_to(np.arange(width, dtype=np.float32), (height, width))

    disparity, label, u = visible_surface(scene, columns, rows, 0.0, grid=True)
    left = _shade(scene, label, u, rows)
    _, label_r, u_r = visible_surface(scene, columns, rows, 1.0, grid=True)
    right = _shade(scene, label_r, u_r, rows)

    match = columns - disparity
    out_of_frame = (match < 0) | (match > width - 1)
    front, _, _ = visible_surface(scene, match, rows, 1.0)
    occluded = out_of_frame | (front > disparity + _OCCLUSION_EPS)
    textureless = _local_deviation(left, _TEXTURELESS_WINDOW) < _TEXTURELESS_STD

    gain = np.asarray(scene.right_gain, dtype=np.float32)[:, None, None]
    right = np.clip(gain * right**scene.right_gamma + scene.right_bias, 0, 1)
    if rng is not None and scene.noise_std > 0:
        # zero-mean uniform noise of std noise_std: a quarter of the cost of Gaussian draws
        noise = rng.random((2, *left.shape), dtype=np.float32) - np.float32(0.5)
        noise *= np.float32(scene.noise_std * np.sqrt(12.0))
        left += noise[0]
        right += noise[1]
    left = np.clip(left, 0, 1, out=left)
    right = np.clip(right, 0, 1).astype(np.float32, copy=False)

    def mask(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x))[None]

    return StereoSample(
        left=torch.from_numpy(left),
        right=torch.from_numpy(right),
        disparity=torch.from_numpy(disparity)[None],
        valid=torch.ones(1, height, width, dtype=torch.bool),
        meta={
            "occluded": mask(occluded),
            "out_of_frame": mask(out_of_frame),
            "textureless": mask(textureless),
        },
    )


# ----------------------------------------------------------------------------------------------
# Scene sampling
def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    # Python floats keep float32 arrays float32 in arithmetic (numpy scalars would promote)
    return float(rng.uniform(low, high))


def _plane(
    rng: np.random.Generator,
    centre: tuple[float, float],
    half_extent: tuple[float, float],
    disparity: float,
    max_gradient: float,
    limits: tuple[float, float],
) -> Plane:
    """A plane through ``disparity`` at ``centre`` that stays within ``limits`` on the box."""
    gx, gy = rng.uniform(-max_gradient, max_gradient, size=2)
    spread = abs(gx) * half_extent[0] + abs(gy) * half_extent[1]
    room = min(disparity - limits[0], limits[1] - disparity)
    if spread > room:
        scale = max(room, 0.0) / spread
        gx, gy = gx * scale, gy * scale
    return Plane(float(disparity - gx * centre[0] - gy * centre[1]), float(gx), float(gy))


def _colours(rng: np.random.Generator, contrast: tuple[float, float]):
    low = rng.uniform(0.05, 0.95, size=3)
    direction = rng.uniform(-1, 1, size=3)
    direction /= max(np.abs(direction).max(), 1e-6)
    high = np.clip(low + _uniform(rng, *contrast) * direction, 0, 1)
    return tuple(float(c) for c in low), tuple(float(c) for c in high)


def _texture(
    rng: np.random.Generator,
    difficulty: Difficulty,
    extent: tuple[float, float, float],
    flat: bool,
) -> Texture:
    """A random texture; ``extent`` = (x_min, x_max, y_max) of the surface coordinates used."""
    low, high = _colours(rng, difficulty.contrast)
    if flat:
        return Texture(low, high)
    finest = difficulty.min_texture_scale
    if rng.random() < difficulty.repetitive:  # fine period: ambiguous matches
        period = float(rng.uniform(finest, max(finest, 12.0)))
        pattern = (
            Stripes(_uniform(rng, 0, np.pi), period, _uniform(rng, 0, 2 * np.pi))
            if rng.random() < 0.5
            else Checkers(_uniform(rng, 0, np.pi), period)
        )
        return Texture(low, high, (pattern,), (1.0,))
    kind = rng.choice(4, p=[0.55, 0.15, 0.15, 0.15])
    x_min, x_max, y_max = extent
    if kind == 0:  # multi-scale filtered noise, octaves down to the finest scale
        patterns, weights = [], []
        spacing = max(float(np.exp(rng.uniform(np.log(8.0), np.log(64.0)))), finest)
        while spacing >= finest and len(patterns) < 3:
            rows = int(np.ceil(y_max / spacing)) + 2
            cols = int(np.ceil((x_max - x_min) / spacing)) + 3
            lattice = rng.random((rows, cols), dtype=np.float32) * 2 - 1
            patterns.append(ValueNoise(lattice, spacing, x_min - spacing))
            weights.append(0.5 ** len(weights))
            spacing /= 2
        # zero-mean octaves in [-1, 1]; the gain stretches their narrow sum over the colour ramp
        gain = 1.5 / sum(weights)
        return Texture(low, high, tuple(patterns), tuple(w * gain for w in weights), bias=0.5)
    if kind == 1:
        period = float(rng.uniform(max(finest, 8.0), 48.0))
        pattern = Stripes(_uniform(rng, 0, np.pi), period, _uniform(rng, 0, 2 * np.pi))
    elif kind == 2:
        pattern = Checkers(_uniform(rng, 0, np.pi), float(rng.uniform(max(finest, 8.0), 48.0)))
    else:  # smooth gradient: almost textureless
        pattern = Gradient(
            _uniform(rng, 0, 2 * np.pi),
            float(_uniform(rng, 50, 400)),
            float(_uniform(rng, 0, x_max)),
        )
    return Texture(low, high, (pattern,), (1.0,))


def _shape(rng: np.random.Generator, centre: tuple[float, float], radius: float):
    if rng.random() < 0.4:
        return Ellipse(
            centre[0], centre[1], radius, radius * _uniform(rng, 0.4, 1.0), _uniform(rng, 0, np.pi)
        )
    count = int(rng.integers(3, 9))
    angles = rng.uniform(0, 2 * np.pi, size=count)
    radii = radius * rng.uniform(0.6, 1.0, size=count)
    points = np.stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)], 1)
    hull = _convex_hull(points)
    if len(hull) < 3:  # degenerate draw (coincident points): fall back to an ellipse
        return Ellipse(centre[0], centre[1], radius, radius, 0.0)
    return ConvexPolygon(tuple((float(x), float(y)) for x, y in hull))


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone-chain hull, vertices ordered so that the interior is left of each edge."""
    ordered = points[np.lexsort((points[:, 1], points[:, 0]))]

    def half(chain_points: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for p in chain_points:
            while len(chain) >= 2:
                (ax, ay), (bx, by) = chain[-2], chain[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 0:
                    break
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(ordered), half(ordered[::-1])
    return np.array(lower[:-1] + upper[:-1])


def sample_scene(
    rng: np.random.Generator, size: tuple[int, int], max_disparity: float, difficulty: Difficulty
) -> Scene:
    """Draw a random scene (see the module docstring)."""
    height, width = size
    dmax = float(max_disparity)
    extent = (0.0, width + dmax, float(height))  # surface x seen by either view, and y
    max_gradient = min(difficulty.slant * dmax / width, 0.5)
    # the background is seen at surface x in [0, W - 1 + max_disparity] (by the right view)
    half = ((width - 1 + dmax) / 2, (height - 1) / 2)
    background = Layer(
        _plane(
            rng,
            half,
            half,
            _uniform(rng, 0.05, 0.3) * dmax,
            max_gradient,
            (0.02 * dmax, 0.35 * dmax),
        ),
        _texture(rng, difficulty, extent, flat=False),
    )
    layers = [background]
    short = min(height, width)
    for _ in range(int(rng.integers(difficulty.objects[0], difficulty.objects[1] + 1))):
        centre = (_uniform(rng, -0.1, 1.1) * width, _uniform(rng, 0, 1) * height)
        radius = _uniform(rng, *difficulty.object_radius) * short
        plane = _plane(
            rng,
            centre,
            (radius, radius),
            _uniform(rng, 0.4, 1.0) * dmax,
            max_gradient,
            (0.36 * dmax, dmax),
        )
        flat = rng.random() < difficulty.textureless
        layers.append(
            Layer(plane, _texture(rng, difficulty, extent, flat), _shape(rng, centre, radius))
        )
    p = difficulty.photometric
    return Scene(
        height=height,
        width=width,
        layers=tuple(layers),
        right_gain=tuple(float(g) for g in 1 + rng.uniform(-p, p, size=3)),
        right_bias=float(_uniform(rng, -p, p) / 2),
        right_gamma=float(1 + _uniform(rng, -p, p)),
        noise_std=difficulty.noise_std,
    )


# ----------------------------------------------------------------------------------------------
class FlyingShapes(StereoDataset):
    """Procedural stereo pairs with exact disparity and masks of the hard regions.

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``; each draws from its own seed stream, so
            their scenes are disjoint and validating on ``"val"`` leaves the test scenes unseen.
        length: number of samples.
        size: ``(height, width)`` of the pairs.
        max_disparity: upper bound of every disparity (px); all disparities are positive.
        difficulty: a preset name (:func:`available_difficulties`), a level in [0, 1], or a
            :class:`Difficulty`.
        seed: sample ``i`` of a split is the same for the same ``(seed, split, i)``.
        transform: optional transform; it draws from a generator of ``(seed, index, epoch)``.

    Example:
        >>> data = FlyingShapes("train", length=100, size=(64, 128), max_disparity=24)
        >>> left, right, disparity, valid, meta = data[0]
        >>> left.shape, disparity.shape, sorted(meta)
        (torch.Size([3, 64, 128]), torch.Size([1, 64, 128]), ['name', 'occluded', \
'out_of_frame', 'textureless'])
    """

    stream = 1

    def __init__(
        self,
        split: str = "train",
        length: int = 1000,
        size: tuple[int, int] = (256, 512),
        max_disparity: float = 64.0,
        difficulty: str | float | Difficulty = "medium",
        seed: int = 0,
        transform: Transform | None = None,
    ) -> None:
        if split not in _SPLITS:
            names = ", ".join(map(repr, _SPLITS))
            raise ValueError(f"split must be one of {names}, got {split!r}")
        # int() would quietly truncate a fractional length or size
        if not is_integer(length) or length < 0:
            raise ValueError(f"length must be an int >= 0, got {length!r}")
        if len(size) != 2 or not all(map(is_integer, size)) or min(size) < 2:
            raise ValueError(f"size must be two ints, at least 2x2, got {size!r}")
        height, width = int(size[0]), int(size[1])
        if not 0 < max_disparity < 2 * width:
            raise ValueError(f"max_disparity must be in (0, 2 * width), got {max_disparity}")
        super().__init__(transform=transform, seed=seed)
        self.split, self.length, self.size = split, int(length), (height, width)
        self.max_disparity = float(max_disparity)
        self.difficulty = resolve_difficulty(difficulty)

    def __len__(self) -> int:
        return self.length

    def _rng(self, index: int) -> np.random.Generator:
        key = np.random.SeedSequence(self.seed, spawn_key=(_SPLITS[self.split], index))
        return np.random.default_rng(key)

    def scene(self, index: int) -> Scene:
        """The scene of sample ``index`` (what :meth:`load` renders)."""
        rng = self._rng(self.checked_index(index))  # index 10 of 3 samples is no sample's scene
        return sample_scene(rng, self.size, self.max_disparity, self.difficulty)

    def load(self, index: int) -> StereoSample:
        rng = self._rng(index)
        scene = sample_scene(rng, self.size, self.max_disparity, self.difficulty)
        sample = render_scene(scene, rng)
        return sample._replace(meta={"name": f"{self.split}/{index:06d}", **sample.meta})
