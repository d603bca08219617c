"""Prediction jobs: one stereo video into one folder of files, as ``bidastereo predict`` writes it.

A :class:`PredictionJob` (frozen) says everything a run needs: the input, the output folder,
the checkpoint, which files to write (:class:`OutputOptions`), the network settings
(:class:`NetworkSettings`), the policy for existing outputs, an optional range of frames and
the torch thread count. :func:`run_prediction` runs it with a model::

    job = PredictionJob("scene/left", "scene/right", "out", "bidastereo-compact",
                        outputs=OutputOptions(formats=("npy", "png16")), existing="resume")
    report = run_prediction(job)              # checks everything, loads the model, writes the files
    report.frames_computed, report.files_written

Every option and the input are checked before the model is built or a file is written; every
file is written atomically (complete under its name, or absent), and ``predict.json`` records
the settings that determine the values, which ``existing="resume"`` must find equal.

**Resume.** With ``existing="resume"`` a run restarts where the earlier one stopped, not at the
first frame. Carry-free (``carry_state=False``, the default) a frame depends only on the window
that emits it, so the run starts on the sequential run's window grid
:data:`STREAM_WARMUP_WINDOWS` windows before the window that emits the first missing frame
(the segment planner's rule, :func:`plan_segments`), and drops that lead-in: the files are bit
for bit those of an uninterrupted run. The warm-up windows only fill the caches the next windows
reuse (the encoder and the flow run on them, the refinement does not). With ``carry_state=True`` a frame depends on every
window before it, through the motion state carried between windows; a run therefore stores the
states each window starts from (at 1/16 resolution: a few kilobytes) in
``OUT/motion_states/`` (atomically; the last :data:`KEPT_MOTION_STATES` windows), and a resume
starts the same warm-up windows early and replaces the state of the first window it writes with
the stored one, which makes it exact too. Without a stored state for that window, the run
starts at the first frame. It also starts at the first frame when the colour scale of
``--viz`` comes from the first window (no ``viz_max``), or a ``viz.mp4`` is to be written, or the
input's frame count is unknown.

:mod:`bidastereo.distributed` runs the same jobs on a Ray cluster, and ``bidastereo predict``
builds one from its options.
"""

from __future__ import annotations

import contextlib

import copy
import logging
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from .._version import __version__
from ..errors import CheckpointError, InputError, ShapeError
from ..flow import registered_flow_backends
from ..hub import PRETRAINED, list_pretrained, packaged_checkpoint
from ..io import RectifiedStereo, StereoFrameFolders, StereoReader, open_stereo, remove_stale_temporaries
from ..io.atomic import write_bytes_atomically
from ..io.frames import StereoPair
from ..io.images import FrameSize, resize_frame
from ..model import StereoVideoModel, progress_reporter, resolve_device, resolve_settings
from .outputs import DISPARITY_SUFFIXES, VISUALISATIONS, OutputOptions, PredictionWriter
from ..precision import INFERENCE_PRECISIONS, check_precision, resolve_precision
from ..geometry.rectification import estimate_rectification
from ..geometry.rectification_check import check_rectification
from ..inference.schedule import Schedule, StreamSchedule, Window, plan
from ..inference.settings import check_settings
from ..weights import TrainedMetadata, read_trained_metadata

__all__ = [
    "KEPT_MOTION_STATES",
    "MOTION_STATE_FOLDER",
    "STREAM_WARMUP_WINDOWS",
    "ExistingOutputs",
    "NetworkSettings",
    "OutputOptions",
    "PredictionJob",
    "PredictionReport",
    "PreparedPrediction",
    "Segment",
    "check_job",
    "check_outputs",
    "load_model",
    "plan_segments",
    "prepare_prediction",
    "restart_segment",
    "run_prediction",
]

logger = logging.getLogger(__name__)

#: What to do with outputs that exist: refuse them (before any work), replace them, or finish the run.
ExistingOutputs = Literal["refuse", "overwrite", "resume"]

#: Windows a ``"stream"`` run that starts in the middle of a video runs before the first one
#: whose outputs it writes. The engine reuses the features and flows (and RAFT its frame
#: encodings) that the previous window computed, in batches whose composition depends on that
#: window, so a window's output is exactly the sequential run's only when the window before it
#: filled those caches as in that run too. Warm-up windows compute only those caches (encoder
#: and flow), not the refinement.
STREAM_WARMUP_WINDOWS = 2

#: The folder of ``OUT`` where a ``carry_state=True`` run stores the motion states its windows start from.
MOTION_STATE_FOLDER = "motion_states"

#: How many windows' motion states a run keeps (the latest); a resume needs the one of the
#: window that emits the first missing frame, which is among the last few a killed run reached.
KEPT_MOTION_STATES = STREAM_WARMUP_WINDOWS + 2


# --------------------------------------------------------------------------------- the job
@dataclass(frozen=True)
class NetworkSettings:
    """How the network runs; ``None``: the checkpoint's recommendation, else the library's default
    (:func:`bidastereo.model.resolve_settings`). See :meth:`StereoVideoModel.predict` for each."""

    iters: int | None = None
    window: int | None = None
    overlap: int | None = None
    schedule: str | None = None
    carry_state: bool | None = None
    flow: str | None = None  # a registered backend name; None: the checkpoint's (raft for the authors')
    precision: str = "fp32"
    device: str | None = None  # None: CUDA, else MPS, else the CPU
    lookahead: int | None = None  # the "online" schedule's only (None there: settings.DEFAULT_LOOKAHEAD)
    warm_iters: int | None = None  # the "online" schedule's only (None there: settings.DEFAULT_WARM_ITERS)
    engine: str = "pytorch"  # or "onnxruntime" (bidastereo.export.engine)


@dataclass(frozen=True)
class PredictionJob:
    """One ``bidastereo predict`` run: two frame folders, two videos, or ``right=None`` and a
    side-by-side video, into the folder ``out``.

    ``checkpoint``: a weights file or a registered name. ``resize``: the network's ``(H, W)``
    (outputs are written at the input size). ``frames``: only the files of these frames (a
    ``range`` of step 1) are written, the network running on as few frames around them as
    exactness needs. ``threads``: ``torch.set_num_threads`` for the run, restored after it (``None``
    leaves it as it is, which for a fresh process is every core). The same
    job with the same thread count gives the same bits in any process; float sums with another
    count may differ in the last bits.

    Rectification (``docs/calibration.md``): ``calibration``, a calibration file or a pair of them,
    rectifies the input on the fly (``alpha``: OpenCV's free scaling), and depth and point clouds
    then take the focal length and baseline from it and come on the original left image's pixels
    and camera frame; ``auto_rectify`` estimates a rectification from the frames instead (no depth:
    it is relative only). ``check_rectification``: stop before any work on input (after
    rectifying) that is not rectified or looks swapped (:mod:`bidastereo.rectification_check`).
    """

    left: Path | str  # paths may be given as strings; the job holds them as Paths
    right: Path | str | None
    out: Path | str
    checkpoint: str | os.PathLike[str]  # held as a string
    outputs: OutputOptions = field(default_factory=OutputOptions)
    network: NetworkSettings = field(default_factory=NetworkSettings)
    resize: tuple[int, int] | None = None
    existing: ExistingOutputs = "refuse"
    frames: range | None = None
    threads: int | None = None
    calibration: tuple[Path | str, ...] | Path | str = ()  # a file or a pair; held as a tuple of Paths
    auto_rectify: bool = False
    alpha: float = 0.0
    check_rectification: bool = True

    def __post_init__(self) -> None:
        calibration = (self.calibration,) if isinstance(self.calibration, (str, os.PathLike)) else self.calibration
        object.__setattr__(self, "calibration", tuple(Path(path) for path in calibration))
        object.__setattr__(self, "left", Path(self.left))
        object.__setattr__(self, "right", None if self.right is None else Path(self.right))
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "checkpoint", os.fspath(self.checkpoint))
        if self.resize is not None:
            object.__setattr__(self, "resize", tuple(self.resize))


@dataclass(frozen=True)
class PredictionReport:
    """What :func:`run_prediction` did: ``frames_computed`` by the network (a resumed run's
    lead-in included), ``frames_written`` (frames whose files were written or kept),
    ``files_written`` and ``files_kept`` (existing ones), ``start`` (the first frame the network
    ran on), ``seconds``; ``complete``: every output existed and nothing was computed;
    ``frames_warmed_up``: the frames before ``start`` of a restart's warm-up windows, which only
    the encoder and the flow ran on; ``threads``: torch's CPU threads during the run (0 when
    nothing was computed), which decide how float sums are split."""

    frames_computed: int
    frames_written: int
    files_written: int
    files_kept: int
    start: int
    seconds: float
    complete: bool = False
    frames_warmed_up: int = 0
    threads: int = 0


@dataclass(frozen=True)
class Segment:
    """A part of a video: the network runs on frames ``[start, stop)`` and the files of the frames
    in ``written`` are written; the others are the lead-in and the tail that give its windows
    (and the engine's caches) those of the sequential run. ``last``: the input ends at ``stop``."""

    start: int
    stop: int
    written: range
    last: bool


# --------------------------------------------------------------------------------- checks
@dataclass(frozen=True)
class PreparedPrediction:
    """A checked job: what :func:`prepare_prediction` decided before a model is built."""

    job: PredictionJob
    checkpoint: str  # as given, or the resolved file path
    schedule: Schedule
    settings: Mapping[str, object]  # every network setting as used (predict.json's values)
    reader: StereoReader
    names: list[str] | None  # the left images' stems of frame folders; None for videos
    input_size: FrameSize
    writer: PredictionWriter
    rectification_note: str | None = None  # what the rectification stage measured, for the command line

    @property
    def total(self) -> int | None:
        """The input's frame count, when known before reading it."""
        return self.reader.frame_count

    def frame_name(self, index: int) -> str:
        return self.reader.frame_name(index)


def check_outputs(options: OutputOptions, *, calibrated: bool = False) -> None:
    """One :class:`InputError` for the first bad field of ``options`` (``calibrated``: the input
    comes with a calibration, which gives depth and point clouds their focal length and baseline)."""
    for name in options.formats:
        if name not in DISPARITY_SUFFIXES:
            raise InputError(f"unknown disparity format {name!r} (choose from {', '.join(DISPARITY_SUFFIXES)})")
    if not options.formats:
        raise InputError("formats is empty: name at least one of " + ", ".join(DISPARITY_SUFFIXES))
    for name in options.visualisations:
        if name not in VISUALISATIONS:
            raise InputError(f"unknown visualisation {name!r} (choose from {', '.join(VISUALISATIONS)})")
    if calibrated and (options.focal is not None or options.baseline is not None):
        raise InputError("focal and baseline come from the calibration; leave them out")
    if (options.depth or options.ply_frames) and not calibrated and (options.focal is None or options.baseline is None):
        raise InputError(
            "depth and point clouds need focal (in pixels, at the input size) and baseline, or a calibration"
        )
    for name in ("focal", "baseline", "viz_max", "viz_fps"):
        value = getattr(options, name)
        if value is not None and not (isinstance(value, (int, float)) and value > 0 and np.isfinite(value)):
            raise InputError(f"{name} must be a positive number, got {value!r}")
    if any(not isinstance(index, int) or index < 0 for index in options.ply_frames):
        raise InputError(f"point-cloud frames must be frame indices >= 0, got {sorted(options.ply_frames)!r}")


def _check_rectification_options(job: PredictionJob) -> None:
    """A calibration of one or two files, or auto_rectify (without depth), not both; alpha in range."""
    if len(job.calibration) > 2:
        raise InputError(f"calibration is one file or a pair of files, got {len(job.calibration)}")
    if job.calibration and job.auto_rectify:
        raise InputError("pass a calibration or auto_rectify (--rectify auto), not both")
    if job.auto_rectify and (job.outputs.depth or job.outputs.ply_frames):
        raise InputError(
            "depth and point clouds need a calibration: a rectification estimated from the frames (--rectify auto) "
            "knows neither the focal length nor the baseline, so its depth is relative only (up to an unknown "
            "scale and a projective warp); pass --calibration FILE for depth in metres"
        )
    if not (job.alpha == -1 or 0 <= job.alpha <= 1):
        raise InputError(f"alpha must be -1 (OpenCV's default scaling) or between 0 and 1, got {job.alpha!r}")


def check_job(job: PredictionJob) -> None:
    """The checks of a job's own fields, its checkpoint and its network settings with the
    checkpoint's recommendation (its header only is read; not the input): one
    :class:`InputError` (or :class:`~bidastereo.errors.CheckpointError`) for the first bad one."""
    if not isinstance(job, PredictionJob):
        raise InputError(f"expected a bidastereo.apps.jobs.PredictionJob, got a {type(job).__name__}")
    _check_rectification_options(job)
    check_outputs(job.outputs, calibrated=bool(job.calibration))
    if job.existing not in ("refuse", "overwrite", "resume"):
        raise InputError(f"existing must be 'refuse', 'overwrite' or 'resume', got {job.existing!r}")
    if job.threads is not None and (not isinstance(job.threads, int) or job.threads < 1):
        raise InputError(f"threads must be an integer >= 1, got {job.threads!r}")
    if job.resize is not None and (len(job.resize) != 2 or min(job.resize) < 1):
        raise InputError(f"resize must be (height, width) in pixels, got {job.resize!r}")
    network = job.network
    if network.flow is not None and network.flow not in registered_flow_backends():
        raise InputError(f"unknown flow backend {network.flow!r} (registered: {', '.join(registered_flow_backends())})")
    if network.precision not in INFERENCE_PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(INFERENCE_PRECISIONS)}, got {network.precision!r}")
    if job.frames is not None:
        if not isinstance(job.frames, range) or job.frames.step != 1 or job.frames.start < 0 or not job.frames:
            raise InputError(f"frames must be a non-empty range of frame indices >= 0 with step 1, got {job.frames!r}")
        if "mp4" in job.outputs.visualisations or ("png" in job.outputs.visualisations and job.outputs.viz_max is None):
            raise InputError(
                "a job of a frame range cannot write viz.mp4, nor viz PNGs without viz_max (their colour scale "
                "comes from the video's first window)"
            )
    network_settings(network, checkpoint_metadata(checked_checkpoint(job.checkpoint)))


def checked_checkpoint(value: str) -> str:
    """A checkpoint: an existing file or a registered name (packaged, or downloaded once, on purpose)."""
    if Path(value).expanduser().is_file():
        return value
    if value in list_pretrained():
        if PRETRAINED[value].packaged is not None:
            packaged_checkpoint(value)  # a clear error now if this installation lacks the file
        else:
            logger.info("checkpoint %r is downloaded into the cache unless it is there already", value)
        return value
    raise CheckpointError(
        f"--checkpoint {value!r} is neither an existing file nor a registered name ({', '.join(list_pretrained())})"
    )


def checkpoint_metadata(checkpoint: str) -> TrainedMetadata | None:
    """The header of a checkpoint trained by this library (flow, recommended settings), read
    before the model is built; ``None`` for the authors' checkpoints."""
    path = Path(checkpoint).expanduser()
    if path.is_file():
        return read_trained_metadata(path)
    if PRETRAINED[checkpoint].packaged is not None:
        return read_trained_metadata(packaged_checkpoint(checkpoint))
    return None  # the downloaded names are the authors' checkpoints, which recommend nothing


def network_settings(network: NetworkSettings, trained: TrainedMetadata | None) -> tuple[Schedule, dict[str, object]]:
    """The schedule and every network setting of a run: the ones given, else the checkpoint's
    recommendation, else the library's defaults (:func:`~bidastereo.model.resolve_settings`)."""
    chosen = resolve_settings(
        trained.recommended if trained is not None else {},
        iters=network.iters,
        window=network.window,
        overlap=network.overlap,
        carry_state=network.carry_state,
        schedule=network.schedule,
        lookahead=network.lookahead,
        warm_iters=network.warm_iters,
    )
    iters, schedule, carry_state = check_settings(**chosen)
    return schedule, {
        "iters": iters,
        "window": schedule.window_size,
        "overlap": getattr(schedule, "overlap", None),
        "carry_state": carry_state,
        "schedule": schedule.name,
        "flow": network.flow or (trained.flow if trained is not None else "raft"),
        "precision": network.precision,
    } | ({"lookahead": schedule.lookahead, "warm_iters": schedule.warm_iters} if schedule.name == "online" else {}) | (
        # earlier runs recorded none of these
        {"engine": network.engine} if network.engine != "pytorch" else {}
    )


def run_settings(
    job: PredictionJob, checkpoint: str, network: Mapping[str, object], extra: Mapping[str, object] | None = None
) -> dict[str, object]:
    """Everything that determines the output values, as used; a resume requires the same."""
    checkpoint_path = Path(checkpoint).expanduser()
    options = job.outputs
    return {
        "bidastereo": __version__,
        "left": str(job.left.resolve()),
        "right": str(job.right.resolve()) if job.right is not None else None,
        "checkpoint": str(checkpoint_path.resolve()) if checkpoint_path.is_file() else checkpoint,
        "resize": list(job.resize) if job.resize else None,
        "iters": network["iters"],
        "window": network["window"],
        "overlap": network["overlap"],
        "carry_state": network["carry_state"],
        "schedule": network["schedule"],
        "flow": network["flow"],
        "precision": network["precision"],
        "device": str(resolve_device(job.network.device)),  # float results differ between devices
        "focal": options.focal,
        "baseline": options.baseline,
        "viz_max": options.viz_max,
        "rectification": _rectification_record(job),
    } | {key: network[key] for key in ("lookahead", "warm_iters", "engine") if key in network} | dict(extra or {})


def _rectification_record(job: PredictionJob) -> dict[str, object] | None:
    """How the input is rectified, for predict.json (``None``: it is not; earlier runs recorded nothing)."""
    if job.auto_rectify:
        return {"estimated_from_frames": True}
    if job.calibration:
        return {"calibration": [str(path.resolve()) for path in job.calibration], "alpha": job.alpha}
    return None


def first_frame_size(reader: StereoReader) -> FrameSize:
    """Read the first pair (so that an unreadable input fails before any work) for its size."""
    with closing(iter(reader)) as pairs:
        pair = next(pairs, None)
    if pair is None:
        raise InputError("the stereo input has no frames")
    return pair[0].shape[0], pair[0].shape[1]


def check_point_cloud_frames(frames: Iterable[int], frame_count: int) -> None:
    """Every point-cloud index must name a frame of the input."""
    outside = sorted(index for index in frames if index >= frame_count)
    if outside:
        raise InputError(
            f"--ply asks for frame {outside[0]}, but the input has {frame_count} frames (0 to {frame_count - 1})"
        )


def prepare_prediction(
    job: PredictionJob,
    *,
    extra_settings: Mapping[str, object] | None = None,
    existing: Literal["refuse", "overwrite", "keep"] | None = None,
    folder_ready: bool = False,
) -> PreparedPrediction:
    """Check every field and the input of ``job`` and its output folder; builds and writes nothing.

    ``extra_settings`` are recorded in ``predict.json`` too (and must be equal on resume);
    ``existing`` replaces the writer's policy (``"keep"``: keep existing files);
    ``folder_ready``: another process prepared the output folder (:mod:`bidastereo.distributed`,
    whose segments share it).
    """
    check_job(job)
    device = resolve_device(job.network.device)
    checkpoint = checked_checkpoint(job.checkpoint)
    schedule, network = network_settings(job.network, checkpoint_metadata(checkpoint))
    check_precision(resolve_precision(network["precision"], device), device)
    calibration = (job.calibration[0] if len(job.calibration) == 1 else job.calibration) or None
    reader = open_stereo(job.left, job.right, calibration=calibration, alpha=job.alpha)
    names = reader.frame_names if isinstance(reader, (StereoFrameFolders, RectifiedStereo)) else None
    input_size = first_frame_size(reader)
    if reader.frame_count is not None:
        check_point_cloud_frames(job.outputs.ply_frames, reader.frame_count)
        if job.frames is not None and job.frames.stop > reader.frame_count:
            raise InputError(f"frames {job.frames!r} reach past the input's {reader.frame_count} frames")
    policy = existing or {"refuse": "refuse", "overwrite": "overwrite", "resume": "keep"}[job.existing]
    writer = PredictionWriter(
        job.out,
        job.outputs,
        run_settings(job, checkpoint, network, extra_settings),
        existing=policy,
        scale_frames=schedule.window_size,
        folder_ready=folder_ready,
        rectification=reader.rectification if isinstance(reader, RectifiedStereo) else None,
    )
    writer.check(names)
    reader, note = _rectification_stage(job, reader)
    return PreparedPrediction(job, checkpoint, schedule, network, reader, names, input_size, writer, note)


def _rectification_stage(job: PredictionJob, reader: StereoReader) -> tuple[StereoReader, str | None]:
    """``auto_rectify``'s estimate, then the check of what the network will see; and what they measured."""
    notes = []
    if job.auto_rectify:
        rectification, residual = estimate_rectification(reader)
        reader = RectifiedStereo(reader, rectification)
        notes.append(f"rectification estimated from the frames: residual median |dy| {residual:.2f} px")
    if job.check_rectification:
        measured = check_rectification(reader)
        notes.append(f"rectification check: {measured.summary()}")
    return reader, "; ".join(notes) or None


def load_model(prepared: PreparedPrediction, *, progress: bool = False) -> StereoVideoModel:
    """The model of a prepared job (its checkpoint, flow backend and device)."""
    return StereoVideoModel.from_pretrained(
        prepared.checkpoint, flow=prepared.settings["flow"], device=prepared.job.network.device, progress=progress,
        engine=prepared.job.network.engine,
    )


# --------------------------------------------------------------------------------- where a run starts
def _reproduced(
    schedule: Schedule,
    steps: list[tuple[Window, range]],
    run_window: int,
    first_window: int,
    stop_window: int,
    total: int,
    warmup: int,
) -> bool:
    """Whether a run from window ``run_window``'s start (to the end of window ``stop_window - 1``,
    or of the video) emits the frames of windows ``first_window .. stop_window - 1`` from the same
    windows as the whole run, each after at least ``warmup`` windows of its own (or from frame 0).
    An ``"online"`` run restarts at frame 0 only: restarted elsewhere, it would compute its first
    flow pair's frame encodings together, where the whole run computed them one push apart."""
    if run_window > 0 and schedule.name == "online":
        return False
    start = steps[run_window][0].start
    stop = total if stop_window == len(steps) else steps[stop_window - 1][0].stop
    part = plan(schedule, stop - start)
    for index in range(first_window, stop_window):
        position = index - run_window
        if position >= len(part) or (run_window > 0 and position < warmup):
            return False
        (window, emitted), (own_window, own_emitted) = steps[index], part[position]
        if own_window.frames != tuple(frame - start for frame in window.frames):
            return False
        own = {own_window.frames[slot] for slot in own_emitted}
        if any(window.frames[slot] - start not in own for slot in emitted):
            return False
    return True


def _warmup(schedule: Schedule) -> int:
    return STREAM_WARMUP_WINDOWS if isinstance(schedule, StreamSchedule) else 0


def plan_segments(schedule: Schedule, total: int, segment_frames: int) -> list[Segment]:
    """Cut a video of ``total`` frames into segments that write about ``segment_frames`` frames each.

    A segment starts on a window of the sequential run (:func:`~bidastereo.schedule.plan`) and
    writes the frames of whole windows. ``"stream"`` segments run :data:`STREAM_WARMUP_WINDOWS`
    windows before their first written one; ``"official"`` windows are independent and need
    none. A cut is made only where a run on the segment's frames alone reproduces every window
    it writes from (checked by planning that run), and a last segment shorter than half the
    others joins the one before it. With ``carry_state`` off, the segments' outputs are then
    those of the sequential run, bit for bit.
    """
    if segment_frames < 1:
        raise InputError(f"segment_frames must be at least 1, got {segment_frames}")
    steps = plan(schedule, total)
    warmup = _warmup(schedule)
    first = [window.frames[emitted.start] for window, emitted in steps] + [total]
    starts = [0]
    for index in range(1, len(steps)):
        if first[index] - first[starts[-1]] >= segment_frames and _reproduced(
            schedule, steps, max(0, starts[-1] - warmup), starts[-1], index, total, warmup
        ):
            starts.append(index)
    while len(starts) > 1 and (
        total - first[starts[-1]] < segment_frames / 2
        or not _reproduced(schedule, steps, max(0, starts[-1] - warmup), starts[-1], len(steps), total, warmup)
    ):
        starts.pop()
    segments = []
    for number, first_window in enumerate(starts):
        stop_window = starts[number + 1] if number + 1 < len(starts) else len(steps)
        last = stop_window == len(steps)
        segments.append(
            Segment(
                start=steps[max(0, first_window - warmup)][0].start,
                stop=total if last else steps[stop_window - 1][0].stop,
                written=range(first[first_window], first[stop_window]),
                last=last,
            )
        )
    return segments


def restart_segment(schedule: Schedule, total: int, written: range) -> tuple[Segment, int]:
    """Where a run that must write the frames ``written`` of a ``total``-frame video starts and stops.

    Returns the segment (its run, and ``written``) and the first window it writes from. The run
    starts :data:`STREAM_WARMUP_WINDOWS` windows (``"stream"``) before the window that emits
    ``written.start``, on the sequential run's grid, as :func:`plan_segments` cuts; where that
    run would not reproduce the sequential run's windows, earlier (frame 0 at the latest).
    """
    steps = plan(schedule, total)
    first = [window.frames[emitted.start] for window, emitted in steps]
    window_of = lambda frame: max(index for index, start in enumerate(first) if start <= frame)  # noqa: E731
    first_window, last_window = window_of(written.start), window_of(written.stop - 1)
    warmup = _warmup(schedule)
    for stop_window in dict.fromkeys((last_window + 1, len(steps))):
        for run_window in range(max(0, first_window - warmup), -1, -1):
            if _reproduced(schedule, steps, run_window, first_window, stop_window, total, warmup):
                last = stop_window == len(steps)
                stop = total if last else steps[stop_window - 1][0].stop
                return Segment(steps[run_window][0].start, stop, written, last), first_window
    raise AssertionError("the sequential run always reproduces itself")  # pragma: no cover


# --------------------------------------------------------------------------------- running a job
def run_prediction(
    job: PredictionJob | PreparedPrediction,
    model: StereoVideoModel | None = None,
    *,
    progress: bool | Callable[[int, int | None], object] | None = None,
    segment: Segment | None = None,
) -> PredictionReport:
    """Run a job: write the files of its frames into ``job.out``; returns what it did.

    Everything is checked before any work (:func:`prepare_prediction`; pass its result to skip
    doing it twice); ``model`` defaults to the job's checkpoint, loaded after the checks.
    ``progress``: ``True`` for a tqdm bar, or a callable ``(frames_written, total_or_None)``.
    ``segment``: run exactly this part (:func:`plan_segments`) into a folder prepared already
    (:mod:`bidastereo.distributed`). A resume starts where the earlier run stopped (module docstring).
    """
    started = time.perf_counter()
    prepared = job if isinstance(job, PreparedPrediction) else prepare_prediction(job)
    job = prepared.job
    writer, total = prepared.writer, prepared.total
    wanted = job.frames if job.frames is not None else (range(total) if total is not None else None)
    run, inject_from = (segment, None) if segment is not None else _plan_run(prepared, wanted)
    if run is None:
        logger.info("every output exists already in %s", job.out)
        return PredictionReport(0, 0, 0, 0, 0, time.perf_counter() - started, complete=True)
    with _torch_threads(job.threads):
        threads = torch.get_num_threads()
        if model is None:
            model = load_model(prepared, progress=progress is not None and progress is not False)
        stored = prepared.settings["carry_state"] and segment is None and prepared.settings["schedule"] == "stream"
        states = _MotionStateStore(job.out / MOTION_STATE_FOLDER, stored)  # online runs restart at frame 0
        injected = None
        if inject_from is not None:
            injected = {inject_from[0] - run.start: {frame - run.start: s for frame, s in inject_from[1].items()}}
        elif states.enabled and run.start == 0 and job.existing != "resume":
            states.clear()
        first_exact = run.start if inject_from is None else inject_from[0]
        if states.enabled:
            writer.prepare_folder()

        def store(window_start: int, carried: Mapping[int, Tensor]) -> None:
            if window_start + run.start >= first_exact:  # the warm-up windows' states are not the sequential run's
                states.save(window_start + run.start, {frame + run.start: s for frame, s in carried.items()})

        # The warm-up windows before the first exact one only fill the caches (no refinement).
        refine_from = first_exact - run.start if inject_from else _first_written_window_start(prepared.schedule, run)
        written_total = len(run.written) if run.stop != _UNKNOWN_LENGTH else None
        report = progress_reporter(progress, written_total)
        pairs = _pairs_of(prepared.reader, run, prepared.input_size)
        left_images: dict[int, np.ndarray] = {}
        frames = model.stream(  # every setting given, so the run uses exactly what predict.json records
            _network_inputs(pairs, job.resize, job.outputs.ply_frames, left_images, run.start),
            iters=prepared.settings["iters"],
            window=prepared.settings["window"],
            overlap=prepared.settings["overlap"],
            carry_state=prepared.settings["carry_state"],
            schedule=prepared.settings["schedule"],
            lookahead=prepared.settings.get("lookahead"),
            warm_iters=prepared.settings.get("warm_iters"),
            precision=prepared.settings["precision"],
            motion_states=injected,
            on_motion_states=store if states.enabled else None,
            refine_from=refine_from,
        )
        computed = written = 0
        try:
            with writer:
                for index, disparity in frames:
                    index += run.start
                    computed += 1
                    left_image = left_images.pop(index, None)
                    if index not in run.written:
                        if index >= run.written.stop:
                            break
                        continue
                    disparity = to_input_size(disparity, prepared.input_size).numpy()
                    writer.write(index, prepared.frame_name(index), disparity, left_image)
                    written += 1
                    report(written)
        finally:
            report(None)
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        if total is None:
            check_point_cloud_frames(job.outputs.ply_frames, run.start + computed)
        return PredictionReport(
            computed,
            written,
            writer.files_written,
            writer.files_kept,
            run.start + refine_from,
            time.perf_counter() - started,
            frames_warmed_up=refine_from,
            threads=threads,
        )


def _first_written_window_start(schedule: Schedule, run: Segment) -> int:
    """Where, counted from ``run.start``, the run's window that emits its first written frame
    starts: the windows before it (the warm-up) need only fill the caches that later windows reuse."""
    if run.start == 0:
        return 0
    steps = plan(schedule, run.stop - run.start)
    first_written = run.written.start - run.start
    return next(window.start for window, emitted in steps if first_written in (window.frames[p] for p in emitted))


@contextlib.contextmanager
def _torch_threads(threads: int | None):
    """``torch.set_num_threads(threads)`` for the block, the earlier count restored after it."""
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _plan_run(
    prepared: PreparedPrediction, wanted: range | None
) -> tuple[Segment | None, tuple[int, dict[int, Tensor]] | None]:
    """The part of the video to run (``None``: nothing is missing) and, for a carrying resume,
    the window start and motion states to restart from."""
    job, writer, total = prepared.job, prepared.writer, prepared.total
    options = job.outputs
    if wanted is None:  # a video of unknown length: all of it
        return Segment(0, _UNKNOWN_LENGTH, range(_UNKNOWN_LENGTH), True), None
    first_missing = wanted.start
    if job.existing == "resume":
        missing = next(
            (
                index
                for index in wanted
                if not all(path.is_file() for path in writer.frame_paths(index, prepared.frame_name(index)))
            ),
            None,
        )
        video_missing = "mp4" in options.visualisations and not writer.video_path.is_file()
        if missing is None and not video_missing:
            return None, None
        if not (video_missing or ("png" in options.visualisations and options.viz_max is None)):
            first_missing = missing  # else the video and the colour scale need every frame from the first
    written = range(first_missing, wanted.stop)
    run, first_window = restart_segment(prepared.schedule, total, written)
    if not prepared.settings["carry_state"] or run.start == 0:
        return run, None
    # A killed run has written the frames of a window before the next window stored the state it
    # starts from, so the window that emits the first missing frame may have none: then the
    # latest window before it that has one is the first exact window (its frames are recomputed
    # and only the missing ones written).
    steps = plan(prepared.schedule, total)
    store = _MotionStateStore(job.out / MOTION_STATE_FOLDER, True)
    for window in range(first_window, max(0, first_window - KEPT_MOTION_STATES), -1):
        window_start = steps[window][0].start
        stored = store.load(window_start)
        if stored is not None:
            window_emits = range(steps[window][0].frames[steps[window][1].start], written.stop)
            start = run.start if window == first_window else restart_segment(prepared.schedule, total, window_emits)[0].start
            if start == 0:
                return Segment(0, run.stop, written, run.last), None
            return Segment(start, run.stop, written, run.last), (window_start, stored)
    logger.info("no stored motion state for the windows before frame %d: the run starts at frame 0", first_missing)
    return Segment(0, run.stop, written, run.last), None


#: The stop of a run over a video whose length is unknown (it runs to the end of the input).
_UNKNOWN_LENGTH = 2**62


class _MotionStateStore:
    """The motion states windows start from, one ``.safetensors`` file per window, the latest kept."""

    def __init__(self, folder: Path, enabled: bool) -> None:
        self.folder, self.enabled = folder, enabled

    def path(self, window_start: int) -> Path:
        return self.folder / f"window_{window_start:06d}.safetensors"

    def clear(self) -> None:
        if self.folder.is_dir():
            for path in self.folder.glob("window_*.safetensors"):
                path.unlink()

    def save(self, window_start: int, states: Mapping[int, Tensor]) -> None:
        from safetensors.torch import save

        self.folder.mkdir(parents=True, exist_ok=True)
        for path in remove_stale_temporaries(self.folder):
            logger.info("removed %s, left by an interrupted run", path)
        tensors = {f"frame_{frame}": state.detach().to("cpu").contiguous().clone() for frame, state in states.items()}
        write_bytes_atomically(self.path(window_start), save(tensors), overwrite=True)
        for old in sorted(self.folder.glob("window_*.safetensors"))[:-KEPT_MOTION_STATES]:
            old.unlink(missing_ok=True)

    def load(self, window_start: int) -> dict[int, Tensor] | None:
        from safetensors.torch import load_file

        path = self.path(window_start)
        if not path.is_file():
            return None
        return {int(re.sub(r"^frame_", "", key)): value for key, value in load_file(str(path)).items()}


def _pairs_of(reader: StereoReader, run: Segment, size: FrameSize) -> Iterator[StereoPair]:
    """The input's frames of the run: all of them for a run from frame 0 to the end, else ``run.start`` to ``run.stop - 1``, with an error if the input holds fewer, or, for
    the last part, more."""
    if run.start == 0 and run.last:
        yield from reader
        return
    with closing(_pairs_from(reader, run.start)) as pairs:
        for index in range(run.start, run.stop):
            pair = next(pairs, None)
            if pair is None:
                raise InputError(
                    f"the input ended after {index} frames, fewer than the frame count of its header; run this job "
                    "from the start (--overwrite) and without segments (--segment-frames)"
                )
            if index == run.start and pair[0].shape[:2] != tuple(size):
                raise ShapeError(
                    f"frame {index} is {pair[0].shape[0]}x{pair[0].shape[1]} (HxW), but the first frame is {size[0]}x{size[1]}"
                )
            yield pair
        if run.last and next(pairs, None) is not None:
            raise InputError(
                f"the input has more frames than the {run.stop} of its header; run this job from the start "
                "(--overwrite) and without segments (--segment-frames)"
            )


def _pairs_from(reader: StereoReader, start: int) -> Iterator[StereoPair]:
    """The reader's pairs from frame ``start`` on: frame folders skip the files before it, videos
    decode and drop the frames before it (seeking is not frame-exact with every codec)."""
    if isinstance(reader, StereoFrameFolders):
        part = copy.copy(reader)
        part.left_paths, part.right_paths = reader.left_paths[start:], reader.right_paths[start:]
        yield from part
        return
    with closing(iter(reader)) as pairs:
        for _ in range(start):
            if next(pairs, None) is None:
                return
        yield from pairs


def _network_inputs(
    pairs: Iterable[StereoPair], size: FrameSize | None, keep: frozenset[int], kept: dict[int, np.ndarray], start: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The pairs (frames ``start``, ``start + 1``, ...) at the network's size; input-size left
    frames in ``keep`` go to ``kept``."""
    for index, (left, right) in enumerate(pairs, start):
        if index in keep:
            kept[index] = left
        yield resize_frame(left, size), resize_frame(right, size)


def to_input_size(disparity: Tensor, size: FrameSize) -> Tensor:
    """Disparity computed at another size, at ``size``: bilinear, values times the width ratio."""
    height, width = disparity.shape
    if (height, width) == tuple(size):
        return disparity
    resized = torch.nn.functional.interpolate(disparity[None, None], size=size, mode="bilinear", align_corners=False)
    return resized[0, 0] * (size[1] / width)


