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
builds one from its options. The job's parts are modules of their own, whose names this module
exports too: what a job is (:mod:`.job_spec`), its checks and settings (:mod:`.preparation`), the
segments a run computes (:mod:`.segments`) and the stored motion states (:mod:`.motion_states`).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import closing

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError, ShapeError
from ..inference.schedule import plan
from ..io import StereoFrameFolders, StereoReader
from ..io.frames import StereoPair
from ..io.images import FrameSize, resize_frame
from ..model import StereoVideoModel, progress_reporter
from .job_spec import ExistingOutputs, NetworkSettings, PredictionJob, PredictionReport
from .motion_states import KEPT_MOTION_STATES, MOTION_STATE_FOLDER, MotionStateStore
from .outputs import OutputOptions
from .preparation import (
    PreparedPrediction,
    check_job,
    check_outputs,
    check_point_cloud_frames,
    load_model,
    prepare_prediction,
)
from .segments import STREAM_WARMUP_WINDOWS, UNKNOWN_LENGTH, Segment, first_written_window_start, plan_segments, restart_segment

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
        stored = prepared.plan.carry_state and segment is None and prepared.schedule.name == "stream"
        states = MotionStateStore(job.out / MOTION_STATE_FOLDER, stored)  # online runs restart at frame 0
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
        refine_from = first_exact - run.start if inject_from else first_written_window_start(prepared.schedule, run)
        written_total = len(run.written) if run.stop != UNKNOWN_LENGTH else None
        report = progress_reporter(progress, written_total)
        pairs = _pairs_of(prepared.reader, run, prepared.input_size)
        left_images: dict[int, np.ndarray] = {}
        frames = model.stream(  # the plan predict.json records, as it is
            _network_inputs(pairs, job.resize, job.outputs.ply_frames, left_images, run.start),
            plan=prepared.plan,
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
        return Segment(0, UNKNOWN_LENGTH, range(UNKNOWN_LENGTH), True), None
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
    if not prepared.plan.carry_state or run.start == 0:
        return run, None
    # A killed run has written the frames of a window before the next window stored the state it
    # starts from, so the window that emits the first missing frame may have none: then the
    # latest window before it that has one is the first exact window (its frames are recomputed
    # and only the missing ones written).
    steps = plan(prepared.schedule, total)
    store = MotionStateStore(job.out / MOTION_STATE_FOLDER, True)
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
                    'from the start (existing="overwrite") and without segments (ClusterOptions.segment_frames=None)',
                    cli_hint="--overwrite, without --segment-frames",
                )
            if index == run.start and pair[0].shape[:2] != tuple(size):
                raise ShapeError(
                    f"frame {index} is {pair[0].shape[0]}x{pair[0].shape[1]} (HxW), but the first frame is {size[0]}x{size[1]}"
                )
            yield pair
        if run.last and next(pairs, None) is not None:
            raise InputError(
                f"the input has more frames than the {run.stop} of its header; run this job from the start "
                '(existing="overwrite") and without segments (ClusterOptions.segment_frames=None)',
                cli_hint="--overwrite, without --segment-frames",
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
