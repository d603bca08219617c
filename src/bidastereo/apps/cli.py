"""The ``bidastereo`` command line (also ``python -m bidastereo``); see ``docs/cli.md``.

* ``predict``: disparity of a stereo video (two frame folders, two videos or one side-by-side
  video), streamed frame by frame into files, with optional depth, previews and point clouds;
* ``predict-many``: ``predict`` for every job of a manifest, on a Ray cluster;
* ``convert-weights``: check a checkpoint and save it as ``.safetensors``;
* ``evaluate``: the paper's metrics of predicted disparity files against ground truth, or the
  no-ground-truth scores (flow consistency, photometric error) on the stereo frames;
* ``demo``: the quick-start synthetic clip, predicted with ``bidastereo-compact``, scored and pictured (offline);
* ``synth``: a procedural stereo clip with exact ground truth;
* ``train``: train or fine-tune the stereo network in a run folder (resumable).
* ``adapt``: fine-tune a checkpoint on the user's own stereo footage, without ground truth (resumable; ``docs/adaptation.md``).
* ``rectify``: rectify stereo frames with a calibration file (``docs/calibration.md``);
* ``export-onnx``: one window of a checkpoint's stereo network as an ONNX graph (``docs/export.md``).

Every option and input is checked before the model is built, and a bad one ends the command
with one line ``bidastereo: error: <message>`` on stderr and exit status 2 (no traceback);
Ctrl-C exits with 130. Diagnostics go through :mod:`logging` (``-v``), results to stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import get_args

import torch

from .. import __version__
from ..export.engine import ENGINES
from ..errors import BiDAStereoError, InputError, OutputExistsError
from ..training.evaluation import (
    FORMAT_SUFFIXES,
    FRAME_METRIC_COLUMNS,
    find_frame_sequences,
    find_sequences,
    json_numbers,
    metrics_table,
    score_frame_sequence,
    score_sequence,
)
from ..flow import registered_flow_backends
from ..hub import list_pretrained
from ..io import AtomicFile
from ..atomic import check_output_path
from ..io.ground_truth import DisparityFormat
from ..io.images import FrameSize
from .jobs import NetworkSettings, OutputOptions, PredictionJob, prepare_prediction, run_prediction
from ..metrics import DEFAULT_MAX_FB_ERROR, DEFAULT_RELATIVE_FB_ERROR, aggregate_metrics
from ..model import resolve_device
from .outputs import DISPARITY_SUFFIXES, VISUALISATIONS
from ..precision import INFERENCE_PRECISIONS, PRECISIONS
from ..training.recipes import RECIPES
from ..weights import convert_checkpoint

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------------- argument types
def frame_size(text: str) -> FrameSize:
    """``"480x640"`` -> ``(480, 640)``."""
    match = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if match is None or 0 in (int(match[1]), int(match[2])):
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH in pixels, such as 480x640, got {text!r}")
    return int(match[1]), int(match[2])


def name_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A parser of comma-separated names from ``choices``."""

    def parse(text: str) -> list[str]:
        names = [name.strip() for name in text.split(",") if name.strip()]
        unknown = [name for name in names if name not in choices]
        if unknown or not names:
            raise argparse.ArgumentTypeError(f"invalid choice {text!r} (choose from {', '.join(choices)})")
        return names

    return parse


def frame_indices(text: str) -> list[int]:
    """``"0,4,10-12"`` -> ``[0, 4, 10, 11, 12]``."""
    indices: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", part.strip())
        if match is None or (match[2] is not None and int(match[2]) < int(match[1])):
            raise argparse.ArgumentTypeError(f"expected frame indices such as 0,4,10-12, got {text!r}")
        indices += range(int(match[1]), int(match[2] or match[1]) + 1)
    return indices


def positive_number(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def even_iterations(text: str) -> int:
    """An even integer >= 2 (half of the iterations run at 1/16 and 1/8 resolution)."""
    if not re.fullmatch(r"\d+", text) or int(text) < 2 or int(text) % 2:
        raise argparse.ArgumentTypeError(f"expected an even integer >= 2, got {text!r}")
    return int(text)


def progress_bar_wanted() -> bool:
    """A progress bar on a terminal only: in a log file or a pipe its redraws are noise around the one
    line that matters (an error, a summary)."""
    return sys.stderr.isatty()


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
    from .live import LiveJob, camera_source, run_live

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


def calibration_files(files: list[str] | None) -> list[str]:
    """``--calibration``'s one file or pair of files (none: ``[]``)."""
    if files is not None and len(files) > 2:
        raise InputError(
            f"--calibration takes one file or a pair (intrinsics + extrinsics, left + right camera_info), got "
            f"{len(files)}: {' '.join(files)}; put --calibration after the inputs"
        )
    return files or []


def predict_many(arguments: argparse.Namespace) -> int:
    """``bidastereo predict-many``: ``predict`` for every job of a manifest, on a Ray cluster;
    exit status 1 when a job failed (``docs/distributed.md``)."""
    from .distributed import ClusterOptions, read_manifest, run_jobs, summary_table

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
    print(summary_table(results))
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


# --------------------------------------------------------------------------------- rectify
def rectify(arguments: argparse.Namespace) -> int:
    """``bidastereo rectify``: the rectified frames (``OUT/left``, ``OUT/right``, PNG, named as the
    outputs of ``predict``) and the rectified rig's calibration (``OUT/calibration.yml``)."""
    from ..geometry.calibration import write_calibration
    from ..io import open_stereo, write_rgb_png

    files = calibration_files(arguments.calibration)
    reader = open_stereo(
        arguments.left, arguments.right, calibration=files[0] if len(files) == 1 else tuple(files), alpha=arguments.alpha
    )
    out = Path(arguments.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out '{out}' is a file, not a folder")
    present = [path for path in (out / "calibration.yml",) if path.exists()]
    present += [path for side in ("left", "right") if (out / side).is_dir() for path in sorted((out / side).iterdir())]
    if present and not arguments.overwrite:
        raise OutputExistsError(
            f"'{out}' holds outputs of an earlier run ({len(present)} files, e.g. '{present[0]}'); pass --overwrite "
            "to replace them"
        )
    for side in ("left", "right"):
        (out / side).mkdir(parents=True, exist_ok=True)
    count = 0
    for index, (left, right) in enumerate(reader):
        name = reader.frame_name(index)
        write_rgb_png(out / "left" / f"{name}.png", left, overwrite=arguments.overwrite)
        write_rgb_png(out / "right" / f"{name}.png", right, overwrite=arguments.overwrite)
        count += 1
    rectified = reader.rectification.calibration
    write_calibration(out / "calibration.yml", rectified, overwrite=arguments.overwrite)
    geometry = reader.rectification.geometry
    print(
        f"wrote {count} rectified pairs and calibration.yml in '{out}' (rectified focal length {geometry.focal_px:.2f} "
        f"px, baseline {geometry.baseline:.4g} {geometry.unit or '(the unit of T)'})"
    )
    return 0


# --------------------------------------------------------------------------------- convert-weights
def convert_weights(arguments: argparse.Namespace) -> int:
    """``bidastereo convert-weights``: check a checkpoint and save it as ``.safetensors``."""
    destination = Path(arguments.destination)
    convert_checkpoint(arguments.source, destination, overwrite=arguments.overwrite)
    print(f"wrote '{destination}'")
    return 0


# --------------------------------------------------------------------------------- export-onnx
def export_onnx_command(arguments: argparse.Namespace) -> int:
    """``bidastereo export-onnx``: one window of a checkpoint's stereo network as an ONNX graph."""
    from ..export import export_onnx
    from ..model import StereoVideoModel

    destination = Path(arguments.destination)
    check_output_path(destination, overwrite=arguments.overwrite)
    height, width = arguments.size
    model = StereoVideoModel.from_pretrained(arguments.checkpoint, device="cpu")
    exported = export_onnx(
        model, destination, frames=arguments.frames, height=height, width=width, iters=arguments.iters,
        opset=arguments.opset, dynamic=not arguments.static, overwrite=arguments.overwrite,
    )  # fmt: skip
    metadata = exported.metadata
    padded = "x".join(str(side) for side in metadata["padded_size"])
    axes = "dynamic" if metadata["dynamic_frames"] and metadata["dynamic_size"] else "static"
    print(
        f"wrote '{destination}': {exported.bytes / 1e6:.1f} MB, {metadata['iters']} iterations, traced on "
        f"{metadata['frames']} frames padded to {padded}, {axes} axes (windows of >= {metadata['min_frames']} "
        f"frames), opset {metadata['opset']}, in {exported.seconds:.0f} s"
    )
    return 0


# --------------------------------------------------------------------------------- evaluate
FRAME_SCORES_LEGEND = (
    "(consist: mean |d[t+1](x + f) - d[t](x)| in px along the left view's flow; "
    "photo: mean |right(x - d) - left(x)| in grey levels; used%: % of pixels scored)"
)


def evaluate(arguments: argparse.Namespace) -> int:
    """``bidastereo evaluate``: EPE and temporal EPE of predicted files against ground truth (``--gt``),
    or, without ground truth, their flow consistency and photometric error on the frames (``--left``)."""
    check_evaluate_options(arguments)
    if arguments.json is not None:
        check_output_path(Path(arguments.json), overwrite=arguments.overwrite)
    if arguments.gt is None:
        return evaluate_on_frames(arguments)
    sequences = find_sequences(
        Path(arguments.pred),
        Path(arguments.gt),
        Path(arguments.mask) if arguments.mask is not None else None,
        prediction_format=arguments.pred_format,
        ground_truth_format=arguments.gt_format,
    )
    rows = [
        (sequence.name, len(sequence.predictions), score_sequence(sequence, strict=arguments.strict))
        for sequence in sequences
    ]
    header = {"pred": str(arguments.pred), "gt": str(arguments.gt), "strict": arguments.strict}
    return report_scores(arguments, rows, header)


def check_evaluate_options(arguments: argparse.Namespace) -> None:
    """``--gt`` and its options, or ``--left``/``--right``: one of the two ways, not a mix."""
    if arguments.gt is not None:
        frames = [option for option in ("left", "right") if getattr(arguments, option) is not None]
        if frames:
            raise InputError(
                " and ".join(f"--{option}" for option in frames) + " are for scores without ground truth; "
                "leave them out with --gt"
            )
        return
    if arguments.left is None:
        raise InputError(
            "pass --gt DIR to score against ground truth, or --left and --right (the stereo frames) "
            "to score without it"
        )
    truth_only = [
        option
        for option, used in (
            ("--gt-format", arguments.gt_format is not None),
            ("--mask", arguments.mask is not None),
            ("--strict", arguments.strict),
        )
        if used
    ]
    if truth_only:
        raise InputError(f"{', '.join(truth_only)} apply to ground truth and need --gt")


def evaluate_on_frames(arguments: argparse.Namespace) -> int:
    """``evaluate`` without ground truth: flow consistency and photometric error of each sequence."""
    right = Path(arguments.right) if arguments.right is not None else None
    sequences = find_frame_sequences(
        Path(arguments.pred), Path(arguments.left), right, prediction_format=arguments.pred_format
    )
    rows = []
    for sequence in sequences:
        logger.info("scoring %s (%d frames)", sequence.name, len(sequence.predictions))
        rows.append((sequence.name, len(sequence.predictions), score_frame_sequence(sequence)))
    header = {
        "pred": str(arguments.pred),
        "left": str(arguments.left),
        "right": str(arguments.right) if arguments.right is not None else None,
        "consistency": {
            "flow": "OpenCV DIS, preset medium, left view, full resolution",
            "max_fb_error": DEFAULT_MAX_FB_ERROR,
            "relative_fb_error": DEFAULT_RELATIVE_FB_ERROR,
        },
    }
    return report_scores(arguments, rows, header, columns=FRAME_METRIC_COLUMNS, legend=FRAME_SCORES_LEGEND)


def report_scores(
    arguments: argparse.Namespace,
    rows: list[tuple[str, int, dict[str, float]]],
    header: dict[str, object],
    **table: object,
) -> int:
    """Print the table of ``rows`` (and a frame-weighted ``all`` row); write ``--json`` if asked."""
    frames = sum(count for _, count, _ in rows)
    overall = aggregate_metrics([metrics for _, _, metrics in rows], weights=[count for _, count, _ in rows])
    total_row = [("all (frame-weighted)", frames, overall)] if len(rows) > 1 else []
    print(metrics_table(rows + total_row, **table))
    if arguments.json is not None:
        report = {
            **header,
            "sequences": [
                {"name": name, "frames": count, "metrics": json_numbers(metrics)} for name, count, metrics in rows
            ],
            "aggregate": {"frames": frames, "metrics": json_numbers(overall)},
        }
        with AtomicFile(arguments.json, overwrite=arguments.overwrite) as output:
            output.temporary_path.write_text(
                json.dumps(report, indent=2, allow_nan=False) + "\n", encoding="utf-8"
            )
        logger.info("wrote %s", arguments.json)
    return 0


# --------------------------------------------------------------------------------- demo
def demo(arguments: argparse.Namespace) -> int:
    """``bidastereo demo``: the whole main job offline, on the embedded default (``bidastereo-compact``):
    write the quick-start synthetic clip, predict it, score it against its exact ground truth,
    and write a picture (left frame, ground truth, prediction)."""
    import numpy as np

    from ..io import colorize_disparity, write_rgb_png
    from ..metrics import sequence_metrics
    from ..training.synthetic import QUICK_START, generate_clip, save_clip

    out = Path(arguments.out)
    clip = generate_clip(0, QUICK_START)
    save_clip(clip, out / "clip", overwrite=arguments.overwrite)
    job = PredictionJob(
        out / "clip" / "left", out / "clip" / "right", out / "prediction", "bidastereo-compact",
        outputs=OutputOptions(visualisations=("png",)), network=NetworkSettings(device=arguments.device),
        existing="overwrite" if arguments.overwrite else "refuse", threads=arguments.threads,
    )  # fmt: skip
    report = run_prediction(job, progress=progress_bar_wanted())
    disparity = np.stack([np.load(path) for path in sorted((out / "prediction" / "disparity").glob("frame_*.npy"))])
    scores = sequence_metrics(disparity, clip.disparity, clip.visible)
    middle = len(disparity) // 2
    top = float(clip.disparity[middle].max())
    picture = np.concatenate(
        [clip.left[middle], colorize_disparity(clip.disparity[middle], top), colorize_disparity(disparity[middle], top)],
        axis=1,
    )
    write_rgb_png(out / "demo.png", picture, overwrite=arguments.overwrite)
    print(
        f"{report.frames_written} frames of {QUICK_START.width}x{QUICK_START.height} in {report.seconds:.1f} s; "
        f"EPE {scores['epe_mean']:.3f} px, TEPE {scores['temp_epe_mean']:.3f} px on visible pixels; "
        f"'{out / 'demo.png'}' shows frame {middle}: left, ground truth, prediction"
    )
    return 0


def add_demo_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``demo``."""
    run.add_argument("out", metavar="OUT", nargs="?", default="bidastereo-demo", help="folder (default bidastereo-demo)")
    run.add_argument("--device", help="cpu, cuda, mps (default: CUDA, else MPS, else CPU)")
    run.add_argument("--threads", type=positive_integer, help="torch CPU threads (default: all cores)")
    run.add_argument("--overwrite", action="store_true", help="replace an earlier demo in OUT")
    run.set_defaults(command=demo)


# --------------------------------------------------------------------------------- synth and train
def synth(arguments: argparse.Namespace) -> int:
    """Write a procedural clip with its exact ground truth (``bidastereo.synthetic``)."""
    from ..training.synthetic import SceneOptions, generate_clip, save_clip

    height, width = arguments.size
    options = SceneOptions(height=height, width=width, frames=arguments.frames)
    save_clip(generate_clip(arguments.seed, options), arguments.out, overwrite=arguments.overwrite)
    print(f"wrote {arguments.frames} frames of {width}x{height} (seed {arguments.seed}) to {arguments.out}: left/ right/ disparity/ occluded/")
    return 0


#: ``train`` options that map one to one onto :class:`~bidastereo.training.Recipe` fields.
RECIPE_OPTIONS = (
    "config", "steps", "batch_size", "frames", "iters", "learning_rate", "precision", "stream_training",
    "overlap", "seed", "data", "data_format", "init", "flow", "validate_every", "checkpoint_every",
    "edge_weight", "temporal_weight",
)


def train(arguments: argparse.Namespace) -> int:
    """Train (or resume, or fine-tune) in a run folder; optionally export the weights at the end."""
    from dataclasses import asdict

    from ..training import Recipe, Trainer, export_weights

    base = RECIPES[arguments.recipe]
    changes = {name: getattr(arguments, name) for name in RECIPE_OPTIONS if getattr(arguments, name) is not None}
    if arguments.size is not None:
        changes["height"], changes["width"] = arguments.size
    recipe = Recipe(**{**asdict(base), **changes})
    card = _export_card(arguments.export_metadata)  # a bad card fails now, not after hours of training
    if arguments.export_now and not arguments.export:
        raise InputError("--export-now needs --export OUT.safetensors")
    if arguments.export:
        if recipe.flow == "raft":
            raise InputError("--export writes checkpoints without RAFT, so a model trained with flow 'raft' cannot be "
                             "exported; its weights stay in RUN/checkpoint.pt (train with --flow dis to export)")
        check_output_path(Path(arguments.export), overwrite=arguments.overwrite)
    if arguments.threads:
        torch.set_num_threads(arguments.threads)
    trainer = Trainer(recipe, arguments.run, device=resolve_device(arguments.device or "cpu"))
    if trainer.state.step:
        print(f"resuming {arguments.run} at step {trainer.state.step} of {recipe.steps}", file=sys.stderr)
    if not arguments.export_now:
        trainer.run(progress=not arguments.no_progress)
    state = trainer.state
    print(f"step {state.step} of {recipe.steps}; best validation EPE {state.best_validation_epe:.3f} px; "
          f"{state.elapsed_seconds / 3600:.2f} h of training in {arguments.run}")
    if arguments.export:
        recommended = card.pop("recommended", None)
        path = export_weights(trainer, arguments.export, recommended=recommended, metadata=card, overwrite=arguments.overwrite)
        print(f"exported fp16 weights to {path}")
    return 0


def _export_card(path: str | None) -> dict:
    """The ``--export-metadata`` JSON object: ``recommended`` settings and measured quality (or ``{}``)."""
    if path is None:
        return {}
    try:
        card = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"--export-metadata {path!r} is not a readable JSON file: {error}") from None
    if not isinstance(card, dict):
        raise InputError(f"--export-metadata {path!r} must hold a JSON object")
    return card


# --------------------------------------------------------------------------------- adapt
def adapt(arguments: argparse.Namespace) -> int:
    """``bidastereo adapt``: fine-tune a checkpoint on unlabeled stereo footage and write the
    adapted weights, with a card, atomically (docs/adaptation.md)."""
    import shutil

    from ..adaptation import AdaptOptions
    from ..io import open_stereo
    from ..model import StereoVideoModel
    from ..training.loop import CHECKPOINT_NAME

    out = Path(arguments.out)
    if out.suffix.lower() != ".safetensors":
        raise InputError(f"--out '{out}' must be a .safetensors file (the adapted weights)")
    check_output_path(out, overwrite=arguments.overwrite)
    run_folder = Path(arguments.run_dir) if arguments.run_dir else out.with_name(out.name + ".run")
    options = AdaptOptions(**{
        name: getattr(arguments, name) for name in ADAPT_OPTIONS if getattr(arguments, name) is not None
    } | ({"crop": tuple(arguments.crop)} if arguments.crop else {}))  # fmt: skip
    files = calibration_files(arguments.calibration)
    reader = open_stereo(
        arguments.left, arguments.right, calibration=(files[0] if len(files) == 1 else tuple(files)) if files else None,
        alpha=arguments.alpha,
    )  # fmt: skip
    if arguments.threads:
        torch.set_num_threads(arguments.threads)
    device = arguments.device or ("cuda" if torch.cuda.is_available() else "cpu")
    model = StereoVideoModel.from_pretrained(arguments.checkpoint, flow=arguments.flow, device=resolve_device(device))
    if model.flow.name == "raft":
        raise InputError(
            "the adapted file holds the stereo network only, without RAFT, so a model with flow 'raft' cannot be saved "
            "adapted; pass --flow dis"
        )
    if (run_folder / CHECKPOINT_NAME).exists():
        print(f"resuming the adaptation run in '{run_folder}'", file=sys.stderr)
    started = time.perf_counter()
    adapted = model.adapt(
        reader, steps=arguments.steps, minutes=arguments.minutes, options=options, folder=run_folder,
        progress=progress_bar_wanted() and not arguments.no_progress,
    )  # fmt: skip
    card = adapted.metadata["adaptation"]
    card["base_checkpoint"] = str(arguments.checkpoint)
    card["footage"]["names"] = [str(arguments.left)] + ([str(arguments.right)] if arguments.right else [])
    card["footage"]["calibration"] = files
    adapted.save(out, overwrite=arguments.overwrite)
    if not arguments.run_dir:
        shutil.rmtree(run_folder, ignore_errors=True)
    losses = card["losses"]
    first, last = (losses[0], losses[-1]) if losses else ({}, {})
    print(
        f"adapted '{arguments.checkpoint}' on {card['footage']['frames']} frames for {card['steps']} steps "
        f"({time.perf_counter() - started:.0f} s); photometric loss {first.get('photometric', math.nan):.4f} -> "
        f"{last.get('photometric', math.nan):.4f}; wrote '{out}' (use it with predict --checkpoint)"
    )
    return 0


#: ``AdaptOptions`` fields that ``bidastereo adapt`` sets from options of the same name.
ADAPT_OPTIONS = (
    "photometric", "proxy", "smoothness", "temporal", "anchor", "learning_rate", "frames", "iters", "seed", "precision",
    "max_frames", "max_disagreement",
)


def add_adapt_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``adapt``."""
    run.add_argument("left", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--checkpoint", required=True, help=f"weights to start from: a file or a name ({', '.join(list_pretrained())})")
    run.add_argument("--out", required=True, metavar="ADAPTED.safetensors", help="the adapted weights (written at the end)")
    limits = run.add_argument_group("length (default 200 steps; with both, the first reached ends it)")
    limits.add_argument("--steps", type=positive_integer, help="optimisation steps")
    limits.add_argument("--minutes", type=positive_number, help="minutes of training (over every session of a resumed run)")
    run.add_argument(
        "--run-dir", metavar="DIR",
        help="run folder: checkpoints every 25 steps, train.log; kept (default: OUT.run, removed once OUT is written)",
    )
    weights = run.add_argument_group("loss weights (docs/adaptation.md; defaults: AdaptOptions)")
    for name in ("photometric", "proxy", "smoothness", "temporal", "anchor"):
        weights.add_argument(f"--{name}", type=non_negative_number, metavar="W")
    run.add_argument("--learning-rate", type=positive_number, help="AdamW's constant learning rate (default 1e-4)")
    run.add_argument("--frames", type=positive_integer, help="frames of a training clip (default 5)")
    run.add_argument("--crop", type=frame_size, metavar="HxW", help="training crop, multiples of 32 (default: the checkpoint's training size)")
    run.add_argument("--iters", type=even_iterations, help="refinement iterations (default: the checkpoint's, else 8)")
    run.add_argument("--seed", type=int, help="crop seed (default 0): the same seed and threads give the same file")
    run.add_argument("--precision", choices=PRECISIONS, help="autocast type (default fp32)")
    run.add_argument("--max-frames", type=positive_integer, help="frames read from the footage (default 300)")
    run.add_argument(
        "--max-disagreement", type=non_negative_number, metavar="SHARE",
        help="refuse footage where SGBM and the starting model differ by more than 3 px on more than this share of "
        "SGBM's confident pixels (default 0.3; 1: never; docs/adaptation.md)",
    )
    run.add_argument("--flow", choices=registered_flow_backends(), help="flow backend (default: the checkpoint's)")
    add_rectification_options(run)
    run.add_argument("--device", help="cpu, cuda, cuda:1 (default: CUDA, else CPU; not MPS)")
    run.add_argument("--threads", type=positive_integer, help="torch CPU threads")
    run.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(command=adapt)


def add_synth_arguments(make: argparse.ArgumentParser) -> None:
    make.add_argument("out", metavar="OUT", help="output folder (left/, right/, disparity/, occluded/)")
    make.add_argument("--frames", type=positive_integer, default=20, help="clip length (default 20)")
    make.add_argument("--size", type=frame_size, default=(256, 320), metavar="HxW", help="frame size (default 256x320)")
    make.add_argument("--seed", type=int, default=0, help="scene seed (default 0); the same seed gives the same clip")
    make.add_argument("--overwrite", action="store_true", help="replace existing files in OUT")
    make.set_defaults(command=synth)


def add_train_arguments(run: argparse.ArgumentParser) -> None:
    run.add_argument("run", metavar="RUN", help="run folder: checkpoint.pt, train.log, recipe.json; resumed if present")
    run.add_argument("--recipe", choices=tuple(RECIPES), default="compact",
                     help="starting recipe: compact (0.2.0's bidastereo-compact from scratch, default), compact-general "
                     "(fine-tuning those weights on data built to generalize), compact-general-stream[-2|-3] (the shipped "
                     "compact model's stream-training stretches), compact-stream (stream training from a finished compact "
                     "run; not part of a shipped model), fast and fast-2 to fast-7 (the fast model's stretches; "
                     "fast-6 adds the edge refinement and photo textures, fast-7 continues it), fast-6-ablation-both|textures|refinement "
                     "(its ablation, docs/training.md) or default (Recipe())")
    run.add_argument("--config", help="compact, fast, official (each optionally +refinement: with the edge refinement), "
                     "or a JSON file of BiDAStereoConfig.to_dict()")
    run.add_argument("--steps", type=positive_integer)
    run.add_argument("--batch-size", type=positive_integer)
    run.add_argument("--frames", type=positive_integer, help="frames per training window")
    run.add_argument("--size", type=frame_size, metavar="HxW", help="training crop, multiples of 32")
    run.add_argument("--iters", type=even_iterations, help="refinement iterations (as at inference)")
    run.add_argument("--learning-rate", type=positive_number)
    run.add_argument("--precision", choices=PRECISIONS, help="autocast type (bf16: CPU or CUDA)")
    run.add_argument("--stream-training", action="store_true", default=None,
                     help="two windows per clip, the second carrying the first's motion state")
    run.add_argument("--overlap", type=positive_integer, help="frames the two windows share (stream training)")
    run.add_argument("--edge-weight", type=non_negative_number,
                     help="extra loss weight of the pixels within 2 px of a depth edge (0: none)")
    run.add_argument("--temporal-weight", type=non_negative_number,
                     help="weight of the temporal loss, the paper's TEPE as a loss (0: none)")
    run.add_argument("--seed", type=int)
    run.add_argument("--data", help="synthetic (default), or a folder of sequences with left/ right/ disparity/")
    run.add_argument("--data-format", choices=get_args(DisparityFormat), help="disparity files of --data")
    run.add_argument("--init", help="checkpoint to fine-tune from (same configuration)")
    run.add_argument("--flow", choices=registered_flow_backends(), help="frozen flow backend (default dis)")
    run.add_argument("--validate-every", type=positive_integer)
    run.add_argument("--checkpoint-every", type=positive_integer)
    run.add_argument("--device", help="cpu (default), cuda, cuda:1 (not mps: PyTorch has no MPS backward of grid_sample)")
    run.add_argument("--threads", type=positive_integer, help="torch CPU threads")
    run.add_argument("--export", metavar="OUT.safetensors", help="when the run is complete, save its fp16 weights here")
    run.add_argument("--export-metadata", metavar="CARD.json",
                     help="JSON object merged into the export's metadata; its 'recommended' key sets the inference defaults")
    run.add_argument("--export-now", action="store_true",
                     help="export the run's weights as they are, without training further (a stretch of an unfinished run)")
    run.add_argument("--overwrite", action="store_true", help="replace the --export file if it exists")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(command=train)


def non_negative_number(text: str) -> float:
    """A finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def gpus_per_task(text: str) -> float | None:
    """``auto`` (``None``: ``bidastereo.distributed`` decides) or a number of GPUs >= 0."""
    if text == "auto":
        return None
    try:
        return non_negative_number(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected auto or a number >= 0, got {text!r}") from None


def non_negative_integer(text: str) -> int:
    """An integer >= 0."""
    if not re.fullmatch(r"\d+", text.strip()):
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def positive_integer(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


# --------------------------------------------------------------------------------- parser and main
def build_parser() -> argparse.ArgumentParser:
    """The ``bidastereo`` argument parser with its ten commands (the module's docstring lists them)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=0, help="diagnostics on stderr (-vv: more)")
    parser = argparse.ArgumentParser(
        prog="bidastereo", description="Temporally consistent disparity from stereo videos (BiDAStereo)."
    )
    parser.add_argument("--version", action="version", version=f"bidastereo {__version__}")
    commands = parser.add_subparsers(dest="command_name", required=True, metavar="COMMAND")
    add_predict_arguments(commands.add_parser("predict", parents=[common], help="disparity of a stereo video"))
    add_predict_many_arguments(
        commands.add_parser("predict-many", parents=[common], help="many videos, or long ones, on a Ray cluster")
    )
    convert = commands.add_parser("convert-weights", parents=[common], help="save a checkpoint as .safetensors")
    convert.add_argument("source", metavar="IN", help="checkpoint (.pth, .pt, .safetensors)")
    convert.add_argument("destination", metavar="OUT", help="output .safetensors file")
    convert.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    convert.set_defaults(command=convert_weights)
    add_evaluate_arguments(commands.add_parser("evaluate", parents=[common], help="metrics against ground truth"))
    add_demo_arguments(
        commands.add_parser("demo", parents=[common], help="synthetic clip, predict, score, picture: all offline")
    )
    add_synth_arguments(commands.add_parser("synth", parents=[common], help="a synthetic stereo clip with ground truth"))
    add_train_arguments(commands.add_parser("train", parents=[common], help="train or fine-tune the stereo network"))
    add_adapt_arguments(
        commands.add_parser("adapt", parents=[common], help="fine-tune a checkpoint on your own footage, no ground truth")
    )
    add_rectify_arguments(commands.add_parser("rectify", parents=[common], help="rectify frames with a calibration"))
    add_export_arguments(commands.add_parser("export-onnx", parents=[common], help="one network window as ONNX"))
    return parser


def add_export_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``export-onnx``."""
    run.add_argument("checkpoint", metavar="CHECKPOINT", help=f"weights file or name ({', '.join(list_pretrained())})")
    run.add_argument("destination", metavar="OUT", help="output .onnx file")
    run.add_argument("--frames", type=positive_integer, default=10, help="frames of the traced window (>= 3; default 10)")
    run.add_argument(
        "--size", type=frame_size, default=(256, 320), metavar="HxW",
        help="frame size the graph is traced at, before padding (default 256x320)",
    )
    run.add_argument(
        "--iters", type=even_iterations, help="refinement iterations in the graph (default: the checkpoint's, else 20)"
    )
    run.add_argument("--opset", type=positive_integer, default=18, help="ONNX opset (>= 16; default 18)")
    run.add_argument("--static", action="store_true", help="fix the window length and the size to the traced ones")
    run.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    run.set_defaults(command=export_onnx_command)


def add_rectification_options(run: argparse.ArgumentParser, *, required: bool = False) -> None:
    """``--calibration`` and ``--alpha`` (``predict``, ``predict-many``, ``rectify``)."""
    run.add_argument(
        "--calibration", nargs="+", metavar="FILE", required=required,
        help="rectify with this calibration: OpenCV YAML/XML/JSON (or intrinsics.yml extrinsics.yml), Kalibr "
        "camchain.yaml, ROS left.yaml right.yaml, Middlebury calib.txt (docs/calibration.md); after the inputs",
    )
    run.add_argument(
        "--alpha", type=float, default=0.0,
        help="OpenCV's free scaling of the rectified frames: 0 valid pixels only (default), 1 all pixels, -1 OpenCV's default",
    )


def add_rectify_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``rectify``."""
    run.add_argument("left", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--out", required=True, metavar="DIR", help="output folder: left/, right/, calibration.yml")
    add_rectification_options(run, required=True)
    run.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    run.set_defaults(command=rectify)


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
        "--engine", choices=ENGINES, default="pytorch",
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


def add_evaluate_arguments(score: argparse.ArgumentParser) -> None:
    """The options of ``evaluate``."""
    score.add_argument("--pred", required=True, metavar="DIR", help="predictions (or a predict --out folder)")
    score.add_argument("--gt", metavar="DIR", help="ground truth (or one subfolder per sequence)")
    score.add_argument(
        "--left",
        metavar="DIR_OR_VIDEO",
        help="without --gt: left frames (folder, video, side-by-side video, or one subfolder per sequence)",
    )
    score.add_argument("--right", metavar="DIR_OR_VIDEO", help="without --gt: right frames (none for side-by-side)")
    score.add_argument("--pred-format", choices=tuple(FORMAT_SUFFIXES), help="default: from the suffix")
    score.add_argument(
        "--gt-format", choices=tuple(FORMAT_SUFFIXES), help="default: from the suffix (.png: png16)"
    )
    score.add_argument("--mask", metavar="DIR", help="PNG masks like the ground truth; non-zero pixels left out")
    score.add_argument("--strict", action="store_true", help="divide by all valid pixels, not non-zero errors")
    score.add_argument("--json", metavar="OUT", help="also write the metrics to this JSON file")
    score.add_argument("--overwrite", action="store_true", help="replace the --json file if it exists")
    score.set_defaults(command=evaluate)


def configure_logging(verbosity: int) -> None:
    """Warnings by default, info with ``-v``, debug with ``-vv``; on stderr."""
    level = logging.WARNING if verbosity == 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(format="bidastereo: %(levelname)s: %(message)s", stream=sys.stderr)
    logging.getLogger("bidastereo").setLevel(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (2: bad usage or input, 130: interrupted)."""
    try:
        arguments = build_parser().parse_args(argv)
    except SystemExit as exit_request:  # argparse's --help, --version and usage errors
        return int(exit_request.code or 0)
    configure_logging(arguments.verbose)
    try:
        return arguments.command(arguments)
    except KeyboardInterrupt:
        print("bidastereo: interrupted; only complete files were kept", file=sys.stderr)
        return 130
    except (BiDAStereoError, OSError) as error:
        message = re.sub(r"\s*\n\s*", " ", str(error).strip()) or type(error).__name__
        hint = getattr(error, "cli_hint", None)
        print(f"bidastereo: error: {message}" + (f" (on the command line: {hint})" if hint else ""), file=sys.stderr)
        return 2
