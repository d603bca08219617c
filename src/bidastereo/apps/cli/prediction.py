"""``bidastereo predict`` (files or live cameras) and ``bidastereo predict-many`` (a manifest on a
Ray cluster): their options, and the :class:`~bidastereo.jobs.PredictionJob` built from them.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from ...errors import InputError
from ...inference.window_engine import registered_engines
from ...flow import registered_flow_backends
from ...hub import list_pretrained
from ...precision import INFERENCE_PRECISIONS
from ..jobs import NetworkSettings, OutputOptions, PredictionJob, prepare_prediction, run_prediction
from ..outputs import DISPARITY_SUFFIXES, VISUALISATIONS
from .arguments import (
    even_iterations,
    frame_indices,
    frame_size,
    gpus_per_task,
    name_list,
    non_negative_integer,
    positive_integer,
    positive_number,
    progress_bar_wanted,
)
from .rectification import add_rectification_options, calibration_files

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------------- predict
def predict(arguments: argparse.Namespace) -> int:
    """``bidastereo predict``: write the disparity (and more) of every frame of a stereo video."""
    if live_input_given(arguments):
        return predict_live(arguments)
    if arguments.left is None:
        raise InputError(
            "predict needs LEFT [RIGHT] (frame folders or videos), or live input: --left-camera N --right-camera N, "
            "or --sbs-camera N"
        )
    prepared = prepare_prediction(prediction_job(arguments, arguments.left, arguments.right, arguments.out))
    logger.info(
        "input: %d x %d (HxW), %s frames", *prepared.input_size, prepared.total or "unknown number of"
    )
    if prepared.rectification_note is not None:
        print(prepared.rectification_note)
    report = run_prediction(prepared, progress=progress_bar_wanted())
    if report.complete:
        print(f"every output exists already in '{arguments.out}'; nothing to do")
        return 0
    elapsed = max(report.seconds, 1e-9)
    computed = (
        f"; the network ran on {report.frames_computed} frames from frame {report.start}"
        + (f", after {report.frames_warmed_up} frames of warm-up (encoder and flow)" if report.frames_warmed_up else "")
        if report.start or report.frames_computed != report.frames_written
        else ""
    )
    print(
        f"{report.frames_written} frames in {elapsed:.1f} s ({report.frames_written / elapsed:.2f} frames/s on "
        f"{report.threads} CPU threads{computed}): "
        f"wrote {report.files_written} files, kept {report.files_kept} existing, in '{arguments.out}'"
    )
    return 0


def network_options(arguments: argparse.Namespace) -> NetworkSettings:
    """The network settings of ``predict``'s and ``predict-many``'s options."""
    return NetworkSettings(
        iters=arguments.iters,
        window=arguments.window,
        overlap=arguments.overlap,
        schedule=arguments.schedule,
        carry_state=arguments.carry_state,
        flow=arguments.flow,
        precision=arguments.precision,
        device=arguments.device,
        lookahead=arguments.lookahead,
        warm_iters=arguments.warm_iters,
        engine=arguments.engine,
    )


def live_input_given(arguments: argparse.Namespace) -> bool:
    """Whether ``predict`` reads cameras (``--left-camera``/``--right-camera`` or ``--sbs-camera``)."""
    return any(getattr(arguments, name) is not None for name in ("left_camera", "right_camera", "sbs_camera"))


def predict_live(arguments: argparse.Namespace) -> int:
    """``predict`` on live input: the online schedule, frames dropped when the model falls behind."""
    from ..live import LiveJob, camera_source, run_live

    if arguments.left is not None:
        raise InputError("pass either input files (LEFT [RIGHT]) or cameras (--left-camera/--sbs-camera), not both")
    if arguments.sbs_camera is not None and (arguments.left_camera is not None or arguments.right_camera is not None):
        raise InputError("pass --sbs-camera alone, or --left-camera with --right-camera")
    if arguments.sbs_camera is None and (arguments.left_camera is None or arguments.right_camera is None):
        raise InputError(
            "two cameras need both --left-camera and --right-camera (one side-by-side device: --sbs-camera)"
        )
    file_only = {
        "--resume": arguments.resume, "--calibration": arguments.calibration is not None,
        "--rectify": arguments.rectify is not None, "--ply": bool(arguments.ply),
    }  # fmt: skip
    unsupported = [option for option, used in file_only.items() if used]
    if unsupported:
        raise InputError(f"{', '.join(unsupported)} apply to input files, not to live cameras")
    sbs = arguments.sbs_camera is not None
    job = LiveJob(
        camera_source(arguments.sbs_camera if sbs else arguments.left_camera),
        None if sbs else camera_source(arguments.right_camera),
        Path(arguments.out),
        arguments.checkpoint,
        outputs=output_options(arguments),
        network=network_options(arguments),
        resize=arguments.resize,
        drop=not arguments.no_drop,
        overwrite=arguments.overwrite,
        threads=arguments.threads,
        max_frames=arguments.max_frames,
    )
    report = run_live(job)
    elapsed = max(report.seconds, 1e-9)
    ended = "stopped by Ctrl-C" if report.interrupted else "the input ended"
    print(
        f"{report.frames_written} frames in {elapsed:.1f} s ({report.frames_written / elapsed:.2f} frames/s; {ended}): "
        f"{report.frames_captured} captured, {report.frames_dropped} dropped"
        f"{' (--no-drop: none)' if arguments.no_drop else ''}; wrote {report.files_written} files in '{arguments.out}'"
    )
    print(report.latency_line())
    return 0


def prediction_job(
    arguments: argparse.Namespace, left: str | Path, right: str | Path | None, out: str | Path
) -> PredictionJob:
    """The job of ``predict``'s options in ``arguments`` for one input and output folder."""
    return PredictionJob(
        left=Path(left),
        right=None if right is None else Path(right),
        out=Path(out),
        checkpoint=arguments.checkpoint,
        outputs=output_options(arguments),
        network=network_options(arguments),
        resize=arguments.resize,
        existing="overwrite" if arguments.overwrite else "resume" if arguments.resume else "refuse",
        threads=arguments.threads,
        calibration=tuple(calibration_files(arguments.calibration)),
        auto_rectify=arguments.rectify == "auto",
        alpha=arguments.alpha,
        check_rectification=not arguments.no_rectification_check,
    )


def predict_many(arguments: argparse.Namespace) -> int:
    """``bidastereo predict-many``: ``predict`` for every job of a manifest, on a Ray cluster;
    exit status 1 when a job failed (``docs/distributed.md``)."""
    from ..distributed import ClusterOptions, read_manifest, run_jobs, summary_table

    jobs = [prediction_job(arguments, job.left, job.right, job.out) for job in read_manifest(arguments.manifest)]
    cluster = ClusterOptions(
        address=arguments.ray_address,
        num_cpus=arguments.num_cpus,
        cpus_per_task=arguments.cpus_per_task,
        gpus_per_task=arguments.gpus_per_task,
        workers=arguments.workers,
        segment_frames=arguments.segment_frames,
        max_retries=arguments.max_retries,
    )
    start = time.perf_counter()
    results = run_jobs(jobs, cluster, progress=progress_bar_wanted())
    print(summary_table(results, cli_hints=True))
    print(f"in {time.perf_counter() - start:.1f} s")
    return 0 if all(result.ok for result in results) else 1


def output_options(arguments: argparse.Namespace) -> OutputOptions:
    """The files to write, from ``--format``, ``--depth``, ``--viz`` and ``--ply``."""
    visualisations = tuple(dict.fromkeys(arguments.viz or ()))
    ply_frames = frozenset(arguments.ply or ())
    needs_camera = arguments.depth or bool(ply_frames)
    uncalibrated = arguments.calibration is None and arguments.rectify is None  # --rectify auto: the job says why not
    if needs_camera and uncalibrated and (arguments.focal is None or arguments.baseline is None):
        raise InputError(
            "--depth and --ply need --calibration FILE, or --focal (in pixels, at the input size) and --baseline"
        )
    if not needs_camera and (arguments.focal is not None or arguments.baseline is not None):
        logger.warning("--focal and --baseline are used only with --depth or --ply; ignoring them")
    if arguments.viz_max is not None and not visualisations:
        logger.warning("--viz-max is used only with --viz; ignoring it")
    return OutputOptions(
        formats=tuple(dict.fromkeys(arguments.format or ("npy",))),
        depth=arguments.depth,
        focal=arguments.focal if needs_camera else None,
        baseline=arguments.baseline if needs_camera else None,
        visualisations=visualisations,
        viz_max=arguments.viz_max if visualisations else None,
        viz_fps=arguments.viz_fps,
        ply_frames=ply_frames,
    )


def add_predict_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``predict``."""
    run.add_argument("left", nargs="?", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_prediction_options(run)
    add_live_options(run)
    run.set_defaults(command=predict)


def add_live_options(run: argparse.ArgumentParser) -> None:
    """``predict``'s live input, through cv2.VideoCapture: a device index, a stream URL, or a video
    file read at its frame rate."""
    live = run.add_argument_group("live input (instead of LEFT [RIGHT]; runs --schedule online)")
    live.add_argument(
        "--left-camera", metavar="DEVICE", help="left camera: an index such as 0, a stream URL or a video file"
    )
    live.add_argument("--right-camera", metavar="DEVICE", help="right camera, as --left-camera")
    live.add_argument("--sbs-camera", metavar="DEVICE", help="one side-by-side camera (left | right in each frame)")
    live.add_argument(
        "--no-drop", action="store_true",
        help="keep every frame (default: when the model falls behind, only the newest frame waits; the others "
        "are dropped and counted)",
    )
    live.add_argument(
        "--max-frames", type=positive_integer, metavar="N", help="stop after N frames (default: at the end, or Ctrl-C)"
    )


def add_predict_many_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``predict-many``: a manifest, the options of ``predict``, the cluster's."""
    run.add_argument("manifest", metavar="MANIFEST", help="CSV with the header left,right,out, or a JSON list")
    add_prediction_options(run)
    add_cluster_options(run)
    run.set_defaults(command=predict_many)


def add_prediction_options(run: argparse.ArgumentParser) -> None:
    """The options that ``predict`` and ``predict-many`` share (all but the input and ``--out``)."""
    run.add_argument("--checkpoint", required=True, help=f"weights file or name ({', '.join(list_pretrained())})")
    formats = name_list(tuple(DISPARITY_SUFFIXES))
    run.add_argument("--format", action="extend", type=formats, help="npy (default), png16, pfm; may be repeated")
    run.add_argument("--depth", action="store_true", help="also write depth = focal * baseline / disparity")
    run.add_argument("--focal", type=positive_number, help="focal length in pixels at the input size")
    run.add_argument("--baseline", type=positive_number, help="stereo baseline (depth comes in its unit)")
    run.add_argument("--viz", action="extend", type=name_list(VISUALISATIONS), help="png, mp4 or png,mp4")
    run.add_argument("--viz-max", type=positive_number, help="top of the colour scale (default: first window)")
    run.add_argument("--viz-fps", type=positive_number, default=30.0, help="frame rate of viz.mp4 (default 30)")
    run.add_argument("--ply", type=frame_indices, metavar="FRAMES", help="point clouds of frames such as 0,10-12")
    run.add_argument("--resize", type=frame_size, metavar="HxW", help="run the network at this size")
    recommended = "the checkpoint's recommendation, else"
    run.add_argument("--window", type=int, help=f"frames processed together (default: {recommended} 20)")
    run.add_argument(
        "--overlap", type=int, help=f"frames shared by windows (stream; default: {recommended} max(1, window // 5))"
    )
    run.add_argument("--iters", type=even_iterations, help=f"refinement iterations (default: {recommended} 20)")
    run.add_argument("--schedule", choices=("stream", "official", "online"), help=f"default: {recommended} stream")
    run.add_argument(
        "--lookahead", type=non_negative_integer,
        help="online schedule: frames a frame waits for before its disparity is final (default 1; 0: causal)",
    )
    run.add_argument(
        "--warm-iters", type=non_negative_integer,
        help="online schedule: each push continues the frames it shares with the previous one for this many "
        "finest-scale iterations (0: refine every window through the whole cascade; docs/streaming.md)",
    )
    run.add_argument(
        "--flow", choices=registered_flow_backends(), help="default: the checkpoint's (raft for the authors')"
    )
    run.add_argument("--device", help="cpu, cuda, cuda:1, mps (default: CUDA, else MPS, else CPU)")
    run.add_argument(
        "--engine", choices=registered_engines(), default="pytorch",
        help="what runs the stereo network: pytorch (default) or onnxruntime (CPU, fp32; the [onnx] extra; the "
        "network is exported to ONNX once per --iters, into the cache folder: docs/export.md)",
    )
    run.add_argument(
        "--precision", choices=INFERENCE_PRECISIONS, default="fp32",
        help="fp32 (exact, default), bf16 (CPU, CUDA: 2.1x the frames/s of fp32 measured on an AMD EPYC with "
        "AVX-512 BF16, no AMX; a CPU without bf16 arithmetic runs fp32 instead), fp16 (CUDA, MPS), auto (bf16 "
        "where the device has bf16 arithmetic, else fp32)",
    )
    run.add_argument(
        "--carry-state", action=argparse.BooleanOptionalAction,
        help="carry the motion state between windows (stream schedule; default: the checkpoint's recommendation, else off)",
    )
    run.add_argument(
        "--threads", type=positive_integer,
        help="torch CPU threads (default: all cores for predict, --cpus-per-task for predict-many); the same "
        "count gives the same bits",
    )
    add_rectification_options(run)
    run.add_argument(
        "--rectify", choices=("auto",),
        help="auto: no calibration; estimate a rectification from the frames' matched features (relative depth only)",
    )
    run.add_argument(
        "--no-rectification-check", action="store_true",
        help="skip the check that stops input that is not rectified or looks swapped",
    )
    existing = run.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    existing.add_argument(
        "--resume", action="store_true", help="finish an interrupted run into --out, from where it stopped"
    )


def add_cluster_options(run: argparse.ArgumentParser) -> None:
    """Where and how ``predict-many`` runs (``bidastereo.distributed``)."""
    cluster = run.add_argument_group("cluster (Ray)")
    cluster.add_argument(
        "--ray-address", metavar="ADDRESS", help="cluster for ray.init(address=...) (default: a local instance, loopback only)"
    )
    cluster.add_argument("--cpus-per-task", type=positive_number, default=1.0, help="CPUs a worker holds (default 1)")
    cluster.add_argument(
        "--gpus-per-task", type=gpus_per_task, default=None, metavar="GPUS",
        help="GPUs (or a fraction) a worker holds (default auto: 1 where the cluster has GPUs and --device is cuda or "
        "unset, else 0)",
    )
    cluster.add_argument("--workers", type=positive_integer, help="workers, one model each (default: as many as fit)")
    cluster.add_argument(
        "--segment-frames", type=positive_integer, metavar="N", help="cut longer videos into segments of about N frames"
    )
    cluster.add_argument(
        "--max-retries", type=non_negative_integer, default=3, help="restarts of a worker that died, and retries of its task"
    )
    cluster.add_argument("--num-cpus", type=positive_integer, help="CPUs of the local instance (default: all)")
