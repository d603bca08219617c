"""Checking and normalising the frames users pass in, before any work is done.

Accepted: a whole video as a tensor or numpy array ``[T, 3, H, W]`` or ``[T, H, W, 3]``, or
any iterable of frames ``[3, H, W]`` / ``[H, W, 3]``; uint8 or floating point, RGB values in
``[0, 255]``. Everything comes out as float32 ``[3, H, W]`` CPU tensors, checked one by one.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError, ShapeError
from ..typing import Frame, FramePairs, Image, Video


_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_NUMPY_FLOATS = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


def _as_tensor(x: object, what: str) -> Tensor:
    if isinstance(x, np.ndarray):
        if x.dtype != np.uint8 and not np.issubdtype(x.dtype, np.floating):
            raise InputError(f"{what} has dtype {x.dtype}; expected uint8 or floating point RGB in [0, 255]")
        if x.dtype != np.uint8 and (x.dtype not in _NUMPY_FLOATS or not x.dtype.isnative):
            x = x.astype(np.float32)  # torch takes neither big-endian nor long double arrays
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, Tensor):
        return x.detach()
    raise InputError(f"{what} is a {type(x).__name__}; expected a torch.Tensor or numpy.ndarray")


def _channels_first(x: Tensor, what: str, prefer_last: bool) -> Tensor:
    """``[..., 3, H, W]`` or ``[..., H, W, 3]`` -> ``[..., 3, H, W]``."""
    first, last = x.shape[-3] == 3, x.shape[-1] == 3
    if first and last:
        first = not prefer_last
    if first:
        return x
    if last:
        return x.movedim(-1, -3)
    layout = "[T, 3, H, W] or [T, H, W, 3]" if x.dim() == 4 else "[3, H, W] or [H, W, 3]"
    raise ShapeError(f"{what} has shape {tuple(x.shape)}; expected {layout} with 3 RGB channels")


def _check_values(x: Tensor, what: str) -> None:
    """Dtype and value checks, on the tensor as given (no float32 copy of a whole video)."""
    if x.dtype != torch.uint8 and x.dtype not in _FLOAT_DTYPES:
        raise InputError(f"{what} has dtype {x.dtype}; expected uint8 or floating point RGB in [0, 255]")
    if x.dtype != torch.uint8:
        if not bool(torch.isfinite(x).all()):
            raise InputError(f"{what} contains NaN or infinite values")
        low, high = float(x.min()), float(x.max())
        if low < 0 or high > 255:
            raise InputError(
                f"{what} has values in [{low:g}, {high:g}]; expected RGB in [0, 255] "
                "(multiply frames in [0, 1] by 255)"
            )


def _as_float32(frame: Tensor) -> Image:
    return frame.to("cpu", torch.float32)


def video_frames(video: Video, side: str) -> Iterator[Image]:
    """Yield the frames of one view as checked float32 ``[3, H, W]`` tensors.

    A whole tensor or array is checked at once (so errors come before any work); the frames
    of an iterable are checked as they arrive. ``side`` ("left" or "right") names the view in
    error messages. Sizes must stay constant.
    """
    if isinstance(video, (Tensor, np.ndarray)):
        tensor = _as_tensor(video, f"{side} video")
        if tensor.dim() != 4:
            raise ShapeError(
                f"{side} video has shape {tuple(tensor.shape)}; expected [T, 3, H, W] or [T, H, W, 3] "
                "(pass a single frame as a batch of one)"
            )
        if tensor.shape[0] == 0:
            raise InputError(f"{side} video has no frames")
        tensor = _channels_first(tensor, f"{side} video", prefer_last=isinstance(video, np.ndarray))
        _check_size(tensor.shape[-2:], f"{side} video")
        _check_values(tensor, f"{side} video")
        for frame in tensor.unbind(0):  # converted one frame at a time
            yield _as_float32(frame)
        return
    if isinstance(video, (str, bytes)) or not isinstance(video, Iterable):
        raise InputError(
            f"{side} video is a {type(video).__name__}; expected a tensor, a numpy array or an iterable of frames "
            "(use bidastereo.io to read files)"
        )
    size = None
    for index, frame in enumerate(video):
        tensor = checked_frame(frame, f"{side} frame {index}")
        if size is None:
            size = tensor.shape[-2:]
        elif tensor.shape[-2:] != size:
            raise ShapeError(f"{side} frame {index} is {tuple(tensor.shape[-2:])} (H, W) but earlier frames are {tuple(size)}")
        yield tensor


def checked_frame(frame: Frame, what: str) -> Image:
    """One frame ``[3, H, W]`` or ``[H, W, 3]`` -> checked float32 ``[3, H, W]``."""
    tensor = _as_tensor(frame, what)
    if tensor.dim() != 3:
        raise ShapeError(f"{what} has shape {tuple(tensor.shape)}; expected [3, H, W] or [H, W, 3]")
    tensor = _channels_first(tensor, what, prefer_last=isinstance(frame, np.ndarray))
    _check_size(tensor.shape[-2:], what)
    _check_values(tensor, what)
    return _as_float32(tensor)


def _check_size(size: torch.Size, what: str) -> None:
    if size[0] < 1 or size[1] < 1:
        raise ShapeError(f"{what} has empty frames of size {tuple(size)} (H, W)")


def stereo_pairs(left: Video | FramePairs, right: Video | None) -> Iterator[tuple[Image, Image]]:
    """Yield ``(left, right)`` frame pairs, checking that both views agree in size and length.

    With ``right=None``, ``left`` is an iterable of ``(left, right)`` frame pairs (for example a
    reader from :mod:`bidastereo.io`).
    """
    if right is None:
        yield from _checked_pairs(left)
        return
    left_frames, right_frames = video_frames(left, "left"), video_frames(right, "right")
    _check_lengths(left, right)
    count = 0
    while True:
        left_frame = next(left_frames, None)
        right_frame = next(right_frames, None)
        if left_frame is None or right_frame is None:
            if left_frame is not None or right_frame is not None:
                ended, other = ("left", "right") if left_frame is None else ("right", "left")
                raise InputError(f"{ended} video ended after {count} frames but {other} has more")
            if count == 0:
                raise InputError("the videos have no frames")
            return
        _check_pair(left_frame, right_frame, count)
        yield left_frame, right_frame
        count += 1


def _checked_pairs(pairs: Video | FramePairs) -> Iterator[tuple[Image, Image]]:
    if isinstance(pairs, (Tensor, np.ndarray, str, bytes)) or not isinstance(pairs, Iterable):
        raise InputError(
            f"with right=None, left must be an iterable of (left, right) frame pairs, got {type(pairs).__name__}"
        )
    size = None
    for index, pair in enumerate(pairs):
        if not (isinstance(pair, tuple | list) and len(pair) == 2):
            raise InputError(f"item {index} of the frame pairs is a {type(pair).__name__}, not a (left, right) pair")
        left, right = checked_frame(pair[0], f"left frame {index}"), checked_frame(pair[1], f"right frame {index}")
        _check_pair(left, right, index)
        if size is None:
            size = left.shape
        elif left.shape != size:
            raise ShapeError(f"frame {index} is {tuple(left.shape[-2:])} (H, W) but earlier frames are {tuple(size[-2:])}")
        yield left, right
    if size is None:
        raise InputError("the videos have no frames")


def _check_pair(left: Tensor, right: Tensor, index: int) -> None:
    if left.shape != right.shape:
        raise ShapeError(
            f"frame {index}: left is {tuple(left.shape[-2:])} but right is {tuple(right.shape[-2:])} (H, W)"
        )


def _check_lengths(left: Video, right: Video) -> None:
    """Compare lengths up front when both are known (arrays, lists), so no work is wasted."""
    if isinstance(left, (str, bytes)) or isinstance(right, (str, bytes)):
        return  # not a video at all: video_frames says so
    try:
        left_length, right_length = len(left), len(right)  # type: ignore[arg-type]
    except TypeError:
        return
    if left_length != right_length:
        raise InputError(f"left has {left_length} frames, right has {right_length}")


def known_length(video: Video | FramePairs) -> int | None:
    """The number of frames when the container knows it (``len``, or a reader's ``frame_count``)."""
    try:
        return len(video)  # type: ignore[arg-type]
    except TypeError:
        count = getattr(video, "frame_count", None)
        return count if isinstance(count, int) else None
