"""Live stereo input from cameras, predicted as it comes: ``bidastereo predict --left-camera 0
--right-camera 1`` (or ``--sbs-camera 0``) with the ``"online"`` schedule (docs/streaming.md).

:class:`LiveStereo` reads each source (a ``cv2.VideoCapture`` device index, stream URL or video
file) on a thread of its own, as fast as the source delivers frames; a video file is read at its
frame rate, as a camera would deliver it. When the model is slower than the source, frames wait:
by default only the newest waits and the older ones are dropped and counted (the output keeps up
with the scene), with ``drop=False`` every frame waits in a queue (the output falls behind).
:func:`run_live` pushes the pairs into :meth:`~bidastereo.StereoVideoModel.online` and writes
each frame's files as its disparity comes back, named by the source's frame number (so dropped
frames leave gaps), and measures each frame's latency, from its capture to its disparity.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from .._version import __version__
from ..errors import InputError, ReadError, ShapeError
from ..io.images import FrameSize, bgr_to_rgb, check_frame_size, resize_frame
from .jobs import (
    NetworkSettings,
    _to_input_size,
    check_outputs,
    checked_checkpoint,
    checkpoint_metadata,
    network_settings,
)
from ..model import StereoVideoModel, resolve_device
from ..inference.online import OnlineStream
from .outputs import OutputOptions, PredictionWriter
from ..precision import check_precision, resolve_precision

__all__ = ["CapturedPair", "LiveJob", "LiveReport", "LiveStereo", "camera_source", "run_live"]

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


@dataclass(frozen=True)
class LiveJob:
    """One live ``bidastereo predict`` run: sources (``right=None``: ``left`` is side by side) into ``out``.

    ``network``'s schedule must be ``"online"`` (``None`` means it); ``resize`` is the network's
    ``(H, W)``, outputs come at the input size; ``drop=False`` keeps every frame; ``max_frames``
    stops after that many pairs (``None``: when a source ends, or on Ctrl-C).
    """

    left: int | str
    right: int | str | None
    out: Path | str
    checkpoint: str
    outputs: OutputOptions = field(default_factory=OutputOptions)
    network: NetworkSettings = field(default_factory=NetworkSettings)
    resize: FrameSize | None = None
    drop: bool = True
    overwrite: bool = False
    threads: int | None = None
    max_frames: int | None = None


@dataclass(frozen=True)
class LiveReport:
    """What :func:`run_live` did. ``latencies``: seconds from each written frame's capture to its
    disparity; ``push_seconds``: each push's own time (the model's share of it)."""

    frames_captured: int
    frames_dropped: int
    frames_written: int
    files_written: int
    seconds: float
    latencies: tuple[float, ...]
    push_seconds: tuple[float, ...]
    lookahead: int
    interrupted: bool = False

    def latency_line(self) -> str:
        """``latency (capture to disparity): median 85 ms, p95 120 ms; 60 ms per push; lookahead 0``."""
        if not self.latencies:
            return "latency: no frame came back"
        median, p95 = np.percentile(np.array(self.latencies) * 1000, [50, 95])
        push = float(np.median(self.push_seconds)) * 1000
        return (
            f"latency (capture to disparity): median {median:.0f} ms, p95 {p95:.0f} ms; "
            f"{push:.0f} ms per push (median); lookahead {self.lookahead} frames"
        )


def run_live(job: LiveJob, model: StereoVideoModel | None = None) -> LiveReport:
    """Run a live job: check it, open the sources, load the model, and write each frame as it is final."""
    if job.max_frames is not None and job.max_frames < 1:
        raise InputError(f"max_frames must be at least 1, got {job.max_frames}")
    check_outputs(job.outputs)
    resize = check_frame_size(job.resize)
    network = job.network if job.network.schedule is not None else replace(job.network, schedule="online")
    checkpoint = checked_checkpoint(job.checkpoint)
    schedule, settings = network_settings(network, checkpoint_metadata(checkpoint))
    if schedule.name != "online":
        raise InputError(f"live input runs the 'online' schedule, got schedule {schedule.name!r}; leave it out")
    device = resolve_device(network.device)
    check_precision(resolve_precision(settings["precision"], device), device)
    writer = PredictionWriter(
        Path(job.out),
        job.outputs,
        {"bidastereo": __version__, "left": str(job.left), "right": None if job.right is None else str(job.right),
         "live": True, "drop": job.drop, "checkpoint": checkpoint, "resize": list(resize) if resize else None,
         **settings, "device": str(device), "focal": job.outputs.focal,
         "baseline": job.outputs.baseline, "viz_max": job.outputs.viz_max},
        existing="overwrite" if job.overwrite else "refuse",
        scale_frames=schedule.window_size,
    )  # fmt: skip
    writer.check(None)
    source = LiveStereo(job.left, job.right, drop=job.drop)
    previous_threads = torch.get_num_threads()
    if job.threads is not None:
        torch.set_num_threads(job.threads)
    try:
        if model is None:
            model = StereoVideoModel.from_pretrained(
                checkpoint, flow=settings["flow"], device=network.device, engine=network.engine
            )
        live = model.online(
            lookahead=settings["lookahead"], window=settings["window"], iters=settings["iters"],
            carry_state=settings["carry_state"], precision=settings["precision"],
        )  # fmt: skip
        return _predict_live(live, source, writer, resize, job)
    finally:
        source.close()
        torch.set_num_threads(previous_threads)


def _predict_live(
    live: OnlineStream, source: LiveStereo, writer: PredictionWriter, resize: FrameSize | None, job: LiveJob
) -> LiveReport:
    """Push every pair the source gives, write each frame as it comes back; Ctrl-C ends it cleanly."""
    started = time.perf_counter()
    waiting: dict[int, CapturedPair] = {}  # pushed index -> its pair, until its disparity is back
    latencies: list[float] = []
    push_seconds: list[float] = []
    interrupted = False

    def write(frames: list[tuple[int, torch.Tensor]]) -> None:
        for index, disparity in frames:
            pair = waiting.pop(index)
            latencies.append(time.perf_counter() - pair.captured)
            ply = pair.left if pair.number in job.outputs.ply_frames else None
            disparity = _to_input_size(disparity, pair.left.shape[:2]).numpy()
            writer.write(pair.number, f"frame_{pair.number:06d}", disparity, ply)

    with writer:
        try:
            for pair in source:
                waiting[live.frames_pushed] = pair
                pushed = time.perf_counter()
                frames = live.push(resize_frame(pair.left, resize), resize_frame(pair.right, resize))
                push_seconds.append(time.perf_counter() - pushed)
                write(frames)
                if job.max_frames is not None and live.frames_pushed >= job.max_frames:
                    break
        except KeyboardInterrupt:
            interrupted = True  # Ctrl-C ends a camera session: the frames pushed are still written
        finally:
            source.close()
        write(live.close())
    return LiveReport(
        source.captured, source.dropped, len(latencies), writer.files_written, time.perf_counter() - started,
        tuple(latencies), tuple(push_seconds), live.lookahead, interrupted,
    )  # fmt: skip
