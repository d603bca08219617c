"""Stereo pairs from two cameras (or one side-by-side camera) as they come, each source read on a
thread of its own (docs/streaming.md).

:class:`LiveStereo` reads each source (a ``cv2.VideoCapture`` device index, stream URL or video
file) as fast as the source delivers frames; a video file is read at its frame rate, as a camera
would deliver it. When the consumer is slower than the source, frames wait: by default only the
newest waits and the older ones are dropped and counted, with ``drop=False`` every frame waits in
a queue. :mod:`bidastereo.apps.live` predicts these pairs as they come.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, ReadError, ShapeError
from .images import bgr_to_rgb

__all__ = ["CapturedPair", "LiveStereo", "camera_source"]

#: The frame rate assumed for a video file whose header gives none.
FALLBACK_FPS = 30.0


def camera_source(text: str) -> int | str:
    """``"0"`` -> device 0; anything else is a video file or a stream URL, as ``cv2.VideoCapture`` takes it."""
    return int(text) if re.fullmatch(r"\d+", text.strip()) else text


@dataclass(frozen=True)
class CapturedPair:
    """A stereo pair as read: RGB ``uint8`` ``[H, W, 3]`` views, the left source's frame number
    (from 0, dropped frames counted) and when it was read (``time.perf_counter()``)."""

    number: int
    captured: float
    left: np.ndarray
    right: np.ndarray


class _Capture:
    """One source read on a background thread; :meth:`take` waits for the next frame to use."""

    def __init__(self, source: int | str, what: str, drop: bool) -> None:
        self.what, self.drop = what, drop
        self.capture = cv2.VideoCapture(source)
        if not self.capture.isOpened():
            raise ReadError(f"cannot open {what} {source!r} (a camera index, a video file or a stream URL)")
        fps = self.capture.get(cv2.CAP_PROP_FPS)
        self.paced = isinstance(source, str) and Path(source).is_file()  # a device or a stream paces itself
        self.fps = fps if math.isfinite(fps) and fps > 0 else FALLBACK_FPS
        self.read = self.dropped = 0
        self._waiting: deque[tuple[int, float, np.ndarray]] = deque()
        self._ended = False
        self._stopping = threading.Event()
        self._changed = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=f"bidastereo {what}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        started = time.perf_counter()
        try:
            while not self._stopping.is_set():
                if self.paced:
                    self._stopping.wait(max(0.0, started + self.read / self.fps - time.perf_counter()))
                ok, frame = self.capture.read()
                if not ok:
                    break
                item = (self.read, time.perf_counter(), bgr_to_rgb(frame))
                with self._changed:
                    if self.drop and self._waiting:
                        self._waiting.clear()  # the model has not taken it: the newest frame wins
                        self.dropped += 1
                    self._waiting.append(item)
                    self.read += 1
                    self._changed.notify_all()
        finally:
            self.capture.release()
            with self._changed:
                self._ended = True
                self._changed.notify_all()

    def take(self) -> tuple[int, float, np.ndarray] | None:
        """The oldest frame waiting (with dropping: the newest read), or ``None`` once the source ended."""
        with self._changed:
            self._changed.wait_for(lambda: self._waiting or self._ended)
            return self._waiting.popleft() if self._waiting else None

    def stop(self) -> None:
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()
        elif self.capture.isOpened():
            self.capture.release()


class LiveStereo:
    """Stereo pairs from two sources, or one side-by-side source (``right=None``), as they are read.

    Sources are opened here (an error names one that cannot be) and read once iteration starts;
    iterating ends when a source ends, or after :meth:`close`. With two sources each pair is the
    left's next frame with the right's frame waiting then (cameras without a shared trigger are
    paired by time, not by exposure). ``captured`` and ``dropped`` count the left source's frames.
    """

    def __init__(self, left: int | str, right: int | str | None = None, *, drop: bool = True) -> None:
        self.drop = drop
        self._left = _Capture(left, "left camera" if right is not None else "side-by-side camera", drop)
        try:
            self._right = _Capture(right, "right camera", drop) if right is not None else None
        except ReadError:
            self._left.capture.release()
            raise
        self._started = False

    @property
    def captured(self) -> int:
        return self._left.read

    @property
    def dropped(self) -> int:
        return self._left.dropped

    def __iter__(self) -> Iterator[CapturedPair]:
        if self._started:
            raise InputError("a live source is read once; open another LiveStereo")
        self._started = True
        for capture in (self._left, self._right):
            if capture is not None:
                capture.start()
        try:
            while (taken := self._left.take()) is not None:
                number, captured, left = taken
                if self._right is None:
                    left, right = _split_side_by_side(left, self._left.what)
                else:
                    other = self._right.take()
                    if other is None:
                        return
                    right = other[2]
                    if right.shape != left.shape:
                        raise ShapeError(
                            f"the right camera's frames are {right.shape[:2]} (H, W) but the left's {left.shape[:2]}"
                        )
                yield CapturedPair(number, captured, left, right)
        finally:
            self.close()

    def close(self) -> None:
        """Stop reading and release the sources."""
        for capture in (self._left, self._right):
            if capture is not None:
                capture.stop()


def _split_side_by_side(frame: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    if frame.shape[1] % 2:
        raise ShapeError(f"the {what}'s frames have an odd width ({frame.shape[1]}); they cannot be cut into halves")
    half = frame.shape[1] // 2
    return np.ascontiguousarray(frame[:, :half]), np.ascontiguousarray(frame[:, half:])
