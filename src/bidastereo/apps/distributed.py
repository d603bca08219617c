"""Many stereo videos, or one long video, on a Ray cluster (``docs/distributed.md``).

A job is a :class:`bidastereo.jobs.PredictionJob`: what one ``bidastereo predict`` does, a
stereo input and an output folder with its options; its folder ends up holding exactly the files
``predict`` writes, since the workers run :func:`bidastereo.jobs.run_prediction`. This module only
plans, dispatches and collects: jobs run as tasks of Ray actors that each hold one model, loaded
by their first task, and the resources asked for a task (CPUs, a GPU fraction). A long video can
be cut into segments of consecutive frames that run in parallel (:func:`plan_segments`): each
one starts a little early on the sequential run's window grid and drops that lead-in, so with
``carry_state`` off every frame comes out bit for bit as in one sequential run.

Ray is imported only when a run starts (``pip install ".[ray]"`` in a checkout); without an address,
a local instance is started that listens and connects on loopback addresses only.
"""

from __future__ import annotations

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
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch

from ..errors import BiDAStereoError, InputError, ReadError
from ..io import remove_stale_temporaries
from .jobs import (
    STREAM_WARMUP_WINDOWS,
    NetworkSettings,
    OutputOptions,
    PredictionJob,
    Segment,
    load_model,
    plan_segments,
    prepare_prediction,
    run_prediction,
)
from .outputs import OUTPUT_SUBFOLDERS

__all__ = [
    "LOOPBACK_ENVIRONMENT",
    "MANIFEST_FIELDS",
    "RAY_EXTRA",
    "STREAM_WARMUP_WINDOWS",
    "ClusterOptions",
    "Job",
    "JobResult",
    "RayNotInstalledError",
    "Segment",
    "check_segment_options",
    "local_cluster",
    "plan_segments",
    "predict_many",
    "read_manifest",
    "run_jobs",
    "summary_table",
]

logger = logging.getLogger(__name__)

#: How to install what this module needs.
RAY_EXTRA = 'pip install ".[ray]" in a checkout of bidastereo (the ray extra)'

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


# --------------------------------------------------------------------------------- results
@dataclass
class JobResult:
    """What happened to a job: ``status`` ``"done"``, ``"complete"`` (every output existed and
    nothing was computed) or ``"failed"`` (``error`` says why); ``frames`` processed by its tasks,
    ``seconds`` they took (summed over tasks run in parallel); ``segments``: tasks it was cut
    into; ``model_loads``: how many of them had to load the model (each worker loads it once);
    ``devices``: the devices its tasks ran on (``"cuda"`` is the worker's own GPU); ``threads``:
    the torch CPU threads they ran with (the same job on the same count gives the same floats
    as ``bidastereo predict --threads N``); ``cli_hint``: what to do on the command line, where
    the error says it in the library's words."""

    job: PredictionJob
    status: Literal["done", "complete", "failed"] = "done"
    frames: int = 0
    seconds: float = 0.0
    segments: int = 0
    model_loads: int = 0
    error: str | None = None
    devices: tuple[str, ...] = ()
    threads: tuple[int, ...] = ()
    cli_hint: str | None = None  # the error's hint for the command line (BiDAStereoError.cli_hint)

    @property
    def ok(self) -> bool:
        return self.status != "failed"


def summary_table(results: Sequence[JobResult], *, cli_hints: bool = False) -> str:
    """One line per job (its output folder, frames, seconds, devices, threads, status), then the
    totals; ``cli_hints``: a failed job's status says what to do on the command line too."""
    names = [str(result.job.out) for result in results]
    devices = [",".join(result.devices) or "-" for result in results]
    threads = [",".join(map(str, result.threads)) or "-" for result in results]
    width = max([len("job"), *map(len, names)])
    device_width = max([len("device"), *map(len, devices)])
    threads_width = max([len("threads"), *map(len, threads)])
    lines = [f"{'job':<{width}}  {'frames':>7}  {'seconds':>8}  {'device':<{device_width}}  {'threads':>{threads_width}}  status"]
    for name, device, count, result in zip(names, devices, threads, results):
        status = f"failed: {result.error}" if result.status == "failed" else result.status
        if result.status == "failed" and cli_hints and result.cli_hint:
            status += f" (on the command line: {result.cli_hint})"
        lines.append(
            f"{name:<{width}}  {result.frames:>7}  {result.seconds:>8.1f}  {device:<{device_width}}  "
            f"{count:>{threads_width}}  {status}"
        )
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
        raise RayNotInstalledError(f"bidastereo.apps.distributed runs on Ray, which is not installed: {RAY_EXTRA}") from None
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
    device: str
    threads: int


def _device_on_worker(device: str | None, gpus: Sequence[object]) -> str | None:
    """The device a job asking for ``device`` (``None``: the default) runs on in a worker that
    holds the GPUs ``gpus`` (Ray's ids).

    Ray hides from a worker the GPUs it does not hold (``CUDA_VISIBLE_DEVICES``), so ``"cuda"`` is
    its own first GPU. The default is that GPU, else the CPU where CUDA devices are visible all
    the same (Ray has announced that it will stop hiding them from workers that hold none): never
    a GPU another worker holds. One clear error where the worker's GPU cannot be used.
    """
    if gpus and not torch.cuda.is_available():
        raise InputError(
            f"this Ray worker holds GPU {', '.join(map(str, gpus))}, but PyTorch sees no CUDA device (torch "
            f"{torch.__version__}, CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES')!r}): install a CUDA "
            "build of torch on the cluster's nodes, or set ClusterOptions.gpus_per_task=0",
            cli_hint="--gpus-per-task 0",
        )
    if device is None:
        return "cuda" if gpus else "cpu" if torch.cuda.is_available() else None
    if _device_type(device) == "cuda" and not gpus:
        raise InputError(
            f"the job asks for device {device!r}, but its Ray worker holds no GPU (ClusterOptions.gpus_per_task=0)",
            cli_hint="--gpus-per-task 0",
        )
    return device


def _device_type(device: str | None) -> str | None:
    """``"cuda"``, ``"cpu"``, ... of a device name; ``None`` for the default (or a name that is not
    one, which the worker's checks report)."""
    try:
        return None if device is None else torch.device(device).type
    except (RuntimeError, TypeError):
        return None


class _PredictionWorker:
    """A Ray actor holding one model, loaded by its first task, for every task it runs."""

    def __init__(self) -> None:
        self._model: Any = None

    @staticmethod
    def _here(job: PredictionJob) -> PredictionJob:
        """``job`` with the device it runs on in this worker (:func:`_device_on_worker`)."""
        device = _device_on_worker(job.network.device, _import_ray().get_gpu_ids())
        return job if device == job.network.device else replace(job, network=replace(job.network, device=device))

    def plan(self, job: PredictionJob, segment_frames: int | None) -> _JobPlan:
        """Check the job as ``predict`` does, prepare its output folder, and cut it into segments."""
        job = self._here(job)
        prepared = prepare_prediction(job, extra_settings=_extra_settings(job, segment_frames))
        reader, writer = prepared.reader, prepared.writer
        total = prepared.total
        names = prepared.names or ([reader.frame_name(index) for index in range(total)] if total is not None else None)
        if job.existing == "resume" and prepared.names is not None and writer.is_complete(prepared.names):
            return _JobPlan([], 0, complete=True)
        writer.prepare_folder()
        if segment_frames and total is None:
            logger.warning("%s: the input's frame count is unknown, so it runs as one task", job.out)
        segments = plan_segments(prepared.schedule, total, segment_frames) if segment_frames and total else []
        if len(segments) < 2:
            return _JobPlan([None], total)
        if job.existing == "resume":
            segments = [
                segment
                for segment in segments
                if not all(path.is_file() for index in segment.written for path in writer.frame_paths(index, names[index]))
            ]
        return _JobPlan(list(segments), sum(len(segment.written) for segment in segments), complete=not segments)

    def run(
        self,
        job: PredictionJob,
        segment_frames: int | None,
        threads: int,
        segment: Segment | None,
        task: tuple[int, int],
        progress: Any,
    ) -> _TaskResult:
        """Write the job's files (of the segment's frames) into its prepared folder; the frames
        written so far go to the ``progress`` actor as ``task``'s count."""
        started = time.perf_counter()
        job = replace(self._here(job), threads=job.threads or threads)
        prepared = prepare_prediction(
            job, extra_settings=_extra_settings(job, segment_frames), existing="keep", folder_ready=True
        )
        loaded_model = self._model is None
        torch.set_num_threads(job.threads)  # the CPUs this worker holds, or the job's --threads
        if loaded_model:
            self._model = load_model(prepared)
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

        def report(done: int, total: int | None) -> None:
            nonlocal written
            written = done
            progress.report.remote(task, written)

        result = run_prediction(prepared, self._model, progress=report, segment=segment)
        logger.info("%s: %d frames on %s", job.out, result.frames_written, self._model.device)
        return _TaskResult(
            result.frames_written, time.perf_counter() - started, loaded_model, str(self._model.device), result.threads
        )


def _extra_settings(job: PredictionJob, segment_frames: int | None) -> dict[str, object]:
    """What ``predict.json`` records beyond ``predict``'s settings: segments of a carrying run
    restart the carried motion state, which changes the values."""
    from .preparation import checkpoint_metadata, checked_checkpoint, inference_plan

    if not segment_frames:
        return {}
    plan = inference_plan(job.network, checkpoint_metadata(checked_checkpoint(job.checkpoint)))
    return {"segment_frames": segment_frames} if plan.carry_state else {}


# --------------------------------------------------------------------------------- running jobs
@dataclass(frozen=True)
class ClusterOptions:
    """Where and how jobs run (``predict-many``'s cluster options, ``docs/cli.md``).

    ``address``: ``ray.init(address=...)`` (``None``: the cluster this process initialised, else
    a local loopback-only instance of ``num_cpus`` CPUs); ``cpus_per_task``/``gpus_per_task``:
    what a worker holds (its torch threads are ``cpus_per_task`` unless a job gives ``threads``;
    ``gpus_per_task=None``: 1 where the cluster has GPUs and a job may run on CUDA, else 0);
    ``workers``: how many (default: as many as fit); ``segment_frames``: cut longer videos into
    segments of about that many frames; ``max_retries``: restarts of a worker that died, and
    retries of its task.
    """

    address: str | None = None
    num_cpus: int | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float | None = None
    workers: int | None = None
    segment_frames: int | None = None
    max_retries: int = 3

    def __post_init__(self) -> None:
        if not self.cpus_per_task > 0:
            raise InputError(f"cpus_per_task must be > 0, got {self.cpus_per_task!r}")
        if self.gpus_per_task is not None and not self.gpus_per_task >= 0:
            raise InputError(f"gpus_per_task must be >= 0, got {self.gpus_per_task!r}")
        for name in ("num_cpus", "workers", "segment_frames"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise InputError(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise InputError(f"max_retries must be an integer >= 0, got {self.max_retries!r}")


def check_segment_options(job: PredictionJob, segment_frames: int | None) -> None:
    """Refuse outputs that segments written in parallel cannot produce as one sequential run does."""
    if not segment_frames:
        return
    visualisations = job.outputs.visualisations
    if "mp4" in visualisations:
        raise InputError(
            "segment_frames writes segments of a video in parallel, so one viz.mp4 cannot be written; "
            'drop "mp4" from OutputOptions.visualisations or the segments',
            cli_hint="drop --viz mp4 or --segment-frames",
        )
    if "png" in visualisations and job.outputs.viz_max is None:
        raise InputError(
            'segment_frames with "png" in OutputOptions.visualisations needs OutputOptions.viz_max: without it the '
            "colour scale comes from the first window, which the other segments do not see",
            cli_hint="--segment-frames with --viz png needs --viz-max",
        )


def run_jobs(
    jobs: Sequence[PredictionJob],
    cluster: ClusterOptions | None = None,
    *,
    progress: bool | Callable[[int, int | None], object] | None = None,
) -> list[JobResult]:
    """Run every job on a Ray cluster (``cluster``: where and how; default :class:`ClusterOptions`());
    one result per job, in order. The jobs' own fields are checked first, once, before any
    cluster starts; a job whose input or folder is bad fails alone, in its result."""
    from .preparation import check_job

    cluster = cluster or ClusterOptions()
    if not jobs:
        raise InputError("no jobs to run")
    for job in jobs:
        check_job(job)
        check_segment_options(job, cluster.segment_frames)
    with _cluster(cluster.address, cluster.num_cpus) as ray:
        gpus = _gpus_per_task(cluster.gpus_per_task, jobs, ray.cluster_resources())
        progress_counter = ray.remote(num_cpus=0)(_Progress).remote()
        worker_class = ray.remote(_PredictionWorker).options(
            num_cpus=cluster.cpus_per_task,
            num_gpus=gpus,
            max_restarts=cluster.max_retries,
            max_task_retries=cluster.max_retries,
        )
        count = cluster.workers or _workers_that_fit(ray, cluster.cpus_per_task, gpus)
        workers = [worker_class.remote() for _ in range(count)]
        logger.info("%d workers, %g CPUs and %g GPUs each", count, cluster.cpus_per_task, gpus)
        try:
            return _Dispatcher(ray, list(jobs), cluster, workers, progress_counter, progress).run()
        finally:
            for actor in [*workers, progress_counter]:
                ray.kill(actor)


def _gpus_per_task(asked: float | None, jobs: Sequence[PredictionJob], resources: Mapping[str, float]) -> float:
    """The GPUs a worker holds: ``asked``, or for ``None`` 1 where the cluster ``resources`` hold a
    GPU and a job may run on CUDA (its device is ``cuda`` or the default), else 0. Jobs that ask
    for CUDA on workers without GPUs are one error here, not one in every worker."""
    types = {_device_type(job.network.device) for job in jobs}
    if asked is None:
        asked = 1.0 if resources.get("GPU", 0) >= 1 and types & {None, "cuda"} else 0.0
    if asked == 0 and "cuda" in types:
        has_gpus = bool(resources.get("GPU"))
        where = "give them GPUs with ClusterOptions.gpus_per_task" if has_gpus else "the cluster has none"
        raise InputError(
            f"a job asks for device 'cuda', but the workers would hold no GPU: {where}",
            cli_hint="--gpus-per-task" if has_gpus else None,
        )
    return asked


def _workers_that_fit(ray: Any, cpus: float, gpus: float) -> int:
    """How many workers asking ``cpus`` CPUs and ``gpus`` GPUs the cluster holds."""
    resources = ray.cluster_resources()
    count = int(resources.get("CPU", 0) / cpus + 1e-9)
    if gpus > 0:
        count = min(count, int(resources.get("GPU", 0) / gpus + 1e-9))
    if count < 1:
        raise InputError(
            f"the cluster has {resources.get('CPU', 0):g} CPUs and {resources.get('GPU', 0):g} GPUs: no worker asking "
            f"for {cpus:g} CPUs and {gpus:g} GPUs fits (ClusterOptions.cpus_per_task, ClusterOptions.gpus_per_task)",
            cli_hint="--cpus-per-task, --gpus-per-task",
        )
    return count


@dataclass
class _Dispatcher:
    """Gives each idle worker the next task (a job's plan first, then its segments) until all ran."""

    ray: Any
    jobs: Sequence[PredictionJob]
    cluster: ClusterOptions
    workers: list[Any]
    progress_counter: Any
    progress: bool | Callable[[int, int | None], object] | None
    results: list[JobResult] = field(init=False)
    planned: dict[int, int | None] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.results = [JobResult(job) for job in self.jobs]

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
                    worker, job, cluster = idle.pop(), self.jobs[index], self.cluster
                    if is_plan:
                        reference = worker.plan.remote(job, cluster.segment_frames)
                    else:
                        task = (index, segment.start if segment else 0)
                        threads = max(1, int(cluster.cpus_per_task))
                        reference = worker.run.remote(
                            job, cluster.segment_frames, threads, segment, task, self.progress_counter
                        )
                    running[reference] = (worker, index, segment, is_plan)
                if not running:  # every worker died for good
                    for index, _, _ in pending:
                        self.fail(
                            index, "no worker is left: they all died more often than ClusterOptions.max_retries allows"
                        )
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
                        cause = error.cause if error.cause is not None else error
                        self.fail(index, _one_line(cause), cli_hint=getattr(cause, "cli_hint", None))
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
                        result.devices = tuple(dict.fromkeys([*result.devices, value.device]))
                        if value.threads:
                            result.threads = tuple(dict.fromkeys([*result.threads, value.threads]))
            report(ray.get(self.progress_counter.total.remote()), self.total_frames())
        finally:
            report(None, None)
        return self.results

    def total_frames(self) -> int | None:
        """Frames all jobs process, as far as their plans tell (``None`` while a count is unknown)."""
        if len(self.planned) < len(self.jobs) or any(frames is None for frames in self.planned.values()):
            return None
        return sum(self.planned.values())

    def fail(self, index: int, message: str, cli_hint: str | None = None) -> None:
        self.planned.setdefault(index, 0)
        result = self.results[index]
        if result.status != "failed":  # the first error of a job is the one reported
            result.status, result.error, result.cli_hint = "failed", message, cli_hint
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
    jobs: Iterable[Job | PredictionJob],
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
    carry_state: bool | None = None,
    flow: str | None = None,
    device: str | None = None,
    precision: str = "fp32",
    threads: int | None = None,
    existing: Literal["refuse", "overwrite", "resume"] = "refuse",
    segment_frames: int | None = None,
    address: str | None = None,
    cpus_per_task: float = 1.0,
    gpus_per_task: float | None = None,
    workers: int | None = None,
    max_retries: int = 3,
    num_cpus: int | None = None,
    progress: bool | Callable[[int, int | None], object] | None = None,
) -> list[JobResult]:
    """Run ``bidastereo predict`` for every job on a Ray cluster; one :class:`JobResult` per job.

    The options are those of ``bidastereo predict`` and ``predict-many`` (``formats`` is
    ``--format``, ``existing`` ``--overwrite``/``--resume``, ``address`` ``--ray-address``; see
    ``docs/cli.md``), made into one :class:`~bidastereo.jobs.PredictionJob` per
    :class:`Job` (a ``PredictionJob`` given is run as it is, ``checkpoint`` and the options
    aside) and a :class:`ClusterOptions`, then :func:`run_jobs`. ``threads``: each job's torch
    threads (default: ``cpus_per_task``). Without ``address`` the run uses the cluster this
    process initialised, else a local loopback-only instance (:func:`local_cluster`). A job that
    fails is reported in its result; the others go on.
    """
    outputs = OutputOptions(
        formats=tuple(dict.fromkeys(_names(formats))) or ("npy",),
        depth=depth,
        focal=focal if depth or ply else None,
        baseline=baseline if depth or ply else None,
        visualisations=tuple(dict.fromkeys(_names(viz))),
        viz_max=viz_max if viz else None,
        viz_fps=30.0 if viz_fps is None else viz_fps,
        ply_frames=frozenset(int(index) for index in _names(ply)),
    )
    network = NetworkSettings(
        iters=iters, window=window, overlap=overlap, schedule=schedule, carry_state=carry_state,
        flow=flow, precision=precision, device=device,
    )  # fmt: skip
    prediction_jobs = []
    for job in jobs:
        if isinstance(job, PredictionJob):
            prediction_jobs.append(job)
        elif isinstance(job, Job):
            prediction_jobs.append(
                PredictionJob(
                    job.left, job.right, job.out, os.fspath(checkpoint), outputs=outputs, network=network,
                    resize=tuple(resize) if resize else None, existing=existing, threads=threads,
                )  # fmt: skip
            )
        else:
            raise InputError(f"jobs must be bidastereo.apps.distributed.Job objects, got a {type(job).__name__}")
    cluster = ClusterOptions(
        address=address, num_cpus=num_cpus, cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task,
        workers=workers, segment_frames=segment_frames, max_retries=max_retries,
    )  # fmt: skip
    return run_jobs(prediction_jobs, cluster, progress=progress)


def _names(values: str | Iterable[object]) -> list[str]:
    """A list given as ``"npy,pfm"`` or as a sequence of names."""
    if isinstance(values, str):
        return [name.strip() for name in values.split(",") if name.strip()]
    return [str(value) for value in values]
