"""Many stereo videos, or one long video, on a Ray cluster (``docs/distributed.md``).

A *job* is what one ``bidastereo predict`` does: a stereo input and an output folder, with the
options of ``predict``; its folder ends up holding exactly the files ``predict`` writes, since
the workers run the command line's own code (:func:`bidastereo.cli.prepare_prediction`,
:func:`~bidastereo.cli.write_predictions`). Jobs run as tasks of Ray actors that each hold one
model, loaded by their first task, and the resources asked for a task (CPUs, a GPU fraction).
A long video can be cut into segments of consecutive frames that run in parallel: each one
starts a little early on the sequential run's window grid and drops that lead-in, so with
``carry_state`` off every frame comes out bit for bit as in one sequential run.

Ray is imported only when a run starts (``pip install "bidastereo[ray]"``); without an address,
a local instance is started that listens and connects on loopback addresses only.
"""

from __future__ import annotations

import argparse
import copy
import csv
import io
import json
import logging
import os
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from . import cli
from .errors import BiDAStereoError, InputError, ReadError, ShapeError
from .io import StereoFrameFolders, StereoReader, remove_stale_temporaries
from .io.frames import StereoPair
from .io.images import FrameSize
from .outputs import OUTPUT_SUBFOLDERS
from .schedule import Schedule, StreamSchedule, Window, plan

logger = logging.getLogger(__name__)

#: How to install what this module needs.
RAY_EXTRA = 'pip install "bidastereo[ray]"'

#: The environment a local Ray instance is started in, so that it uses loopback addresses only:
#: the node's address is 127.0.0.1 (Ray otherwise finds the interface's address by routing a
#: socket towards 8.8.8.8), no usage reports go to usage-stats.ray.io, and the dashboard's probe
#: of cloud metadata services (169.254.169.254, metadata.google.internal; Ray runs it even with
#: the dashboard and usage stats off) meets a closed loopback port instead of the network.
LOOPBACK_ENVIRONMENT: Mapping[str, str] = {
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_USAGE_STATS_ENABLED": "0",
    "http_proxy": "http://127.0.0.1:9",
    "HTTP_PROXY": "http://127.0.0.1:9",
    "no_proxy": "127.0.0.1,localhost,::1",
    "NO_PROXY": "127.0.0.1,localhost,::1",
}

#: Windows a ``"stream"`` segment runs before the first one whose outputs it writes. The engine
#: reuses the features and flows (and RAFT its frame encodings) that the previous window
#: computed, in batches whose composition depends on that window, so a window's output is
#: exactly the sequential run's only when the window before it ran as in that run too.
STREAM_WARMUP_WINDOWS = 2

MANIFEST_FIELDS = ("left", "right", "out")


class RayNotInstalledError(BiDAStereoError, ImportError):
    """Ray, which :mod:`bidastereo.distributed` runs on, is not installed."""


# --------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class Job:
    """One stereo input (two frame folders, two videos, or ``right=None`` and a side-by-side
    video) and the folder its outputs go to."""

    left: Path
    right: Path | None
    out: Path


def read_manifest(path: str | os.PathLike[str]) -> list[Job]:
    """The jobs of a manifest: CSV with the header ``left,right,out`` (one job a row) or a JSON
    list of objects with those keys; ``right`` empty (or missing, or null) for a side-by-side
    video. Relative paths are relative to the manifest's folder. Raises one
    :class:`InputError` naming the row and the field for a malformed manifest."""
    manifest = Path(path)
    if not manifest.is_file():
        raise ReadError(f"manifest '{manifest}' does not exist")
    try:
        text = manifest.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        raise InputError(f"manifest '{manifest}' is not UTF-8 text ({error})") from None
    rows = _json_rows(manifest, text) if manifest.suffix.lower() == ".json" else _csv_rows(manifest, text)
    jobs, outputs = [], {}
    for where, row in rows:
        missing = [name for name in ("left", "out") if not row.get(name)]
        if missing:
            raise InputError(f"manifest '{manifest}' {where}: '{missing[0]}' is empty")
        job = Job(
            _manifest_path(manifest, row["left"]),
            _manifest_path(manifest, row["right"]) if row.get("right") else None,
            _manifest_path(manifest, row["out"]),
        )
        if job.out in outputs:
            raise InputError(
                f"manifest '{manifest}' {where}: 'out' is '{job.out}', as at {outputs[job.out]}; "
                "every job needs its own output folder"
            )
        outputs[job.out] = where
        jobs.append(job)
    if not jobs:
        raise InputError(f"manifest '{manifest}' lists no jobs")
    return jobs


def _csv_rows(manifest: Path, text: str) -> list[tuple[str, dict[str, str]]]:
    """``(where, row)`` of each non-blank line after the header."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = [name.strip() for name in next(reader, [])]
        if sorted(header) != sorted(MANIFEST_FIELDS):
            raise InputError(
                f"manifest '{manifest}' line 1: the header must name the columns left,right,out, got {','.join(header)!r}"
            )
        rows = []
        for values in reader:
            if not any(value.strip() for value in values):
                continue
            where = f"line {reader.line_num}"
            if len(values) != len(header):
                raise InputError(f"manifest '{manifest}' {where}: {len(values)} fields, the header has {len(header)}")
            rows.append((where, {name: value.strip() for name, value in zip(header, values)}))
    except csv.Error as error:
        raise InputError(f"manifest '{manifest}' line {reader.line_num}: {error}") from None
    return rows


def _json_rows(manifest: Path, text: str) -> list[tuple[str, dict[str, str]]]:
    """``(where, row)`` of each object of the JSON list."""
    try:
        items = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f"manifest '{manifest}' is not valid JSON ({error})") from None
    if not isinstance(items, list):
        raise InputError(f"manifest '{manifest}' must hold a JSON list of objects with keys left, right, out")
    rows = []
    for number, item in enumerate(items, start=1):
        where = f"item {number}"
        if not isinstance(item, dict):
            raise InputError(f"manifest '{manifest}' {where}: expected an object with keys left, right, out")
        unknown = sorted(set(item) - set(MANIFEST_FIELDS))
        if unknown:
            raise InputError(f"manifest '{manifest}' {where}: unknown key '{unknown[0]}' (the keys are left, right, out)")
        for name, value in item.items():
            if not (isinstance(value, str) or (name == "right" and value is None)):
                raise InputError(f"manifest '{manifest}' {where}: '{name}' must be a path (a string), got {value!r}")
        rows.append((where, {name: (value or "").strip() for name, value in item.items()}))
    return rows


def _manifest_path(manifest: Path, value: str) -> Path:
    """``value`` as a path; a relative one is relative to the manifest's folder."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else manifest.parent.resolve() / path


# --------------------------------------------------------------------------------- segments
@dataclass(frozen=True)
class Segment:
    """A part of a job: the network runs on frames ``[start, stop)`` and the files of the frames
    in ``written`` are written; the others are the lead-in and the tail that give its windows
    (and the engine's caches) those of the sequential run. ``last``: the input ends at ``stop``."""

    start: int
    stop: int
    written: range
    last: bool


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
    warmup = STREAM_WARMUP_WINDOWS if isinstance(schedule, StreamSchedule) else 0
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
    windows as the whole run, each after at least ``warmup`` windows of its own (or from frame 0)."""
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


def _segment_pairs(reader: StereoReader, segment: Segment, size: FrameSize) -> Iterator[StereoPair]:
    """The input's frames ``segment.start`` to ``segment.stop - 1``; an error (before the windows
    at the end are decided) if the input holds fewer, or, for the last segment, more."""
    with closing(_pairs_from(reader, segment.start)) as pairs:
        for index in range(segment.start, segment.stop):
            pair = next(pairs, None)
            if pair is None:
                raise InputError(
                    f"the input ended after {index} frames, fewer than the frame count of its header; run this job "
                    "without segment_frames (--segment-frames)"
                )
            if index == segment.start and pair[0].shape[:2] != tuple(size):
                raise ShapeError(
                    f"frame {index} is {pair[0].shape[0]}x{pair[0].shape[1]} (HxW), but the first frame is {size[0]}x{size[1]}"
                )
            yield pair
        if segment.last and next(pairs, None) is not None:
            raise InputError(
                f"the input has more frames than the {segment.stop} of its header; run this job without "
                "segment_frames (--segment-frames)"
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


# --------------------------------------------------------------------------------- results
@dataclass
class JobResult:
    """What happened to a job: ``status`` ``"done"``, ``"complete"`` (every output existed and
    nothing was computed) or ``"failed"`` (``error`` says why); ``frames`` processed by its tasks,
    ``seconds`` they took (summed over tasks run in parallel); ``segments``: tasks it was cut
    into; ``model_loads``: how many of them had to load the model (each worker loads it once)."""

    job: Job
    status: Literal["done", "complete", "failed"] = "done"
    frames: int = 0
    seconds: float = 0.0
    segments: int = 0
    model_loads: int = 0
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.status != "failed"


def summary_table(results: Sequence[JobResult]) -> str:
    """One line per job (its output folder, frames, seconds, status), then the totals."""
    names = [str(result.job.out) for result in results]
    width = max([len("job"), *map(len, names)])
    lines = [f"{'job':<{width}}  {'frames':>7}  {'seconds':>8}  status"]
    for name, result in zip(names, results):
        status = f"failed: {result.error}" if result.status == "failed" else result.status
        lines.append(f"{name:<{width}}  {result.frames:>7}  {result.seconds:>8.1f}  {status}")
    failed = sum(not result.ok for result in results)
    frames = sum(result.frames for result in results)
    lines.append(f"{len(results)} jobs: {len(results) - failed} succeeded, {failed} failed; {frames} frames computed")
    return "\n".join(lines)


# --------------------------------------------------------------------------------- Ray
def _import_ray() -> Any:
    """The ``ray`` module, or one clear error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayNotInstalledError(f"bidastereo.distributed runs on Ray, which is not installed: {RAY_EXTRA}") from None
    return ray


@contextmanager
def local_cluster(num_cpus: int | None = None, **init_options: Any) -> Iterator[None]:
    """A Ray instance on this machine for the ``with`` block, on loopback addresses only.

    ``ray.init(address="local", include_dashboard=False, _node_ip_address="127.0.0.1")`` in
    :data:`LOOPBACK_ENVIRONMENT`; ``num_cpus`` (default: all) and ``init_options`` go to
    ``ray.init``. Ray reads part of that environment when it is imported, so this must run before
    anything imports ``ray`` (or set ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` in the environment),
    and the process cannot join a multi-node cluster afterwards.
    """
    saved = {name: os.environ.get(name) for name in LOOPBACK_ENVIRONMENT}
    os.environ.update(LOOPBACK_ENVIRONMENT)
    try:
        ray = _import_ray()
        if ray.is_initialized():
            raise InputError("Ray is initialised in this process already: use it as it is, or ray.shutdown() first")
        if _node_address_from_network(ray):
            raise InputError(
                "ray was imported before RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set, so a local instance would use "
                "this machine's network address; set it in the environment, or start the local cluster first"
            )
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1", **init_options)
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    try:
        yield
    finally:
        ray.shutdown()


def _node_address_from_network(ray: Any) -> bool:
    """Whether this process's Ray finds its node address on the network (read at import)."""
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    return bool(getattr(constants, "ENABLE_RAY_CLUSTER", os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0"))


@contextmanager
def _cluster(address: str | None, num_cpus: int | None) -> Iterator[Any]:
    """Ray connected: to the cluster initialised in this process, to ``address``, or to a local instance."""
    if "ray" in sys.modules and _import_ray().is_initialized():
        yield _import_ray()
    elif address in (None, "local"):
        with local_cluster(num_cpus):
            yield _import_ray()
    else:
        ray = _import_ray()
        ray.init(address=address)
        try:
            yield ray
        finally:
            ray.shutdown()


class _Progress:
    """A Ray actor counting the frames written per task (the most any attempt reached, since a
    retried task starts again from its first frame)."""

    def __init__(self) -> None:
        self.done: dict[tuple[int, int], int] = {}

    def report(self, task: tuple[int, int], frames: int) -> None:
        self.done[task] = max(self.done.get(task, 0), frames)

    def total(self) -> int:
        return sum(self.done.values())


@dataclass(frozen=True)
class _JobPlan:
    """What a job's plan task found: the tasks to run (``None``: the whole input at once)."""

    segments: list[Segment | None]
    frames: int | None  # the frames those tasks process, when known
    complete: bool = False


@dataclass(frozen=True)
class _TaskResult:
    frames: int
    seconds: float
    loaded_model: bool


class _PredictionWorker:
    """A Ray actor holding one model, loaded by its first task, for every task it runs."""

    def __init__(self) -> None:
        self._model: Any = None

    def plan(self, arguments: argparse.Namespace, segment_frames: int | None) -> _JobPlan:
        """Check the job as ``predict`` does, prepare its output folder, and cut it into segments."""
        prepared = cli.prepare_prediction(arguments)
        reader, writer = prepared.reader, prepared.writer
        total = reader.frame_count
        names = prepared.names or ([reader.frame_name(index) for index in range(total)] if total is not None else None)
        if arguments.resume and prepared.names is not None and writer.is_complete(prepared.names):
            return _JobPlan([], 0, complete=True)
        writer.prepare_folder()
        if segment_frames and total is None:
            logger.warning("%s: the input's frame count is unknown, so it runs as one task", arguments.out)
        segments = plan_segments(prepared.schedule, total, segment_frames) if segment_frames and total else []
        if len(segments) < 2:
            return _JobPlan([None], total)
        if arguments.resume:
            segments = [
                segment
                for segment in segments
                if not all(path.is_file() for index in segment.written for path in writer.frame_paths(index, names[index]))
            ]
        return _JobPlan(list(segments), sum(len(segment.written) for segment in segments), complete=not segments)

    def run(
        self, arguments: argparse.Namespace, segment: Segment | None, task: tuple[int, int], progress: Any
    ) -> _TaskResult:
        """Write the job's files (of the segment's frames): ``predict`` into a prepared folder;
        the frames written so far go to the ``progress`` actor as ``task``'s count."""
        started = time.perf_counter()
        prepared = cli.prepare_prediction(arguments, existing="keep", folder_ready=True)
        loaded_model = self._model is None
        if loaded_model:
            torch.set_num_threads(max(1, int(arguments.cpus_per_task)))  # the CPUs this worker holds
            self._model = cli.load_model(prepared)
        reader = prepared.reader
        if segment is None:  # the job's only task: every leftover of a killed attempt is its own
            stems, folders = None, [prepared.writer.folder]
        else:
            stems = {reader.frame_name(index) for index in segment.written}
            folders = []
        for folder in [*folders, *(prepared.writer.folder / name for name in OUTPUT_SUBFOLDERS)]:
            for path in remove_stale_temporaries(folder, stems):
                logger.info("removed %s, left by an interrupted attempt", path)
        written = 0

        def report() -> None:
            nonlocal written
            written += 1
            progress.report.remote(task, written)

        if segment is None:
            frames = cli.write_predictions(prepared, self._model, progress=report)
            cli.check_point_cloud_frames(prepared.options.ply_frames, frames)
        else:
            pairs = _segment_pairs(reader, segment, prepared.input_size)
            frames = cli.write_predictions(
                prepared, self._model, start=segment.start, pairs=pairs, written=segment.written, progress=report
            )
        return _TaskResult(frames, time.perf_counter() - started, loaded_model)


# --------------------------------------------------------------------------------- running jobs
def check_segment_options(arguments: argparse.Namespace) -> None:
    """Refuse outputs that segments written in parallel cannot produce as one sequential run does."""
    if not getattr(arguments, "segment_frames", None):
        return
    visualisations = arguments.viz or ()
    if "mp4" in visualisations:
        raise InputError("--segment-frames writes segments of a video in parallel, so one viz.mp4 cannot be written; "
                         "drop --viz mp4 or the segments")
    if "png" in visualisations and arguments.viz_max is None:
        raise InputError("--segment-frames with --viz png needs --viz-max: without it the colour scale comes from "
                         "the first window, which the other segments do not see")


def run_jobs(
    jobs: Sequence[Job],
    arguments: argparse.Namespace,
    *,
    progress: bool | Callable[[int, int | None], object] | None = None,
) -> list[JobResult]:
    """Run every job with the options of ``bidastereo predict-many`` in ``arguments`` (the CLI's
    namespace: ``predict``'s options and the cluster's); one result per job, in order."""
    cli.output_options(arguments)  # option errors now, once, rather than in every job
    check_segment_options(arguments)
    if not jobs:
        raise InputError("no jobs to run")
    with _cluster(arguments.ray_address, arguments.num_cpus) as ray:
        progress_counter = ray.remote(num_cpus=0)(_Progress).remote()
        worker_class = ray.remote(_PredictionWorker).options(
            num_cpus=arguments.cpus_per_task,
            num_gpus=arguments.gpus_per_task,
            max_restarts=arguments.max_retries,
            max_task_retries=arguments.max_retries,
        )
        count = arguments.workers or _workers_that_fit(ray, arguments.cpus_per_task, arguments.gpus_per_task)
        workers = [worker_class.remote() for _ in range(count)]
        logger.info("%d workers, %g CPUs and %g GPUs each", count, arguments.cpus_per_task, arguments.gpus_per_task)
        try:
            return _Dispatcher(ray, jobs, arguments, workers, progress_counter, progress).run()
        finally:
            for actor in [*workers, progress_counter]:
                ray.kill(actor)


def _workers_that_fit(ray: Any, cpus: float, gpus: float) -> int:
    """How many workers asking ``cpus`` CPUs and ``gpus`` GPUs the cluster holds."""
    resources = ray.cluster_resources()
    count = int(resources.get("CPU", 0) / cpus + 1e-9)
    if gpus > 0:
        count = min(count, int(resources.get("GPU", 0) / gpus + 1e-9))
    if count < 1:
        raise InputError(
            f"the cluster has {resources.get('CPU', 0):g} CPUs and {resources.get('GPU', 0):g} GPUs: no worker asking "
            f"for {cpus:g} CPUs and {gpus:g} GPUs fits (--cpus-per-task, --gpus-per-task)"
        )
    return count


@dataclass
class _Dispatcher:
    """Gives each idle worker the next task (a job's plan first, then its segments) until all ran."""

    ray: Any
    jobs: Sequence[Job]
    arguments: argparse.Namespace
    workers: list[Any]
    progress_counter: Any
    progress: bool | Callable[[int, int | None], object] | None
    results: list[JobResult] = field(init=False)
    planned: dict[int, int | None] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.results = [JobResult(job) for job in self.jobs]

    def job_arguments(self, index: int) -> argparse.Namespace:
        job = self.jobs[index]
        right = str(job.right) if job.right is not None else None
        return argparse.Namespace(**{**vars(self.arguments), "left": str(job.left), "right": right, "out": str(job.out)})

    def run(self) -> list[JobResult]:
        ray = self.ray
        pending: deque[tuple[int, Segment | None, bool]] = deque((index, None, True) for index in range(len(self.jobs)))
        running: dict[Any, tuple[Any, int, Segment | None, bool]] = {}
        idle = list(self.workers)
        report = _progress_reporter(self.progress)
        try:
            while pending or running:
                while idle and pending:
                    index, segment, is_plan = pending.popleft()
                    worker, arguments = idle.pop(), self.job_arguments(index)
                    if is_plan:
                        reference = worker.plan.remote(arguments, self.arguments.segment_frames)
                    else:
                        task = (index, segment.start if segment else 0)
                        reference = worker.run.remote(arguments, segment, task, self.progress_counter)
                    running[reference] = (worker, index, segment, is_plan)
                if not running:  # every worker died for good
                    for index, _, _ in pending:
                        self.fail(index, "no worker is left: they all died more often than --max-retries allows")
                    break
                done, _ = ray.wait(list(running), num_returns=1, timeout=0.25)
                report(ray.get(self.progress_counter.total.remote()), self.total_frames())
                for reference in done:
                    worker, index, segment, is_plan = running.pop(reference)
                    try:
                        value = ray.get(reference)
                    except ray.exceptions.RayActorError as error:  # retried max_task_retries times already
                        self.fail(index, f"its worker died ({_one_line(error)})")
                        continue
                    except ray.exceptions.RayTaskError as error:
                        idle.append(worker)
                        self.fail(index, _one_line(error.cause if error.cause is not None else error))
                        continue
                    idle.append(worker)
                    if is_plan:
                        self.planned[index] = value.frames
                        result = self.results[index]
                        result.segments = len(value.segments)
                        if value.complete:
                            result.status = "complete"
                        pending.extend((index, part, False) for part in value.segments)
                    else:
                        result = self.results[index]
                        result.frames += value.frames
                        result.seconds += value.seconds
                        result.model_loads += value.loaded_model
            report(ray.get(self.progress_counter.total.remote()), self.total_frames())
        finally:
            report(None, None)
        return self.results

    def total_frames(self) -> int | None:
        """Frames all jobs process, as far as their plans tell (``None`` while a count is unknown)."""
        if len(self.planned) < len(self.jobs) or any(frames is None for frames in self.planned.values()):
            return None
        return sum(self.planned.values())

    def fail(self, index: int, message: str) -> None:
        self.planned.setdefault(index, 0)
        result = self.results[index]
        if result.status != "failed":  # the first error of a job is the one reported
            result.status, result.error = "failed", message
        logger.warning("job %s failed: %s", result.job.out, message)


def _one_line(error: BaseException) -> str:
    """An error as one line, as the command line prints it."""
    text = re.sub(r"\s*\n\s*", " ", str(error).strip())
    return text if isinstance(error, (BiDAStereoError, OSError)) and text else f"{type(error).__name__}: {text}"


def _progress_reporter(
    progress: bool | Callable[[int, int | None], object] | None,
) -> Callable[[int | None, int | None], None]:
    """A function called with the frames done and the total so far, and with ``None`` at the end."""
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="disparity", disable=None)

        def update(done: int | None, total: int | None) -> None:
            if done is None:
                bar.close()
                return
            if total != bar.total:
                bar.total = total
                bar.refresh()
            bar.update(done - bar.n)

        return update
    if callable(progress):
        return lambda done, total: None if done is None else progress(done, total)
    return lambda done, total: None


def predict_many(
    jobs: Iterable[Job],
    checkpoint: str | os.PathLike[str],
    *,
    formats: Sequence[str] = (),
    depth: bool = False,
    focal: float | None = None,
    baseline: float | None = None,
    viz: Sequence[str] = (),
    viz_max: float | None = None,
    viz_fps: float | None = None,
    ply: Iterable[int] = (),
    resize: tuple[int, int] | None = None,
    iters: int | None = None,
    window: int | None = None,
    overlap: int | None = None,
    schedule: str | None = None,
    flow: str | None = None,
    device: str | None = None,
    existing: Literal["refuse", "overwrite", "resume"] = "refuse",
    segment_frames: int | None = None,
    address: str | None = None,
    cpus_per_task: float = 1.0,
    gpus_per_task: float = 0.0,
    workers: int | None = None,
    max_retries: int = 3,
    num_cpus: int | None = None,
    progress: bool | Callable[[int, int | None], object] | None = None,
    **options: Any,
) -> list[JobResult]:
    """Run ``bidastereo predict`` for every job on a Ray cluster; one :class:`JobResult` per job.

    The options are those of ``bidastereo predict`` and ``predict-many`` (``formats`` is
    ``--format``, ``existing`` ``--overwrite``/``--resume``, ``address`` ``--ray-address``; see
    ``docs/cli.md``) and are checked by the same parser; ``options`` passes any other option of
    ``predict`` by its name (``precision="bf16"`` for ``--precision bf16``). Without ``address``
    the run uses the cluster this process initialised, else a local loopback-only instance
    (:func:`local_cluster`). A job that fails is reported in its result; the others go on.
    """
    jobs = list(jobs)
    for job in jobs:
        if not isinstance(job, Job):
            raise InputError(f"jobs must be bidastereo.distributed.Job objects, got a {type(job).__name__}")
    if existing not in ("refuse", "overwrite", "resume"):
        raise InputError(f"existing must be 'refuse', 'overwrite' or 'resume', got {existing!r}")
    given: dict[str, object] = {
        "format": _listed(formats), "depth": depth, "focal": focal, "baseline": baseline,
        "viz": _listed(viz), "viz_max": viz_max, "viz_fps": viz_fps,
        "ply": _listed(ply), "resize": "x".join(map(str, resize)) if resize else None,
        "iters": iters, "window": window, "overlap": overlap, "schedule": schedule, "flow": flow,
        "device": device, "overwrite": existing == "overwrite", "resume": existing == "resume",
        "segment_frames": segment_frames, "ray_address": address, "cpus_per_task": cpus_per_task,
        "gpus_per_task": gpus_per_task, "workers": workers, "max_retries": max_retries, "num_cpus": num_cpus,
    }  # fmt: skip
    argv = ["--checkpoint", os.fspath(checkpoint)]
    for name, value in {**given, **options}.items():
        flag = "--" + name.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is not None and value is not False:
            argv += [flag, str(value)]
    parser = _RaisingParser(prog="predict_many", add_help=False)
    cli.add_prediction_options(parser)
    cli.add_cluster_options(parser)
    return run_jobs(jobs, parser.parse_args(argv), progress=progress)


def _listed(values: str | Iterable[object]) -> str | None:
    """Values as the command line takes a list: ``"npy,pfm"`` (``None`` for none)."""
    text = values if isinstance(values, str) else ",".join(map(str, values))
    return text or None


class _RaisingParser(argparse.ArgumentParser):
    """The command line's parser, raising :class:`InputError` instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(f"predict_many: {message}")
