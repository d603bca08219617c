"""Colourised disparity for viewing, on a fixed scale so that colours mean the same in every frame.

Normalising each frame by its own minimum and maximum makes a video flicker even when the
disparity is temporally consistent, which is the very thing BiDAStereo improves. So the scale
here is always explicit: :func:`colorize_disparity` takes it as arguments, and
:class:`DisparityColorizer` either takes it or fixes it once, from the first frames it sees,
and keeps it for the rest of the video.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..arrays import ArrayLike, as_disparity_map, as_real_array
from ..errors import InputError, ShapeError
from .images import bgr_to_rgb


def _check_scale(min_disparity: float, max_disparity: float) -> None:
    """Raise :class:`~bidastereo.errors.InputError` unless ``min < max``, both finite."""
    if not (np.isfinite(min_disparity) and np.isfinite(max_disparity)):
        raise InputError(
            f"the colour scale must be finite, got {min_disparity!r} to {max_disparity!r}"
        )
    if max_disparity <= min_disparity:
        raise InputError(
            f"max_disparity ({max_disparity}) must be greater than min_disparity ({min_disparity})"
        )


def colorize_disparity(
    disparity: ArrayLike,
    max_disparity: float,
    min_disparity: float = 0.0,
    colormap: int = cv2.COLORMAP_INFERNO,
) -> np.ndarray:
    """Map a ``[H, W]`` disparity to an RGB ``uint8`` ``[H, W, 3]`` image on a fixed scale.

    ``min_disparity`` gets the first colour of the OpenCV ``colormap`` and ``max_disparity`` the
    last; values outside are clamped, and NaN or infinite values get the first colour.
    """
    _check_scale(min_disparity, max_disparity)
    values = as_disparity_map(disparity)
    normalised = (values - np.float32(min_disparity)) / np.float32(max_disparity - min_disparity)
    normalised = np.nan_to_num(normalised, nan=0.0, posinf=0.0, neginf=0.0)
    levels = np.round(np.clip(normalised, 0.0, 1.0) * 255.0).astype(np.uint8)
    return bgr_to_rgb(cv2.applyColorMap(levels, colormap))


class DisparityColorizer:
    """Colourises the frames of a video on one scale, given or fixed from the first frames.

    With ``max_disparity=None``, the first call fixes it to the ``percentile`` (default 99, which
    ignores a few outliers) of the finite disparities of the frames passed to that call; pass a
    window of the first frames for a more representative scale. The scale then stays.
    """

    def __init__(
        self,
        max_disparity: float | None = None,
        min_disparity: float = 0.0,
        *,
        percentile: float = 99.0,
        colormap: int = cv2.COLORMAP_INFERNO,
    ) -> None:
        if not 0.0 < percentile <= 100.0:
            raise InputError(f"percentile must be in (0, 100], got {percentile!r}")
        if max_disparity is not None:
            _check_scale(min_disparity, max_disparity)
        self.max_disparity = max_disparity
        self.min_disparity = min_disparity
        self.percentile = percentile
        self.colormap = colormap

    def fix_scale(self, disparities: ArrayLike) -> float:
        """Fix ``max_disparity`` from ``[H, W]`` or ``[T, H, W]`` maps unless it is set; return it.

        Where the percentile is not above ``min_disparity`` (no finite value, or a flat map),
        the scale becomes ``min_disparity + 1``.
        """
        if self.max_disparity is None:
            values = as_real_array(disparities, name="disparities")
            finite = values[np.isfinite(values)]
            maximum = float(np.percentile(finite, self.percentile)) if finite.size else 0.0
            self.max_disparity = maximum if maximum > self.min_disparity else self.min_disparity + 1
        return self.max_disparity

    def __call__(self, disparities: ArrayLike) -> np.ndarray:
        """Colourise ``[H, W]`` (-> ``[H, W, 3]``) or ``[T, H, W]`` (-> ``[T, H, W, 3]``) maps."""
        values = as_real_array(disparities, name="disparities")
        if values.ndim not in (2, 3):
            raise ShapeError(f"disparities must be [H, W] or [T, H, W], got shape {values.shape}")
        maximum = self.fix_scale(values)
        if values.ndim == 2:
            return colorize_disparity(values, maximum, self.min_disparity, self.colormap)
        images = np.zeros((*values.shape, 3), dtype=np.uint8)
        for index, frame in enumerate(values):
            images[index] = colorize_disparity(frame, maximum, self.min_disparity, self.colormap)
        return images
