"""Procedural dynamic stereo video with exact ground truth: for training, tests and demos.

A scene is a stack of textured planar (optionally curved) layers seen by a rectified stereo
pair: a background that fills the view and several foreground objects of random shape. Each
layer moves in the image (translation, rotation, scale, plus the parallax of a panning camera)
and its disparity is a plane in the layer's own coordinates (so objects are slanted) whose
offset changes over time (motion in depth). Nearer layers (larger disparity) hide farther ones
in each view separately, so occlusions are right in both views.

Why the ground truth is exact: a layer's colour at a left pixel ``x`` is its texture at
``A x`` (``A`` an affine map, per layer and frame), and its disparity there is the plane
``d(x) = p0 + p1 x + p2 y``. The same scene point appears in the right view at
``x_r = x - d(x)``, which inverts in closed form (``x = (x_r + p0 + p2 y) / (1 - p1)``), so the
right view is the texture under another affine map and is rendered directly, not warped from
the left one. Left and right colours of a point differ only by the per-view photometric change
and noise that the options add.

Curved surfaces (``SceneOptions.curved``): a layer may add a bump to its plane, a dome or a
cylinder ``h * (1 - |Q (u - c)|^2)`` in its texture coordinates ``u``, bulging towards the camera.
Its right view has no closed form; each right pixel's left position is the fixed point of
``x = (x_r + p0 + p2 y + bump(x, y)) / (1 - p1)``, a contraction because the bump's slope is
bounded (iterated to well under 1e-6 px), and the texture is sampled there.

Convention: frames are RGB uint8 ``[T, H, W, 3]``; ``disparity[t]`` is the left view's, in
pixels, positive (``right(x - d, y) ~ left(x, y)``); ``flow[t]`` is the right view's flow from
frame ``t`` to ``t + 1`` (``R[t](x) ~ R[t+1](x + f)``, the backward flow of
:mod:`bidastereo.flow.base`), in full-resolution pixels, ``(x, y)`` order.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .photos import PHOTO_SETS, photo_texture


@dataclass(frozen=True)
class SceneOptions:
    """What a generated clip looks like. Disparities and speeds are in pixels (per frame)."""

    height: int = 256
    width: int = 320
    frames: int = 20
    objects: tuple[int, int] = (2, 6)  # fewest and most foreground objects
    disparity_range: tuple[float, float] = (1.0, 48.0)
    max_slant: float = 0.12  # largest |d disparity / d x| (and / d y) of a plane
    max_speed: float = 4.0  # largest object speed in the image, pixels per frame
    max_depth_speed: float = 0.6  # largest disparity change per frame
    camera_motion: bool = True  # a panning and rocking camera: parallax proportional to disparity
    photometric: bool = True  # per-view gain, bias and gamma, per-frame flicker
    noise: float = 2.0  # std of the per-frame Gaussian sensor noise, grey levels
    textureless: float = 0.15  # probability that a layer is (almost) untextured
    # Texture edges that are not depth edges: dead leaves, text, posters and shadows inside one
    # surface (off by default, so that the clips of 0.2.0's seeds stay as they were).
    rich_textures: bool = False
    # Depth edges that are not colour edges: probability that an object wears a piece of the
    # background's texture (the same colours and statistics as what it occludes).
    shared_texture: float = 0.0
    # Non-planar surfaces: probability that a layer is a dome or a cylinder instead of a plane
    # (off by default, so that the clips of earlier seeds stay as they were).
    curved: float = 0.0
    # Real surfaces: probability that a layer wears a crop of a real photograph (bidastereo.photos;
    # needs the train extra) from the set ``photos`` names ("training"; "test" is the test family's).
    photo_textures: float = 0.0
    photos: str = "training"
    # Large untextured regions with real shading: probability that an untextured layer is lit
    # (a smooth relief under a directional light) instead of a faint gradient.
    shading: float = 0.0

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise InputError(f"synthetic frames must be at least 8x8 pixels, got {self.height}x{self.width}")
        if self.frames < 1:
            raise InputError(f"a synthetic clip needs at least 1 frame, got {self.frames}")
        low, high = self.disparity_range
        if not 0 < low < high:
            raise InputError(f"disparity_range must be (low, high) with 0 < low < high, got {self.disparity_range}")
        if not 0 <= self.max_slant < 0.5:
            raise InputError(f"max_slant must be in [0, 0.5), got {self.max_slant}")
        if not 0 <= self.shared_texture <= 1:
            raise InputError(f"shared_texture must be a probability in [0, 1], got {self.shared_texture}")
        for name in ("curved", "photo_textures", "shading"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if self.photos not in PHOTO_SETS:
            raise InputError(f"photos must be one of {sorted(PHOTO_SETS)}, got {self.photos!r}")
        if not 0 <= self.objects[0] <= self.objects[1]:
            raise InputError(f"objects must be (fewest, most) with 0 <= fewest <= most, got {self.objects}")


#: The README's quick-start clip is ``generate_clip(0, QUICK_START)`` (what ``bidastereo synth``
#: writes by default): 0.2.0's default options, spelled out so that it stays a fixed test case
#: (``benchmarks/quality.py``) whatever later defaults become.
QUICK_START = SceneOptions(
    height=256, width=320, frames=20, objects=(2, 6), disparity_range=(1.0, 48.0), max_slant=0.12, max_speed=4.0,
    max_depth_speed=0.6, camera_motion=True, photometric=True, noise=2.0, textureless=0.15,
    rich_textures=False, shared_texture=0.0, curved=0.0,
)


@dataclass(frozen=True)
class SyntheticClip:
    """A rendered clip and its ground truth (see the module's convention)."""

    left: np.ndarray  # [T, H, W, 3] uint8
    right: np.ndarray  # [T, H, W, 3] uint8
    disparity: np.ndarray  # [T, H, W] float32, left view, pixels, > 0 everywhere
    visible: np.ndarray  # [T, H, W] bool: the left pixel's point is seen in the right view too
    flow: np.ndarray  # [T - 1, H, W, 2] float32, right view, frame t -> t + 1
    flow_valid: np.ndarray  # [T - 1, H, W] bool: the point is still seen, inside the frame, at t + 1


@dataclass
class _Layer:
    texture: np.ndarray  # [h, w, 3] float32 in [0, 255]
    mask: np.ndarray  # [h, w] uint8, 1 where the layer exists (all ones for the background)
    centre: np.ndarray  # image position of the texture centre at frame 0
    velocity: np.ndarray  # image pixels per frame
    angle: float
    spin: float  # radians per frame
    scale: float
    growth: float  # scale factor per frame
    offset: float  # disparity at the texture centre, frame 0
    depth_speed: float  # disparity change per frame
    slant: np.ndarray  # disparity gradient in texture pixels (du, dv)
    bump: float = 0.0  # disparity a curved surface adds at its crest (0: a plane)
    bump_shape: np.ndarray | None = None  # 2x2, texture offset -> bump coordinates q, |q| <= 1 on the texture

    @property
    def texture_centre(self) -> np.ndarray:
        return np.array([self.texture.shape[1] / 2, self.texture.shape[0] / 2])

    def texture_map(self, t: int) -> np.ndarray:
        """3x3 affine map from left-image pixels to texture pixels at frame ``t``."""
        angle = self.angle + self.spin * t
        scale = self.scale * self.growth**t
        cos, sin = math.cos(angle) / scale, math.sin(angle) / scale
        centre = self.centre + self.velocity * t
        rotation = np.array([[cos, sin], [-sin, cos]])
        matrix = np.eye(3)
        matrix[:2, :2] = rotation
        matrix[:2, 2] = self.texture_centre - rotation @ centre
        return matrix

    def disparity_plane(self, t: int, texture_map: np.ndarray) -> np.ndarray:
        """``(p0, p1, p2)`` with ``d = p0 + p1 x + p2 y`` in left-image pixels at frame ``t``."""
        gradient = self.slant @ texture_map[:2, :2]  # d/dx, d/dy through u = A x + b
        p0 = self.offset + self.depth_speed * t + self.slant @ (texture_map[:2, 2] - self.texture_centre)
        return np.array([p0, gradient[0], gradient[1]])

    def disparity(self, t: int, texture_map: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """The left view's disparity of this surface at left-image points ``(xs, ys)``."""
        p0, p1, p2 = self.disparity_plane(t, texture_map)
        return p0 + p1 * xs + p2 * ys + self.bump_at(*_to_texture(texture_map, xs, ys))

    def bump_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray | float:
        """What the bump adds at texture points ``(u, v)``: ``h * max(0, 1 - |q|^2)``, ``q = Q (u - c)``."""
        if not self.bump:
            return 0.0
        u, v = u - self.texture_centre[0], v - self.texture_centre[1]
        q0 = self.bump_shape[0, 0] * u + self.bump_shape[0, 1] * v
        q1 = self.bump_shape[1, 0] * u + self.bump_shape[1, 1] * v
        return self.bump * np.maximum(0.0, 1.0 - (q0**2 + q1**2))

    def left_x_of_right(self, t: int, texture_map: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Left-image ``x`` of the surface point seen at right-image points ``(xs, ys)`` (same row):
        the plane's closed form, then the fixed point of the bump (a contraction, see the module)."""
        p0, p1, p2 = self.disparity_plane(t, texture_map)
        x = (xs + p0 + p2 * ys) / (1 - p1)
        for _ in range(_BUMP_ITERATIONS if self.bump else 0):
            x = (xs + p0 + p2 * ys + self.bump_at(*_to_texture(texture_map, x, ys))) / (1 - p1)
        return x


def _to_texture(texture_map: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates ``(u, v)`` of image points ``(xs, ys)`` under a 3x3 affine map."""
    u = texture_map[0, 0] * xs + texture_map[0, 1] * ys + texture_map[0, 2]
    v = texture_map[1, 0] * xs + texture_map[1, 1] * ys + texture_map[1, 2]
    return u, v


#: Fixed-point iterations of a curved surface's right view: each shrinks the error by the bump's
#: slope over ``1 - p1`` (at most about 0.2 / 0.75 with the largest planes' slopes), so 16 shrink a
#: start error of the bump's height (at most 0.25 of the largest disparity) below 1e-6 px.
_BUMP_ITERATIONS = 16
#: Largest slope of a bump in the image at the layer's initial scale (d disparity / d x).
_BUMP_SLOPE = 0.2


def generate_clip(seed: int, options: SceneOptions | None = None) -> SyntheticClip:
    """Render the clip of ``seed``: the same seed and options always give the same clip."""
    options = options or SceneOptions()
    rng = np.random.default_rng(seed)
    layers = _make_scene(rng, options)
    height, width, frames = options.height, options.width, options.frames
    left_images, right_images, disparities, visible = [], [], [], []
    right_ids, right_maps = [], []
    photometric = _Photometric(rng, options)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    for t in range(frames):
        left, left_disp, left_id, _ = _render(layers, t, xs, ys, right_view=False)
        right, _, right_id, maps = _render(layers, t, xs, ys, right_view=True)
        left_images.append(photometric.apply(left, t, view=0, rng=rng))
        right_images.append(photometric.apply(right, t, view=1, rng=rng))
        disparities.append(left_disp)
        visible.append(_seen_in_right(left_disp, left_id, right_id))
        right_ids.append(right_id)
        right_maps.append(maps)
    flows, flow_valid = _right_flows(layers, right_ids, right_maps, xs, ys)
    return SyntheticClip(
        left=np.stack(left_images),
        right=np.stack(right_images),
        disparity=np.stack(disparities).astype(np.float32),
        visible=np.stack(visible),
        flow=flows,
        flow_valid=flow_valid,
    )


# ----------------------------------------------------------------------------- scene
def _make_scene(rng: np.random.Generator, options: SceneOptions) -> list[_Layer]:
    height, width = options.height, options.width
    low, high = options.disparity_range
    span = high - low
    count = int(rng.integers(options.objects[0], options.objects[1] + 1))
    pan = rng.uniform(-1, 1, size=2) * options.max_speed * np.array([1.0, 0.3]) if options.camera_motion else np.zeros(2)
    # Parallax: a camera translation moves each layer in proportion to its disparity.
    parallax = rng.uniform(-1, 1) * options.max_speed / high if options.camera_motion else 0.0
    approach = rng.uniform(-0.5, 1.0) * options.max_depth_speed * 0.5 if options.camera_motion else 0.0

    def layer(offset: float, mask: np.ndarray, texture: np.ndarray, centre: np.ndarray, reach: float, background: bool) -> _Layer:
        own = np.zeros(2) if background else rng.uniform(-1, 1, size=2) * options.max_speed
        # Slant and motion in depth are bounded so that the plane stays at disparity >= low / 2
        # over its whole texture (``reach``: farthest texture pixel from its centre) for the clip.
        depth_speed = approach * offset / high + (0.0 if background else rng.uniform(-1, 1) * options.max_depth_speed)
        last = offset + depth_speed * max(options.frames - 1, 0)
        if not low <= last <= high:
            depth_speed = (min(max(last, low), high) - offset) / max(options.frames - 1, 1)
        lowest = min(offset, offset + depth_speed * max(options.frames - 1, 0))
        bound = min(options.max_slant * (0.5 if background else 1.0), max(lowest - low / 2, 0.0) / (2 * reach))
        surface = _Layer(
            texture=texture,
            mask=mask,
            centre=centre,
            velocity=own + pan + np.array([parallax * offset, 0.0]),
            angle=0.0 if background else float(rng.uniform(-math.pi, math.pi)),
            spin=0.0 if background else float(rng.normal(0, 0.02)),
            scale=1.0 if background else float(rng.uniform(0.7, 1.3)),
            growth=1.0 if background else float(math.exp(rng.normal(0, 0.01))),
            offset=offset,
            depth_speed=depth_speed,
            slant=rng.uniform(-1, 1, size=2) * bound,
        )
        if options.curved and rng.random() < options.curved:
            surface.bump, surface.bump_shape = _bump(rng, float(reach), surface.scale, float(high))
        return surface

    # The background texture is large enough to cover the view over the whole clip.
    travel = (np.abs(pan) + abs(parallax) * high) * options.frames + 8
    bg_h = int(height + 2 * travel[1]) + 16
    bg_w = int(width + 2 * travel[0] + high) + 16
    background = _texture(rng, bg_h, bg_w, options)
    bg_offset = low + rng.uniform(0, 0.3) * span
    centre = np.array([width / 2, height / 2])
    layers = [layer(bg_offset, np.ones((bg_h, bg_w), np.uint8), background, centre, math.hypot(bg_h, bg_w) / 2, True)]
    for _ in range(count):
        side = int(rng.uniform(0.15, 0.5) * min(height, width) * 2) + 8
        offset = float(rng.uniform(bg_offset, high))
        centre = rng.uniform([0, 0], [width, height])
        if options.shared_texture and rng.random() < options.shared_texture:
            y, x = rng.integers(0, bg_h - side + 1), rng.integers(0, bg_w - side + 1)
            texture = background[y : y + side, x : x + side].copy()
        else:
            texture = _texture(rng, side, side, options)
        layers.append(layer(offset, _shape_mask(rng, side), texture, centre, side / math.sqrt(2), False))
    return layers


def _bump(rng: np.random.Generator, reach: float, scale: float, high: float) -> tuple[float, np.ndarray]:
    """A dome or a cylinder (along a random axis) over a texture of radius ``reach``: its height
    (disparity) and the 2x2 map to its coordinates, whose norm is 1 at ``reach``."""
    if rng.random() < 0.5:
        shape = np.eye(2) / reach
    else:
        angle = rng.uniform(0, math.pi)
        shape = np.array([[math.cos(angle), math.sin(angle)], [0.0, 0.0]]) / reach
    # The slope of h (1 - |q|^2) peaks at 2 h / reach (texture pixels), over ``scale`` in the image.
    height = rng.uniform(0.3, 1.0) * min(_BUMP_SLOPE * reach * scale / 2, 0.25 * high)
    return float(height), shape


def _shape_mask(rng: np.random.Generator, side: int) -> np.ndarray:
    """A random blob, polygon, ellipse or rectangle (or a union of two) filling part of a square."""
    mask = np.zeros((side, side), np.uint8)
    centre = side / 2
    for _ in range(1 if rng.random() < 0.7 else 2):
        kind = rng.integers(4)
        cx, cy = centre + rng.normal(0, side * 0.08, size=2)
        radius = side * rng.uniform(0.25, 0.45)
        if kind == 0:
            axes = (int(radius), int(radius * rng.uniform(0.3, 1.0)))
            cv2.ellipse(mask, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        elif kind == 1:
            w, h = radius * rng.uniform(0.4, 1.0, size=2)
            cv2.rectangle(mask, (int(cx - w), int(cy - h)), (int(cx + w), int(cy + h)), 1, -1)
        else:
            vertices = int(rng.integers(3, 12))
            angles = np.sort(rng.uniform(0, 2 * math.pi, vertices))
            radii = radius * (rng.uniform(0.4, 1.0, vertices) if kind == 2 else rng.uniform(0.8, 1.0, vertices))
            points = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
            cv2.fillPoly(mask, [points.astype(np.int32)], 1)
    return mask


# ----------------------------------------------------------------------------- textures
def _texture(rng: np.random.Generator, height: int, width: int, options: SceneOptions) -> np.ndarray:
    """An RGB texture ``[height, width, 3]`` float32 in [0, 255] of a randomly chosen kind."""
    if rng.random() < options.textureless:
        texture = _shaded(rng, height, width) if options.shading and rng.random() < options.shading else _flat(rng, height, width)
    elif options.photo_textures and rng.random() < options.photo_textures:
        texture = photo_texture(rng, height, width, options.photos)
    elif options.rich_textures:
        texture = _rich_texture(rng, height, width)
    else:
        kind = rng.choice(4, p=[0.4, 0.25, 0.2, 0.15])
        maker = (_noise_texture, _shapes_texture, _stripes_texture, _checker_texture)[kind]
        texture = maker(rng, height, width)
    # Slight blur: real optics, and bilinear resampling of the texture stays accurate.
    return cv2.GaussianBlur(texture, (0, 0), 0.6).astype(np.float32)


def _value_noise(rng: np.random.Generator, height: int, width: int, octaves: int, base: float) -> np.ndarray:
    """Fractal noise in [0, 1]: random grids of growing resolution, cubic-upsampled and summed."""
    total = np.zeros((height, width), np.float32)
    weight_sum = 0.0
    for octave in range(octaves):
        cells = base * 2**octave
        grid = rng.random((max(2, int(height / cells) + 2), max(2, int(width / cells) + 2))).astype(np.float32)
        weight = 0.6**octave
        total += weight * cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        weight_sum += weight
    total /= weight_sum
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


def _palette(rng: np.random.Generator, values: np.ndarray, colours: int = 3) -> np.ndarray:
    """Map values in [0, 1] through a random piecewise-linear colour ramp."""
    stops = np.sort(rng.random(colours))
    stops[0], stops[-1] = 0.0, 1.0
    table = rng.uniform(0, 255, size=(colours, 3))
    saturation = rng.uniform(0.0, 1.0)  # from grey to fully coloured: real scenes are mostly muted
    table = saturation * table + (1 - saturation) * table.mean(axis=1, keepdims=True)
    return np.stack([np.interp(values, stops, table[:, c]) for c in range(3)], axis=-1).astype(np.float32)


def _noise_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    base = float(rng.choice([2.0, 4.0, 8.0, 16.0]))
    values = _value_noise(rng, height, width, int(rng.integers(2, 5)), base)
    return _palette(rng, values, int(rng.integers(2, 5)))


def _shapes_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    image = np.empty((height, width, 3), np.float32)
    image[:] = rng.uniform(0, 255, 3)
    area = height * width
    for _ in range(int(rng.integers(20, 60) * max(1.0, area / 40000))):
        colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.uniform(2, max(3, min(height, width) / 6)))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(image, (x, y), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(image, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2))), colour, -1, cv2.LINE_AA)
        else:
            end = (x + int(rng.normal(0, size * 2)), y + int(rng.normal(0, size * 2)))
            cv2.line(image, (x, y), end, colour, int(rng.integers(1, 4)), cv2.LINE_AA)
    return image


def _stripes_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    angle = rng.uniform(0, math.pi)
    period = rng.uniform(4, 24)
    phase = (xs * math.cos(angle) + ys * math.sin(angle)) * 2 * math.pi / period
    values = 0.5 + 0.5 * np.sin(phase)
    values = 0.7 * values + 0.3 * _value_noise(rng, height, width, 2, 8.0)
    return _palette(rng, values, 2)


def _checker_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    ys, xs = np.mgrid[0:height, 0:width]
    cell = int(rng.integers(4, 20))
    values = ((xs // cell + ys // cell) % 2).astype(np.float32)
    values = 0.8 * values + 0.2 * _value_noise(rng, height, width, 2, 4.0)
    return _palette(rng, values, 2)


def _rich_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A texture with edges inside the surface: a base of any kind (dead leaves and text
    included), then posters (patches of another texture) and shadows (darkened polygons)."""
    makers = (_noise_texture, _shapes_texture, _stripes_texture, _checker_texture, _dead_leaves_texture, _text_texture)
    texture = makers[rng.choice(len(makers), p=[0.25, 0.15, 0.1, 0.1, 0.25, 0.15])](rng, height, width)
    for _ in range(int(rng.integers(0, 3))):  # posters, tiles, labels: another texture inside this one
        patch = makers[int(rng.integers(len(makers)))](rng, height, width)
        mask = _shape_mask(rng, max(height, width))[:height, :width].astype(bool)
        shift = rng.integers(-max(height, width) // 3, max(height, width) // 3 + 1, size=2)
        mask = np.roll(mask, tuple(int(v) for v in shift), axis=(0, 1))
        texture[mask] = patch[mask]
    if rng.random() < 0.4:  # a cast shadow: darker, with a soft or a hard edge
        mask = np.roll(_shape_mask(rng, max(height, width))[:height, :width], int(rng.integers(0, width)), axis=1)
        soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), float(rng.uniform(0.5, 6.0)))
        texture = texture * (1 - float(rng.uniform(0.3, 0.7)) * soft[..., None])
    return texture.astype(np.float32)


def _dead_leaves_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Occluding discs and squares with power-law sizes: edges at every scale, like natural images."""
    image = np.empty((height, width, 3), np.float32)
    image[:] = rng.uniform(0, 255, 3)
    base = rng.uniform(0, 255, 3)
    spread = rng.uniform(30, 160)  # how far leaf colours stray from the surface's own colour
    smallest, largest = 2.0, max(4.0, min(height, width) / 3)
    for _ in range(int(min(3000, 6 * height * width / (smallest * largest)))):
        radius = smallest * (largest / smallest) ** rng.random()  # log-uniform: scale-invariant
        colour = tuple(float(c) for c in np.clip(base + rng.normal(0, spread, 3), 0, 255))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.6:
            cv2.circle(image, (x, y), int(radius), colour, -1, cv2.LINE_AA)
        else:
            r = int(radius)
            cv2.rectangle(image, (x - r, y - r), (x + r, y + r), colour, -1, cv2.LINE_AA)
    return image


def _text_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Lines of random characters (signs, pages, labels) on a plain or noisy ground."""
    ground = _noise_texture(rng, height, width) if rng.random() < 0.3 else np.full((height, width, 3), rng.uniform(0, 255, 3))
    image = np.ascontiguousarray(np.clip(ground, 0, 255).astype(np.uint8))  # putText draws on 8-bit images only
    ink = tuple(float(c) for c in rng.uniform(0, 255, 3))
    scale = float(rng.uniform(0.3, 1.5))
    step = max(6, int(26 * scale))
    letters = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 "))
    for y in range(step, height + step, step):
        line = "".join(rng.choice(letters, size=max(1, width // max(4, int(12 * scale)))))
        font = int(rng.choice([cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_PLAIN]))
        cv2.putText(image, line, (int(rng.integers(-step, 4)), y), font, scale, ink, int(rng.integers(1, 3)), cv2.LINE_AA)
    return image.astype(np.float32)


def _flat(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Nearly textureless: one colour, a faint gradient and faint noise (walls, sky, tables)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    gradient = (xs / width - 0.5) * rng.normal(0, 20) + (ys / height - 0.5) * rng.normal(0, 20)
    values = rng.uniform(20, 235, 3)[None, None] + gradient[..., None]
    return (values + rng.normal(0, 1.0) * _value_noise(rng, height, width, 2, 4.0)[..., None]).astype(np.float32)


def _shaded(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """An untextured, lit surface: one colour under a directional light on a smooth relief
    (Lambertian shading of a low-frequency height field), the faint noise of a real wall."""
    relief = _value_noise(rng, height, width, 2, float(rng.uniform(32, 128))) * rng.uniform(4, 40)
    dy, dx = np.gradient(relief.astype(np.float32))
    normal = np.stack([-dx, -dy, np.ones_like(dx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    light = rng.normal(0, 1, 3)
    light[2] = abs(light[2]) + 0.5
    light /= np.linalg.norm(light)
    ambient = rng.uniform(0.2, 0.5)
    shade = ambient + (1 - ambient) * np.clip(normal @ light, 0, 1)
    colour = rng.uniform(30, 240, 3)
    values = shade[..., None] * colour[None, None] + rng.normal(0, 0.7, size=(height, width, 1))
    return values.astype(np.float32)


# ----------------------------------------------------------------------------- rendering
def _render(
    layers: list[_Layer], t: int, xs: np.ndarray, ys: np.ndarray, *, right_view: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray | None]]:
    """Colour ``[H, W, 3]``, disparity, front layer id and each layer's 3x3 image->texture map
    (``None`` for a curved layer, which has none).

    ``xs``/``ys``: the pixel coordinates ``[H, W]`` (float64) of the view.
    """
    height, width = xs.shape
    colour = np.zeros((height, width, 3), np.float32)
    depth = np.full((height, width), -np.inf)
    front = np.full((height, width), -1, np.int32)
    maps = []
    for index, layer in enumerate(layers):
        left_map = layer.texture_map(t)
        if layer.bump:
            texture, covered, disparity = _render_curved(layer, t, left_map, xs, ys, right_view=right_view)
            image_map = None
        else:
            texture, covered, disparity, image_map = _render_planar(layer, t, left_map, xs, ys, right_view=right_view)
        maps.append(image_map)
        wins = covered & (disparity > depth)
        colour[wins] = texture[wins]
        depth[wins] = disparity[wins]
        front[wins] = index
    return colour, depth.astype(np.float32), front, maps


def _render_planar(
    layer: _Layer, t: int, left_map: np.ndarray, xs: np.ndarray, ys: np.ndarray, *, right_view: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A planar layer's colour, coverage and disparity in one view, and its image->texture map."""
    height, width = xs.shape
    p0, p1, p2 = layer.disparity_plane(t, left_map)
    if right_view:
        # Right pixel (x_r, y) shows the left pixel x = (x_r + p0 + p2 y) / (1 - p1).
        to_left = np.array([[1 / (1 - p1), p2 / (1 - p1), p0 / (1 - p1)], [0, 1, 0], [0, 0, 1]])
        image_map = left_map @ to_left
        disparity = (xs + p0 + p2 * ys) / (1 - p1) - xs
    else:
        image_map = left_map
        disparity = p0 + p1 * xs + p2 * ys
    affine = image_map[:2].astype(np.float32)
    flags = cv2.WARP_INVERSE_MAP
    texture = cv2.warpAffine(
        layer.texture, affine, (width, height), flags=flags | cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101
    )
    covered = cv2.warpAffine(
        layer.mask, affine, (width, height), flags=flags | cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
    ).astype(bool)
    return texture, covered, disparity, image_map


def _render_curved(
    layer: _Layer, t: int, left_map: np.ndarray, xs: np.ndarray, ys: np.ndarray, *, right_view: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A curved layer's colour, coverage and disparity in one view, sampled per pixel inside the
    box that its texture can reach (nothing of the layer is seen outside it)."""
    height, width = xs.shape
    texture = np.zeros((height, width, 3), np.float32)
    covered = np.zeros((height, width), bool)
    disparity = np.full((height, width), -np.inf)
    box = _reach(layer, t, left_map, width, height, right_view=right_view)
    if box is None:
        return texture, covered, disparity
    xs, ys = xs[box], ys[box]
    left_xs = layer.left_x_of_right(t, left_map, xs, ys) if right_view else xs
    disparity[box] = left_xs - xs if right_view else layer.disparity(t, left_map, xs, ys)
    u, v = (coordinate.astype(np.float32) for coordinate in _to_texture(left_map, left_xs, ys))
    texture[box] = cv2.remap(layer.texture, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
    covered[box] = cv2.remap(layer.mask, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT).astype(bool)
    return texture, covered, disparity


def _reach(
    layer: _Layer, t: int, left_map: np.ndarray, width: int, height: int, *, right_view: bool
) -> tuple[slice, slice] | None:
    """Rows and columns of the view where a layer's texture can appear (``None``: nowhere): its
    corners mapped to the left image, and in the right view shifted left by up to its largest
    disparity (the plane's at a corner plus the bump's height), with a margin of 2 pixels."""
    texture_height, texture_width = layer.texture.shape[:2]
    corners = np.array([[0, 0, 1], [texture_width, 0, 1], [0, texture_height, 1], [texture_width, texture_height, 1]], float)
    image = corners @ np.linalg.inv(left_map).T
    p0, p1, p2 = layer.disparity_plane(t, left_map)
    largest = float(np.max(p0 + p1 * image[:, 0] + p2 * image[:, 1])) + layer.bump
    low_x, high_x = image[:, 0].min(), image[:, 0].max()
    if right_view:
        low_x -= max(largest, 0.0)
    x0, x1 = max(int(math.floor(low_x)) - 2, 0), min(int(math.ceil(high_x)) + 3, width)
    y0, y1 = max(int(math.floor(image[:, 1].min())) - 2, 0), min(int(math.ceil(image[:, 1].max())) + 3, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return slice(y0, y1), slice(x0, x1)


def _seen_in_right(disparity: np.ndarray, left_id: np.ndarray, right_id: np.ndarray) -> np.ndarray:
    """Left pixels whose point lands inside the right view on the same layer (both neighbours)."""
    height, width = disparity.shape
    xs = np.arange(width)[None, :] - disparity
    inside = (xs >= 0) & (xs <= width - 1)
    rows = np.arange(height)[:, None]
    low = np.clip(np.floor(xs), 0, width - 1).astype(int)
    high = np.clip(np.ceil(xs), 0, width - 1).astype(int)
    return inside & (right_id[rows, low] == left_id) & (right_id[rows, high] == left_id)


def _right_flows(
    layers: list[_Layer], ids: list[np.ndarray], maps: list[list[np.ndarray | None]], xs: np.ndarray, ys: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Right-view flow t -> t+1 of each pixel's front layer, and where that point is still seen.

    ``maps[t][i]``: layer ``i``'s right image -> texture affine map at frame ``t`` (``None`` for a
    curved layer, whose points are followed through the left view instead)."""
    height, width = xs.shape
    pairs = max(len(ids) - 1, 0)
    flows = np.zeros((pairs, height, width, 2), np.float32)
    valid = np.zeros((pairs, height, width), bool)
    points = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    for t in range(pairs):
        for index in np.unique(ids[t]):
            where = ids[t] == index
            if maps[t][index] is None:
                flows[t][where] = _curved_right_flow(layers[index], t, xs[where], ys[where])
                continue
            step = np.linalg.inv(maps[t + 1][index]) @ maps[t][index]  # image(t) -> texture -> image(t+1)
            moved = points[where] @ step.T
            flows[t][where] = (moved[:, :2] - points[where][:, :2]).astype(np.float32)
        target = np.stack([xs, ys], axis=-1) + flows[t]
        inside = (target[..., 0] >= 0) & (target[..., 0] <= width - 1) & (target[..., 1] >= 0) & (target[..., 1] <= height - 1)
        tx = np.clip(np.round(target[..., 0]), 0, width - 1).astype(int)
        ty = np.clip(np.round(target[..., 1]), 0, height - 1).astype(int)
        valid[t] = inside & (ids[t + 1][ty, tx] == ids[t])
    return flows, valid


def _curved_right_flow(layer: _Layer, t: int, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Right-view flow ``[N, 2]`` of a curved layer's points seen at right pixels ``(xs, ys)``:
    right (t) -> left (t) -> texture -> left (t + 1) -> right (t + 1)."""
    now, later = layer.texture_map(t), layer.texture_map(t + 1)
    left_xs = layer.left_x_of_right(t, now, xs, ys)
    texture_points = now @ np.stack([left_xs, ys, np.ones_like(xs)])
    moved = np.linalg.inv(later) @ texture_points
    right_xs = moved[0] - layer.disparity(t + 1, later, moved[0], moved[1])
    return np.stack([right_xs - xs, moved[1] - ys], axis=-1).astype(np.float32)


class _Photometric:
    """Per-view colour gain, bias and gamma, a per-frame flicker, and sensor noise."""

    def __init__(self, rng: np.random.Generator, options: SceneOptions) -> None:
        self.options = options
        if options.photometric:
            self.gain = rng.uniform(0.85, 1.15, size=(2, 3))
            self.bias = rng.uniform(-12, 12, size=(2, 3))
            self.gamma = rng.uniform(0.85, 1.15, size=2)
            self.flicker = rng.normal(0, 0.02, size=options.frames)
        else:
            self.gain, self.bias = np.ones((2, 3)), np.zeros((2, 3))
            self.gamma, self.flicker = np.ones(2), np.zeros(options.frames)

    def apply(self, image: np.ndarray, t: int, *, view: int, rng: np.random.Generator) -> np.ndarray:
        out = image
        if self.options.photometric:
            out = 255.0 * (np.clip(image, 0, 255) / 255.0) ** self.gamma[view]
            out = out * (self.gain[view] * (1 + self.flicker[t])) + self.bias[view]
        if self.options.noise > 0:
            out = out + rng.normal(0, self.options.noise, size=out.shape)
        return np.clip(np.round(out), 0, 255).astype(np.uint8)


def save_clip(clip: SyntheticClip, folder: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a clip as ``folder/left``, ``folder/right`` (PNG frames), ``folder/disparity`` (float32
    ``.npy`` per frame, the left view's) and ``folder/occluded`` (PNG, 255 where the left pixel is
    not seen in the right view), each file atomically; frames are named ``frame_000000``.

    The layout is what ``bidastereo predict`` reads and ``bidastereo evaluate --gt`` scores against
    (``--mask folder/occluded`` leaves occluded pixels out). Existing files are an error unless
    ``overwrite``; the check covers every file before any is written.
    """
    from ..errors import OutputExistsError
    from ..io import write_npy_disparity, write_rgb_png
    from ..atomic import write_bytes_atomically
    from ..io.images import encode_png

    folder = Path(folder)
    names = [f"frame_{t:06d}" for t in range(clip.left.shape[0])]
    targets = {part: [folder / part / f"{name}{suffix}" for name in names] for part, suffix in _SAVED_PARTS.items()}
    existing = [path for paths in targets.values() for path in paths if path.exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"'{existing[0]}' exists (and {len(existing) - 1} more); pass overwrite=True to replace them")
    for part in targets:
        (folder / part).mkdir(parents=True, exist_ok=True)
    for t in range(len(names)):
        write_rgb_png(targets["left"][t], clip.left[t], overwrite=overwrite)
        write_rgb_png(targets["right"][t], clip.right[t], overwrite=overwrite)
        write_npy_disparity(targets["disparity"][t], clip.disparity[t], overwrite=overwrite)
        occluded = encode_png(np.where(clip.visible[t], 0, 255).astype(np.uint8))
        write_bytes_atomically(targets["occluded"][t], occluded, overwrite=overwrite)
    return folder


_SAVED_PARTS = {"left": ".png", "right": ".png", "disparity": ".npy", "occluded": ".png"}
