"""16-bit PNG disparity files in the KITTI convention: ``uint16(round(disparity * 256))``.

The format holds disparities from 0 to 65535 / 256 = 255.99609375 pixels in steps of 1/256 (a
rounding error of at most 1/512 px). Values outside that range are refused rather than wrapped
around; ``clip=True`` clamps the large ones explicitly. KITTI reads the value 0 as "no ground
truth", so a disparity of exactly 0 (or below 1/512) means invalid to KITTI tools.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..arrays import ArrayLike, as_disparity_map
from ..atomic import AtomicFile, PathLike
from ..errors import InputError, ReadError
from .images import decode_image_file, encode_png

#: The scale between disparity in pixels and the stored integer.
PNG16_SCALE = 256.0

#: The largest disparity a 16-bit PNG holds.
PNG16_MAX_DISPARITY = 65535 / PNG16_SCALE


def write_png16_disparity(
    path: PathLike, disparity: ArrayLike, *, clip: bool = False, overwrite: bool = False
) -> Path:
    """Write a ``[H, W]`` disparity map as a 16-bit PNG, ``round(disparity * 256)``.

    NaN and negative values raise :class:`~bidastereo.errors.InputError`; so do values above
    :data:`PNG16_MAX_DISPARITY` unless ``clip=True``, which stores them as the maximum. Nothing
    is written when the call raises.
    """
    values = as_disparity_map(disparity, dtype=np.float64)
    if np.isnan(values).any():
        raise InputError(f"cannot write '{path}': the disparity holds NaN values")
    if values.size and values.min() < 0:
        raise InputError(
            f"cannot write '{path}': the disparity has negative values (minimum {values.min()}); "
            "a 16-bit PNG holds 0 to 255.99609375"
        )
    if values.size and values.max() > PNG16_MAX_DISPARITY:
        if not clip:
            raise InputError(
                f"cannot write '{path}': the disparity reaches {values.max()}, above "
                f"{PNG16_MAX_DISPARITY}, the largest value a 16-bit PNG holds at x256; pass "
                "clip=True to store larger values as that maximum"
            )
        values = np.minimum(values, PNG16_MAX_DISPARITY)
    encoded = np.round(values * PNG16_SCALE).astype(np.uint16)
    with AtomicFile(path, overwrite=overwrite) as output:
        output.temporary_path.write_bytes(encode_png(encoded))
    return output.path


def read_png16_disparity(path: PathLike) -> np.ndarray:
    """Read a KITTI-convention 16-bit PNG as float32 ``[H, W]`` disparity (stored value / 256)."""
    image = decode_image_file(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint16 or image.ndim != 2:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise ReadError(
            f"'{path}' is not a 16-bit single-channel PNG disparity: it holds {channels} "
            f"channel(s) of {image.dtype}"
        )
    return image.astype(np.float32) / np.float32(PNG16_SCALE)
