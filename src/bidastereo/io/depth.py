"""Depth from disparity for a rectified stereo pair: ``depth = focal_px * baseline / disparity``.

Depth comes out in the unit of ``baseline`` (metres in, metres out). Where the disparity is zero,
negative or not finite, there is no valid depth and the result is **0**, not ``inf``: 0 is the
"no measurement" value of depth maps (KITTI, 16-bit depth PNGs), keeps sums and means finite,
and the valid mask is simply ``depth > 0``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..arrays import ArrayLike, as_real_array
from ..errors import InputError


def _check_positive(value: float, name: str) -> None:
    """Raise :class:`~bidastereo.errors.InputError` unless ``value`` is a finite number > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
        raise InputError(f"{name} must be a positive number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a positive finite number, got {value!r}")


def disparity_to_depth(disparity: ArrayLike, focal_px: float, baseline: float) -> ArrayLike:
    """Convert disparity (pixels) to depth (unit of ``baseline``); 0 where disparity <= 0.

    ``focal_px`` is the rectified focal length in pixels, at the resolution of ``disparity``.
    Accepts a numpy array or a torch tensor of any shape and returns the same kind, with the
    float dtype of the input (integer input gives float32) and on the same device.
    """
    _check_positive(focal_px, "focal_px")
    _check_positive(baseline, "baseline")
    numerator = float(focal_px) * float(baseline)
    if isinstance(disparity, torch.Tensor):
        values = disparity if disparity.is_floating_point() else disparity.float()
        valid = torch.isfinite(values) & (values > 0)
        safe = torch.where(valid, values, torch.ones_like(values))
        return torch.where(valid, numerator / safe, torch.zeros_like(values))
    if isinstance(disparity, np.ndarray) and np.issubdtype(disparity.dtype, np.floating):
        values = disparity
    else:
        values = as_real_array(disparity, name="disparity")
    valid = np.isfinite(values) & (values > 0)
    safe = np.where(valid, values, 1).astype(values.dtype, copy=False)
    return np.where(valid, numerator / safe, 0).astype(values.dtype, copy=False)
