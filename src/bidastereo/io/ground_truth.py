"""Ground-truth disparity and masks of stereo benchmarks, and one entry point for every format.

MPI Sintel stereo stores disparity in 8-bit RGB PNGs, split over the channels as
``disparity = 4 * R + G / 2**6 + B / 2**14`` (``B`` is 0 in the 16-bit release), which covers
0 to 1024 px in steps of 1/16384; OpenCV decodes as BGR, so channels are swapped to RGB first.
Its occlusion and out-of-frame masks are single-channel PNGs, non-zero where the pixel is not
visible in the right view.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from ..atomic import PathLike
from ..errors import InputError, ReadError
from .images import bgr_to_rgb, decode_image_file
from .npy import read_npy_disparity
from .pfm import read_pfm
from .png16 import read_png16_disparity

#: The names :func:`read_disparity` accepts as ``format``.
DisparityFormat = Literal["sintel", "png16", "npy", "pfm"]


def read_sintel_disparity(path: PathLike) -> np.ndarray:
    """Read a Sintel stereo disparity PNG as float32 ``[H, W]`` pixels (exact: 24-bit values)."""
    image = decode_image_file(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ReadError(
            f"'{path}' is not a Sintel disparity PNG: expected 8-bit RGB, got {image.dtype} "
            f"of shape {image.shape}"
        )
    rgb = bgr_to_rgb(np.ascontiguousarray(image[:, :, :3]))  # an alpha channel is ignored
    red, green, blue = np.moveaxis(rgb.astype(np.float32), 2, 0)
    return red * 4 + green / 2**6 + blue / 2**14


def read_sintel_occlusion(path: PathLike) -> np.ndarray:
    """Read a Sintel occlusion (or out-of-frame) mask as bool ``[H, W]``, True where occluded."""
    image = decode_image_file(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        image = image[:, :, :3].max(axis=2)  # colour-saved masks count; alpha does not
    return image > 0


def _read_pfm_disparity(path: PathLike) -> np.ndarray:
    """Read a single-channel PFM as ``[H, W]`` disparity."""
    values = read_pfm(path)
    if values.ndim != 2:
        raise ReadError(f"'{path}' is a 3-channel PFM, not a [H, W] disparity map")
    return values


_READERS = {
    "sintel": read_sintel_disparity,
    "png16": read_png16_disparity,
    "npy": read_npy_disparity,
    "pfm": _read_pfm_disparity,
}


def read_disparity(path: PathLike, format: DisparityFormat) -> np.ndarray:
    """Read a float32 ``[H, W]`` disparity map stored in ``format``.

    ``"sintel"``: Sintel RGB-encoded PNG; ``"png16"``: KITTI 16-bit PNG (value / 256, 0 means
    invalid); ``"npy"``: float ``.npy``; ``"pfm"``: single-channel PFM.
    """
    reader = _READERS.get(format)
    if reader is None:
        raise InputError(
            f"unknown disparity format {format!r}; choose one of " + ", ".join(map(repr, _READERS))
        )
    if not Path(path).exists():
        raise ReadError(f"disparity file '{path}' does not exist")
    return reader(path)
