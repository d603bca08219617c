"""Live stereo input from cameras, predicted as it comes: ``bidastereo predict --left-camera 0
--right-camera 1`` (or ``--sbs-camera 0``) with the ``"online"`` schedule (docs/streaming.md).

:class:`LiveStereo` (:mod:`bidastereo.io.cameras`, with the readers) reads each source (a
``cv2.VideoCapture`` device index, stream URL or video file) on a thread of its own, as fast as
the source delivers frames; a video file is read at its frame rate, as a camera would deliver
it. When the model is slower than the source, frames wait: by default only the newest waits and
the older ones are dropped and counted (the output keeps up with the scene), with ``drop=False``
every frame waits in a queue (the output falls behind).
:func:`run_live` pushes the pairs into :meth:`~bidastereo.StereoVideoModel.online` and writes
each frame's files as its disparity comes back, named by the source's frame number (so dropped
frames leave gaps), and measures each frame's latency, from its capture to its disparity.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .._version import __version__
from ..errors import InputError
from ..inference.online import OnlineStream
from ..io.cameras import CapturedPair, LiveStereo, camera_source
from ..io.images import FrameSize, check_frame_size, resize_frame
from ..model import StereoVideoModel, resolve_device
from ..precision import check_precision, resolve_precision
from .job_spec import NetworkSettings
from .jobs import to_input_size
from .preparation import check_outputs, checked_checkpoint, checkpoint_metadata, inference_plan, recorded_settings
from .outputs import OutputOptions, PredictionWriter

__all__ = ["CapturedPair", "LiveJob", "LiveReport", "LiveStereo", "camera_source", "run_live"]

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
    plan = inference_plan(network, checkpoint_metadata(checkpoint))
    if plan.schedule.name != "online":
        raise InputError(f"live input runs the 'online' schedule, got schedule {plan.schedule.name!r}; leave it out")
    device = resolve_device(network.device)
    check_precision(resolve_precision(plan.precision, device), device)
    writer = PredictionWriter(
        Path(job.out),
        job.outputs,
        {"bidastereo": __version__, "left": str(job.left), "right": None if job.right is None else str(job.right),
         "live": True, "drop": job.drop, "checkpoint": checkpoint, "resize": list(resize) if resize else None,
         **recorded_settings(plan, device, job.outputs)},
        existing="overwrite" if job.overwrite else "refuse",
        scale_frames=plan.schedule.window_size,
    )  # fmt: skip
    writer.check(None)
    source = LiveStereo(job.left, job.right, drop=job.drop)
    previous_threads = torch.get_num_threads()
    if job.threads is not None:
        torch.set_num_threads(job.threads)
    try:
        if model is None:
            model = StereoVideoModel.from_pretrained(
                checkpoint, flow=plan.flow, device=network.device, engine=network.engine
            )
        live = model.online(plan=plan)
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
            disparity = to_input_size(disparity, pair.left.shape[:2]).numpy()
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
