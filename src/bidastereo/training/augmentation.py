"""Training augmentations of stereo clips: what real cameras do to the two views differently.

Each augmentation changes the pixels of one or both views but never the left view's geometry,
so the ground-truth disparity of the left view stays exact:

- **scale and crop** (:func:`crop_clip`): a scene rendered larger than the training crop, then
  cropped, so that objects and texture come at several sizes per disparity;
- **asymmetric blur, noise and JPEG compression**: per view, fixed for the clip (two cameras
  with their own optics, sensor and encoder);
- **vertical misalignment**: the right view shifted by up to ``max_vertical`` pixels
  (imperfect rectification); the left view, and so the label, does not move;
- **eraser**: rectangles of the right view replaced by its mean colour (RAFT-Stereo's
  occlusion augmentation): the network must fill in from context, not match everything.

An augmentation is a pure function of its options and the random generator it is given, so a
training step stays reproducible from its seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class AugmentOptions:
    """How strongly to augment; the defaults do nothing (``AugmentOptions()`` is the identity)."""

    render_scale: tuple[float, float] = (1.0, 1.0)  # scene rendered at crop size x U(low, high), then cropped
    blur: float = 0.0  # probability per view of a Gaussian blur, sigma U(0.3, max_blur)
    max_blur: float = 1.2
    noise: float = 0.0  # probability per view of extra sensor noise, std U(1, max_noise) grey levels
    max_noise: float = 6.0
    jpeg: float = 0.0  # probability per view of JPEG compression at quality U(30, 95)
    max_vertical: float = 0.0  # largest |vertical shift| of the right view, pixels
    eraser: float = 0.0  # probability per right frame of 1 or 2 erased rectangles
    # What real cameras add (issue 33): each a probability per view and clip, except exposure.
    defocus: float = 0.0  # a disc (out-of-focus) blur of radius U(1, 3) px
    motion_blur: float = 0.0  # per clip: a line blur of U(2, 7) px at a random angle, drawn per frame, both views (the rig shakes)
    vignetting: float = 0.0  # brightness falling off to U(50, 85)% at the farthest corner, off-centre
    exposure: float = 0.0  # std of the per-frame log exposure change (at most 0.5), shared by both views (auto exposure)

    def __post_init__(self) -> None:
        low, high = self.render_scale
        if not 1.0 <= low <= high:
            raise InputError(f"render_scale must be (low, high) with 1 <= low <= high, got {self.render_scale}")
        for name in ("blur", "noise", "jpeg", "eraser", "defocus", "motion_blur", "vignetting"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"augmentation {name} must be a probability in [0, 1], got {getattr(self, name)}")
        for name in ("max_blur", "max_noise", "max_vertical"):
            if not 0 <= getattr(self, name) <= 8:
                raise InputError(f"augmentation {name} must be in [0, 8], got {getattr(self, name)}")
        if not 0 <= self.exposure <= 0.5:
            raise InputError(f"augmentation exposure must be in [0, 0.5] (a log-exposure std per frame), got {self.exposure}")

    @property
    def changes_pixels(self) -> bool:
        return bool(self.blur or self.noise or self.jpeg or self.max_vertical or self.eraser or self.camera_effects)

    @property
    def camera_effects(self) -> bool:
        return bool(self.defocus or self.motion_blur or self.vignetting or self.exposure)


def render_size(options: AugmentOptions, height: int, width: int, rng: np.random.Generator) -> tuple[int, int]:
    """The size to render a scene at before cropping ``height x width`` out of it."""
    low, high = options.render_scale
    if high == 1.0:
        return height, width
    scale = rng.uniform(low, high)
    return int(round(height * scale)), int(round(width * scale))


def crop_clip(
    left: np.ndarray, right: np.ndarray, disparity: np.ndarray, height: int, width: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same random ``height x width`` window of every frame (both views, the disparity)."""
    y = int(rng.integers(0, left.shape[1] - height + 1))
    x = int(rng.integers(0, left.shape[2] - width + 1))
    window = (slice(None), slice(y, y + height), slice(x, x + width))
    return left[window], right[window], disparity[window]


def augment_views(
    left: np.ndarray, right: np.ndarray, options: AugmentOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Augmented copies of RGB uint8 clips ``[T, H, W, 3]``; the left view's geometry is kept."""
    if not options.changes_pixels:
        return left, right
    views = [left.copy(), right.copy()]
    if options.camera_effects:  # before the sensor and encoder below: optics and exposure come first
        _camera_effects(views, options, rng)
    for view in range(2):
        sigma = rng.uniform(0.3, options.max_blur) if rng.random() < options.blur else 0.0
        noise = rng.uniform(1.0, options.max_noise) if rng.random() < options.noise else 0.0
        quality = int(rng.integers(30, 96)) if rng.random() < options.jpeg else 0
        for t in range(views[view].shape[0]):
            views[view][t] = _camera(views[view][t], sigma, noise, quality, rng)
    if options.max_vertical:
        shift = rng.uniform(-options.max_vertical, options.max_vertical)
        for t in range(views[1].shape[0]):
            views[1][t] = cv2.warpAffine(
                views[1][t], np.float32([[1, 0, 0], [0, 1, shift]]), views[1].shape[2:0:-1],
                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
            )
    if options.eraser:
        for t in range(views[1].shape[0]):
            if rng.random() < options.eraser:
                _erase(views[1][t], rng)
    return views[0], views[1]


def _camera(image: np.ndarray, sigma: float, noise: float, quality: int, rng: np.random.Generator) -> np.ndarray:
    """One view's optics (blur), sensor (noise) and encoder (JPEG) applied to one frame."""
    out = image
    if sigma:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    if noise:
        out = np.clip(np.round(out + rng.normal(0, noise, out.shape)), 0, 255).astype(np.uint8)
    if quality:
        ok, encoded = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)
    return out


def _camera_effects(views: list[np.ndarray], options: AugmentOptions, rng: np.random.Generator) -> None:
    """Exposure changes over time, vignetting, defocus and motion blur of both views, in place.

    Exposure and motion blur are the rig's (shared by both views: auto exposure, a shaking rig);
    vignetting and defocus are each lens's own. Every kernel is centred, so nothing moves.
    """
    frames, height, width = views[0].shape[:3]
    exposure = np.exp(np.cumsum(rng.normal(0, options.exposure, frames))) if options.exposure else np.ones(frames)
    shakes = None
    if rng.random() < options.motion_blur:
        shakes = [_line_kernel(float(rng.uniform(2, 7)), float(rng.uniform(0, math.pi))) for _ in range(frames)]
    for view in views:
        gain = np.ones((height, width, 1), np.float32)
        if rng.random() < options.vignetting:
            ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
            cy, cx = height * rng.uniform(0.35, 0.65), width * rng.uniform(0.35, 0.65)
            radius = np.hypot(ys - cy, xs - cx)
            radius /= radius.max()  # 1 at the farthest corner
            gain *= (1 - (1 - rng.uniform(0.5, 0.85)) * radius**2)[..., None]
        disc = _disc_kernel(float(rng.uniform(1, 3))) if rng.random() < options.defocus else None
        for t in range(frames):
            image = view[t].astype(np.float32)
            for kernel in (disc, None if shakes is None else shakes[t]):
                if kernel is not None:
                    image = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)
            view[t] = np.clip(np.round(image * gain * exposure[t]), 0, 255).astype(np.uint8)


def _disc_kernel(radius: float) -> np.ndarray:
    """A normalised disc (an out-of-focus point) of ``radius`` pixels, antialiased."""
    size = 2 * math.ceil(radius) + 1
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32) - size // 2
    kernel = np.clip(radius + 0.5 - np.hypot(xs, ys), 0, 1)
    return (kernel / kernel.sum()).astype(np.float32)


def _line_kernel(length: float, angle: float) -> np.ndarray:
    """A normalised line of ``length`` pixels through the centre at ``angle`` (motion blur):
    points spaced a quarter pixel apart, symmetric about the centre, splatted bilinearly, so its
    centre of mass is the centre pixel's (the blur moves nothing)."""
    size = 2 * math.ceil(length / 2) + 1
    centre = size // 2
    steps = np.linspace(-length / 2, length / 2, 4 * math.ceil(length) + 1)
    xs, ys = centre + steps * math.cos(angle), centre + steps * math.sin(angle)
    kernel = np.zeros((size + 1, size + 1), np.float64)
    x0, y0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - x0, ys - y0
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(kernel, (y0 + dy, x0 + dx), weight)
    kernel = kernel[:size, :size]
    return (kernel / kernel.sum()).astype(np.float32)


def _erase(image: np.ndarray, rng: np.random.Generator) -> None:
    """Replace 1 or 2 rectangles (5% to 40% of each side) by the frame's mean colour, in place."""
    height, width = image.shape[:2]
    mean = image.reshape(-1, 3).mean(axis=0)
    for _ in range(int(rng.integers(1, 3))):
        h = int(rng.uniform(0.05, 0.4) * height)
        w = int(rng.uniform(0.05, 0.4) * width)
        y, x = int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))
        image[y : y + h, x : x + w] = mean.astype(np.uint8)
