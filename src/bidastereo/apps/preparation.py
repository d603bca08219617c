"""A job checked before any work: every field, the input and the output folder, and the network
settings resolved once into an :class:`~bidastereo.inference.plan.InferencePlan`
(:func:`inference_plan`, :func:`prepare_prediction`, :class:`PreparedPrediction`); what
``predict.json`` records (:func:`run_settings`, from that plan).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from .._version import __version__
from ..errors import CheckpointError, InputError
from ..flow import registered_flow_backends
from ..geometry.rectification import estimate_rectification
from ..geometry.rectification_check import check_rectification
from ..hub import PRETRAINED, list_pretrained, packaged_checkpoint
from ..inference.plan import InferencePlan
from ..inference.schedule import Schedule
from ..inference.window_engine import registered_engines
from ..io import RectifiedStereo, StereoFrameFolders, StereoReader, open_stereo
from ..io.images import FrameSize
from ..model import StereoVideoModel, resolve_device
from ..precision import INFERENCE_PRECISIONS, check_precision, resolve_precision
from ..weights import TrainedMetadata, read_trained_metadata
from .job_spec import NetworkSettings, PredictionJob
from .outputs import DISPARITY_SUFFIXES, VISUALISATIONS, OutputOptions, PredictionWriter

__all__ = [
    "PreparedPrediction", "check_job", "check_outputs", "check_point_cloud_frames", "checked_checkpoint",
    "checkpoint_metadata", "first_frame_size", "inference_plan", "load_model", "network_record", "prepare_prediction",
    "recorded_settings", "run_settings",
]

logger = logging.getLogger(__name__)

@dataclass(frozen=True)
class PreparedPrediction:
    """A checked job: what :func:`prepare_prediction` decided before a model is built."""

    job: PredictionJob
    checkpoint: str  # as given, or the resolved file path
    plan: InferencePlan  # every network setting as used
    reader: StereoReader
    names: list[str] | None  # the left images' stems of frame folders; None for videos
    input_size: FrameSize
    writer: PredictionWriter
    rectification_note: str | None = None  # what the rectification stage measured, for the command line

    @property
    def schedule(self) -> Schedule:
        """The plan's schedule."""
        return self.plan.schedule

    @property
    def settings(self) -> Mapping[str, object]:
        """The plan as ``predict.json`` records it (:func:`network_record`)."""
        return network_record(self.plan)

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
    if job.calibration and job.auto_rectify:
        raise InputError(
            "pass a calibration or auto_rectify, not both", cli_hint="--calibration or --rectify auto, not both"
        )
    if job.auto_rectify and (job.outputs.depth or job.outputs.ply_frames):
        raise InputError(
            "depth and point clouds need a calibration: a rectification estimated from the frames (auto_rectify) "
            "knows neither the focal length nor the baseline, so its depth is relative only (up to an unknown "
            "scale and a projective warp); set PredictionJob.calibration to the rig's calibration file for depth "
            "in metres",
            cli_hint="--calibration FILE instead of --rectify auto",
        )
    if not (job.alpha == -1 or 0 <= job.alpha <= 1):
        raise InputError(f"alpha must be -1 (OpenCV's default scaling) or between 0 and 1, got {job.alpha!r}")


def check_job(job: PredictionJob) -> None:
    """The checks of a job's own fields, its checkpoint and its network settings with the
    checkpoint's recommendation (its header only is read; not the input): one
    :class:`InputError` (or :class:`~bidastereo.errors.CheckpointError`) for the first bad one."""
    _checked_job_plan(job)


def _checked_job_plan(job: PredictionJob) -> tuple[str, InferencePlan]:
    """:func:`check_job`'s checks; the checked checkpoint and the job's plan, resolved once."""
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
    if network.engine not in registered_engines():
        raise InputError(f"unknown engine {network.engine!r} (registered: {', '.join(registered_engines())})")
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
    checkpoint = checked_checkpoint(job.checkpoint)
    return checkpoint, inference_plan(network, checkpoint_metadata(checkpoint))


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
        f"checkpoint {value!r} is neither an existing file nor a registered name ({', '.join(list_pretrained())})",
        cli_hint="--checkpoint",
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


def inference_plan(network: NetworkSettings, trained: TrainedMetadata | None) -> InferencePlan:
    """The plan of a run: each network setting given, else the checkpoint's recommendation, else the
    library's default (:meth:`InferencePlan.resolve`); the flow backend given, else the checkpoint's
    (``"raft"`` for the authors' checkpoints)."""
    return InferencePlan.resolve(
        trained.recommended if trained is not None else {},
        iters=network.iters,
        window=network.window,
        overlap=network.overlap,
        carry_state=network.carry_state,
        schedule=network.schedule,
        lookahead=network.lookahead,
        warm_iters=network.warm_iters,
        precision=network.precision,
        flow=network.flow or (trained.flow if trained is not None else "raft"),
        engine=network.engine,
    )


def run_settings(
    job: PredictionJob, checkpoint: str, plan: InferencePlan, extra: Mapping[str, object] | None = None
) -> dict[str, object]:
    """Everything that determines the output values, as used (``plan``'s record among them); a
    resume requires the same."""
    checkpoint_path = Path(checkpoint).expanduser()
    return {
        "bidastereo": __version__,
        "left": str(job.left.resolve()),
        "right": str(job.right.resolve()) if job.right is not None else None,
        "checkpoint": str(checkpoint_path.resolve()) if checkpoint_path.is_file() else checkpoint,
        "resize": list(job.resize) if job.resize else None,
    } | recorded_settings(plan, resolve_device(job.network.device), job.outputs) | {
        "rectification": _rectification_record(job),
    } | dict(extra or {})


def network_record(plan: InferencePlan) -> dict[str, object]:
    """The plan as ``predict.json`` records it: :meth:`InferencePlan.record`, and the engine when it
    is not PyTorch (earlier runs recorded none)."""
    return plan.record() | ({"engine": plan.engine} if plan.engine != "pytorch" else {})


def recorded_settings(plan: InferencePlan, device: torch.device, outputs: OutputOptions) -> dict[str, object]:
    """What ``predict.json`` records of how a run computes and scales its values, for jobs and live
    runs alike: :func:`network_record`, the device (float results differ between devices) and the
    outputs' focal length, baseline and colour scale."""
    return network_record(plan) | {
        "device": str(device), "focal": outputs.focal, "baseline": outputs.baseline, "viz_max": outputs.viz_max,
    }  # fmt: skip


def _rectification_record(job: PredictionJob) -> dict[str, object] | None:
    """How the input is rectified, for predict.json (``None``: it is not; earlier runs recorded nothing)."""
    if job.auto_rectify:
        return {"estimated_from_frames": True}
    if job.calibration:
        return {"calibration": [str(path.resolve()) for path in job.calibration], "alpha": job.alpha}
    return None


def first_frame_size(reader: StereoReader) -> FrameSize:
    """Read the first pair (so that an unreadable input fails before any work) for its size."""
    if isinstance(reader, RectifiedStereo):  # open_stereo read its first pair for the maps, of this size
        return reader.rectification.size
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
            f"OutputOptions.ply_frames asks for frame {outside[0]}, but the input has {frame_count} frames "
            f"(0 to {frame_count - 1})",
            cli_hint="--ply",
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
    checkpoint, plan = _checked_job_plan(job)
    device = resolve_device(job.network.device)
    check_precision(resolve_precision(plan.precision, device), device)
    reader = open_stereo(job.left, job.right, calibration=job.calibration or None, alpha=job.alpha)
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
        run_settings(job, checkpoint, plan, extra_settings),
        existing=policy,
        scale_frames=plan.schedule.window_size,
        folder_ready=folder_ready,
        rectification=reader.rectification if isinstance(reader, RectifiedStereo) else None,
    )
    writer.check(names)
    reader, note = _rectification_stage(job, reader)
    return PreparedPrediction(job, checkpoint, plan, reader, names, input_size, writer, note)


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
        prepared.checkpoint, flow=prepared.plan.flow, device=prepared.job.network.device, progress=progress,
        engine=prepared.job.network.engine,
    )
