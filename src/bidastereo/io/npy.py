"""Disparity maps as float32 ``.npy`` files, one per frame: exact, and read by numpy alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..arrays import ArrayLike, as_disparity_map
from ..atomic import AtomicFile, PathLike
from ..errors import ReadError


def write_npy_disparity(path: PathLike, disparity: ArrayLike, *, overwrite: bool = False) -> Path:
    """Write a ``[H, W]`` disparity map as a float32 ``.npy`` file (other dtypes are converted)."""
    values = as_disparity_map(disparity)
    with AtomicFile(path, overwrite=overwrite) as output:
        with open(output.temporary_path, "wb") as file:
            np.save(file, values, allow_pickle=False)
    return output.path


def read_npy_disparity(path: PathLike) -> np.ndarray:
    """Read a ``[H, W]`` disparity ``.npy`` file as float32, exactly as written."""
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"disparity file '{path}' does not exist")
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise ReadError(f"cannot decode '{path}' as a .npy array: {error}") from error
    if values.ndim != 2 or not np.issubdtype(values.dtype, np.floating):
        raise ReadError(
            f"'{path}' holds a {values.dtype} array of shape {values.shape}, not a [H, W] "
            "float disparity map"
        )
    return values.astype(np.float32, copy=False)
