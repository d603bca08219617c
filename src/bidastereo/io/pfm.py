"""Portable Float Map (PFM) files: float32 maps used by Scene Flow, Middlebury and others.

Layout: a text header ``Pf`` (one channel) or ``PF`` (three), then ``width height``, then a
scale whose sign gives the byte order (negative: little-endian), each followed by one
whitespace character; then the float32 samples with rows stored **bottom to top**. The writer
uses little-endian with scale ``-1``; the reader accepts either byte order and returns rows top
to bottom, exactly as written.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..arrays import ArrayLike, as_real_array
from ..atomic import AtomicFile, PathLike
from ..errors import ReadError, ShapeError

_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?[0-9.]+(?:[eE][-+]?\d+)?)\s")


def write_pfm(path: PathLike, array: ArrayLike, *, overwrite: bool = False) -> Path:
    """Write a ``[H, W]`` or ``[H, W, 3]`` map as a little-endian PFM (values become float32)."""
    values = as_real_array(array, name="array")
    if not (values.ndim == 2 or (values.ndim == 3 and values.shape[2] == 3)):
        raise ShapeError(f"a PFM holds [H, W] or [H, W, 3] maps, got shape {values.shape}")
    kind = b"Pf" if values.ndim == 2 else b"PF"
    height, width = values.shape[:2]
    header = kind + f"\n{width} {height}\n-1.0\n".encode("ascii")
    samples = np.flipud(values).astype("<f4", copy=False)
    with AtomicFile(path, overwrite=overwrite) as output:
        output.temporary_path.write_bytes(header + samples.tobytes())
    return output.path


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file as float32 ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``), top row first."""
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"PFM file '{path}' does not exist")
    content = path.read_bytes()
    match = _HEADER.match(content)
    if match is None:
        raise ReadError(f"'{path}' is not a PFM file (no 'Pf'/'PF' header)")
    kind, width_text, height_text, scale_text = match.groups()
    width, height, scale = int(width_text), int(height_text), float(scale_text)
    if scale == 0:
        raise ReadError(f"PFM file '{path}' has scale 0, which gives no byte order")
    channels = 1 if kind == b"Pf" else 3
    expected = width * height * channels * 4
    data = content[match.end() :]
    if len(data) != expected:
        raise ReadError(
            f"PFM file '{path}' is {width}x{height} with {channels} channel(s), which takes "
            f"{expected} bytes of samples, but it holds {len(data)}"
        )
    samples = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4")
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.flipud(samples.reshape(shape)).astype(np.float32)
