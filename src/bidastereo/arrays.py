"""Checking and converting the arrays handed to the writers.

Writers accept numpy arrays or torch tensors (any device, with or without gradient); this module
turns them into numpy arrays of the expected rank and dtype, or raises a
:class:`~bidastereo.errors.ShapeError` / :class:`~bidastereo.errors.InputError` that says what
was wrong.
"""

from __future__ import annotations

import numpy as np
import torch

from .errors import InputError, ShapeError

#: An array as the writers accept it.
ArrayLike = np.ndarray | torch.Tensor


def as_numpy(array: ArrayLike, *, name: str) -> np.ndarray:
    """Return ``array`` as a numpy array (a tensor is detached and copied to the CPU)."""
    if isinstance(array, torch.Tensor):
        return array.detach().cpu().numpy()
    if isinstance(array, np.ndarray):
        return array
    raise InputError(f"{name} must be a numpy array or a torch tensor, got {type(array).__name__}")


def as_real_array(
    array: ArrayLike, *, name: str, dtype: type[np.floating] = np.float32
) -> np.ndarray:
    """Return an integer or float array (any shape) as a numpy array of ``dtype``."""
    values = as_numpy(array, name=name)
    if not (np.issubdtype(values.dtype, np.integer) or np.issubdtype(values.dtype, np.floating)):
        raise InputError(f"{name} must hold real numbers, got dtype {values.dtype}")
    return values.astype(dtype, copy=False)


def as_disparity_map(
    disparity: ArrayLike, *, name: str = "disparity", dtype: type[np.floating] = np.float32
) -> np.ndarray:
    """Return a real-valued ``[H, W]`` map as a numpy array of ``dtype``."""
    values = as_real_array(disparity, name=name, dtype=dtype)
    if values.ndim != 2:
        raise ShapeError(f"{name} must be a [H, W] map, got shape {tuple(values.shape)}")
    return values


def as_rgb_image(image: ArrayLike, *, name: str = "image") -> np.ndarray:
    """Return an RGB ``uint8`` ``[H, W, 3]`` image as a numpy array, unchanged."""
    array = as_numpy(image, name=name)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ShapeError(f"{name} must be an RGB [H, W, 3] image, got shape {tuple(array.shape)}")
    if array.dtype != np.uint8:
        raise InputError(f"{name} must be uint8, got dtype {array.dtype}")
    return array
