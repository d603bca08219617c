"""The ``bidastereo`` command line (also ``python -m bidastereo``); see ``docs/cli.md``.

* ``predict``: disparity of a stereo video (two frame folders, two videos or one side-by-side
  video), streamed frame by frame into files, with optional depth, previews and point clouds;
* ``predict-many``: ``predict`` for every job of a manifest, on a Ray cluster;
* ``convert-weights``: check a checkpoint and save it as ``.safetensors``;
* ``evaluate``: the paper's metrics of predicted disparity files against ground truth.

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
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import get_args

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from . import __version__
from .errors import BiDAStereoError, CheckpointError, InputError
from .evaluation import (
    FORMAT_SUFFIXES,
    FRAME_METRIC_COLUMNS,
    find_frame_sequences,
    find_sequences,
    json_numbers,
    metrics_table,
    score_frame_sequence,
    score_sequence,
)
from .flow import registered_flow_backends
from .hub import PRETRAINED, list_pretrained, packaged_checkpoint
from .io import AtomicFile, StereoFrameFolders, StereoReader, open_stereo
from .io.atomic import check_output_path
from .io.frames import StereoPair
from .io.ground_truth import DisparityFormat
from .io.images import FrameSize, resize_frame
from .metrics import DEFAULT_MAX_FB_ERROR, DEFAULT_RELATIVE_FB_ERROR, aggregate_metrics
from .model import StereoVideoModel, resolve_device, resolve_settings
from .outputs import DISPARITY_SUFFIXES, VISUALISATIONS, ExistingPolicy, OutputOptions, PredictionWriter
from .precision import PRECISIONS, check_precision
from .schedule import Schedule, make_schedule
from .training import RECIPES
from .weights import TrainedMetadata, convert_checkpoint, read_trained_metadata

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


# --------------------------------------------------------------------------------- predict
def predict(arguments: argparse.Namespace) -> int:
    """``bidastereo predict``: write the disparity (and more) of every frame of a stereo video."""
    prepared = prepare_prediction(arguments)
    if arguments.resume and prepared.names is not None and prepared.writer.is_complete(prepared.names):
        print(f"every output exists already in '{arguments.out}'; nothing to do")
        return 0
    reader = prepared.reader
    logger.info("input: %d x %d (HxW), %s frames", *prepared.input_size, reader.frame_count or "unknown number of")

    model = load_model(prepared)
    start = time.perf_counter()
    with tqdm(total=reader.frame_count, unit="frame", desc="disparity", disable=None) as bar:
        count = write_predictions(prepared, model, progress=bar.update)
    check_point_cloud_frames(prepared.options.ply_frames, count)
    elapsed = max(time.perf_counter() - start, 1e-9)
    print(
        f"{count} frames in {elapsed:.1f} s ({count / elapsed:.2f} frames/s): wrote {prepared.writer.files_written} "
        f"files, kept {prepared.writer.files_kept} existing, in '{arguments.out}'"
    )
    return 0


@dataclass
class PreparedPrediction:
    """A checked ``predict`` run: everything :func:`prepare_prediction` decided before a model is built."""

    arguments: argparse.Namespace
    options: OutputOptions
    device: torch.device | None
    checkpoint: str
    schedule: Schedule
    network: dict[str, object]
    reader: StereoReader
    names: list[str] | None  # the left images' stems of frame folders; None for videos
    input_size: FrameSize
    writer: PredictionWriter


def prepare_prediction(
    arguments: argparse.Namespace, *, existing: ExistingPolicy | None = None, folder_ready: bool = False
) -> PreparedPrediction:
    """Check every option and input of ``predict`` and the output folder; builds and writes nothing.

    ``existing`` replaces the policy of ``--overwrite``/``--resume``; ``folder_ready``: another
    process prepared the output folder (``predict-many``, whose segments share it).
    """
    options = output_options(arguments)
    device = checked_device(arguments.device)
    checkpoint = checked_checkpoint(arguments.checkpoint)
    plan, network = network_settings(arguments, checkpoint_metadata(checkpoint))
    check_precision(network["precision"], resolve_device(arguments.device))
    reader = open_stereo(arguments.left, arguments.right)
    names = reader.frame_names if isinstance(reader, StereoFrameFolders) else None
    input_size = first_frame_size(reader)
    if reader.frame_count is not None:
        check_point_cloud_frames(options.ply_frames, reader.frame_count)
    writer = PredictionWriter(
        Path(arguments.out),
        options,
        run_settings(arguments, options, checkpoint, network),
        existing=existing or existing_policy(arguments),
        scale_frames=plan.window_size,
        folder_ready=folder_ready,
    )
    writer.check(names)
    return PreparedPrediction(arguments, options, device, checkpoint, plan, network, reader, names, input_size, writer)


def load_model(prepared: PreparedPrediction) -> StereoVideoModel:
    """The model of a prepared run (its checkpoint, flow backend and device)."""
    return StereoVideoModel.from_pretrained(
        prepared.checkpoint, flow=prepared.network["flow"], device=prepared.device, progress=True
    )


def write_predictions(
    prepared: PreparedPrediction,
    model: StereoVideoModel,
    *,
    start: int = 0,
    pairs: Iterable[StereoPair] | None = None,
    written: range | None = None,
    progress: Callable[[], object] | None = None,
) -> int:
    """Run the network over the input and write the files of its frames; returns the frames written.

    ``pairs`` (default: the reader's) are the input from frame ``start`` on; only frames in
    ``written`` (default: all) are written, the others being a segment's lead-in and tail
    (``bidastereo.distributed``). ``progress`` is called once per frame written.
    """
    arguments, options, network, writer = prepared.arguments, prepared.options, prepared.network, prepared.writer
    left_images: dict[int, np.ndarray] = {}
    frames = model.stream(  # every setting given, so the run uses exactly what predict.json records
        network_inputs(
            prepared.reader if pairs is None else pairs, arguments.resize, options.ply_frames, left_images, start
        ),
        iters=network["iters"],
        window=network["window"],
        overlap=network["overlap"],
        carry_state=network["carry_state"],
        schedule=network["schedule"],
        precision=network["precision"],
    )
    count = 0
    with writer:
        for index, disparity in frames:
            index += start
            left_image = left_images.pop(index, None)
            if written is not None and index not in written:
                if index >= written.stop:
                    break
                continue
            disparity = to_input_size(disparity, prepared.input_size).numpy()
            writer.write(index, prepared.reader.frame_name(index), disparity, left_image)
            count += 1
            if progress is not None:
                progress()
    return count


def predict_many(arguments: argparse.Namespace) -> int:
    """``bidastereo predict-many``: ``predict`` for every job of a manifest, on a Ray cluster;
    exit status 1 when a job failed (``docs/distributed.md``)."""
    from .distributed import read_manifest, run_jobs, summary_table

    jobs = read_manifest(arguments.manifest)
    start = time.perf_counter()
    results = run_jobs(jobs, arguments, progress=True)
    print(summary_table(results))
    print(f"in {time.perf_counter() - start:.1f} s")
    return 0 if all(result.ok for result in results) else 1


def output_options(arguments: argparse.Namespace) -> OutputOptions:
    """The files to write, from ``--format``, ``--depth``, ``--viz`` and ``--ply``."""
    visualisations = tuple(dict.fromkeys(arguments.viz or ()))
    ply_frames = frozenset(arguments.ply or ())
    needs_camera = arguments.depth or bool(ply_frames)
    if needs_camera and (arguments.focal is None or arguments.baseline is None):
        raise InputError("--depth and --ply need --focal (in pixels, at the input size) and --baseline")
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


def checked_device(name: str | None) -> torch.device | None:
    """``--device`` as a torch device (``None``: the model's default choice)."""
    return None if name is None else resolve_device(name)


def checked_checkpoint(value: str) -> str:
    """``--checkpoint``: an existing file or a registered name (packaged, or downloaded once, on purpose)."""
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


def network_settings(
    arguments: argparse.Namespace, trained: TrainedMetadata | None
) -> tuple[Schedule, dict[str, object]]:
    """The schedule and every network setting of the run: the options given, else the
    checkpoint's recommendation, else the library's defaults (``resolve_settings``)."""
    chosen = resolve_settings(
        trained.recommended if trained is not None else {},
        iters=arguments.iters,
        window=arguments.window,
        overlap=arguments.overlap,
        schedule=arguments.schedule,
    )
    plan = make_schedule(chosen["schedule"], chosen["window"], chosen["overlap"])
    return plan, {
        "iters": chosen["iters"],
        "window": plan.window_size,
        "overlap": getattr(plan, "overlap", None),
        "carry_state": chosen["carry_state"],
        "schedule": plan.name,
        "flow": arguments.flow or (trained.flow if trained is not None else "raft"),
        "precision": arguments.precision,
    }


def first_frame_size(reader: StereoReader) -> FrameSize:
    """Read the first pair (so that an unreadable input fails before any work) for its size."""
    with closing(iter(reader)) as pairs:
        pair = next(pairs, None)
    if pair is None:
        raise InputError("the stereo input has no frames")
    return pair[0].shape[0], pair[0].shape[1]


def check_point_cloud_frames(frames: frozenset[int], frame_count: int) -> None:
    """Every ``--ply`` index must name a frame of the input."""
    outside = sorted(index for index in frames if index >= frame_count)
    if outside:
        raise InputError(
            f"--ply asks for frame {outside[0]}, but the input has {frame_count} frames (0 to {frame_count - 1})"
        )


def existing_policy(arguments: argparse.Namespace) -> ExistingPolicy:
    """What ``--overwrite`` / ``--resume`` say about existing output files."""
    return "overwrite" if arguments.overwrite else "keep" if arguments.resume else "refuse"


def run_settings(
    arguments: argparse.Namespace, options: OutputOptions, checkpoint: str, network: dict[str, object]
) -> dict[str, object]:
    """Everything that determines the output values, as used; ``--resume`` requires the same."""
    checkpoint_path = Path(checkpoint).expanduser()
    return {
        "bidastereo": __version__,
        "left": str(Path(arguments.left).resolve()),
        "right": str(Path(arguments.right).resolve()) if arguments.right is not None else None,
        "checkpoint": str(checkpoint_path.resolve()) if checkpoint_path.is_file() else checkpoint,
        "resize": list(arguments.resize) if arguments.resize else None,
        "iters": network["iters"],
        "window": network["window"],
        "overlap": network["overlap"],
        "carry_state": network["carry_state"],
        "schedule": network["schedule"],
        "flow": network["flow"],
        "precision": network["precision"],
        "device": str(resolve_device(arguments.device)),  # float results differ between devices
        "focal": options.focal,
        "baseline": options.baseline,
        "viz_max": options.viz_max,
    } | (
        # predict-many's segments restart the carried motion state, which changes the values
        {"segment_frames": arguments.segment_frames}
        if network["carry_state"] and getattr(arguments, "segment_frames", None)
        else {}
    )


def network_inputs(
    pairs: Iterable[StereoPair],
    size: FrameSize | None,
    keep: frozenset[int],
    kept: dict[int, np.ndarray],
    start: int = 0,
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
    resized = torch.nn.functional.interpolate(
        disparity[None, None], size=size, mode="bilinear", align_corners=False
    )
    return resized[0, 0] * (size[1] / width)


# --------------------------------------------------------------------------------- convert-weights
def convert_weights(arguments: argparse.Namespace) -> int:
    """``bidastereo convert-weights``: check a checkpoint and save it as ``.safetensors``."""
    destination = Path(arguments.destination)
    convert_checkpoint(arguments.source, destination, overwrite=arguments.overwrite)
    print(f"wrote '{destination}'")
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


# --------------------------------------------------------------------------------- synth and train
def synth(arguments: argparse.Namespace) -> int:
    """Write a procedural clip with its exact ground truth (``bidastereo.synthetic``)."""
    from .synthetic import SceneOptions, generate_clip, save_clip

    height, width = arguments.size
    options = SceneOptions(height=height, width=width, frames=arguments.frames)
    save_clip(generate_clip(arguments.seed, options), arguments.out, overwrite=arguments.overwrite)
    print(f"wrote {arguments.frames} frames of {width}x{height} (seed {arguments.seed}) to {arguments.out}: left/ right/ disparity/ occluded/")
    return 0


#: ``train`` options that map one to one onto :class:`~bidastereo.training.Recipe` fields.
RECIPE_OPTIONS = (
    "config", "steps", "batch_size", "frames", "iters", "learning_rate", "precision", "stream_training",
    "overlap", "seed", "data", "data_format", "init", "flow", "validate_every", "checkpoint_every",
)


def train(arguments: argparse.Namespace) -> int:
    """Train (or resume, or fine-tune) in a run folder; optionally export the weights at the end."""
    from dataclasses import asdict

    from .training import Recipe, Trainer, export_weights

    base = RECIPES[arguments.recipe]
    changes = {name: getattr(arguments, name) for name in RECIPE_OPTIONS if getattr(arguments, name) is not None}
    if arguments.size is not None:
        changes["height"], changes["width"] = arguments.size
    recipe = Recipe(**{**asdict(base), **changes})
    card = _export_card(arguments.export_metadata)  # a bad card fails now, not after hours of training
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
                     help="starting recipe: compact (stage 1 of the shipped model, default), compact-stream "
                     "(its stage 2) or default (Recipe())")
    run.add_argument("--config", help="compact, official, or a JSON file of BiDAStereoConfig.to_dict()")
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
    run.add_argument("--seed", type=int)
    run.add_argument("--data", help="synthetic (default), or a folder of sequences with left/ right/ disparity/")
    run.add_argument("--data-format", choices=get_args(DisparityFormat), help="disparity files of --data")
    run.add_argument("--init", help="checkpoint to fine-tune from (same configuration)")
    run.add_argument("--flow", choices=registered_flow_backends(), help="frozen flow backend (default dis)")
    run.add_argument("--validate-every", type=positive_integer)
    run.add_argument("--checkpoint-every", type=positive_integer)
    run.add_argument("--device", help="cpu (default), cuda, cuda:1, mps")
    run.add_argument("--threads", type=positive_integer, help="torch CPU threads")
    run.add_argument("--export", metavar="OUT.safetensors", help="when the run is complete, save its fp16 weights here")
    run.add_argument("--export-metadata", metavar="CARD.json",
                     help="JSON object merged into the export's metadata; its 'recommended' key sets the inference defaults")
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
    """The ``bidastereo`` argument parser with its three commands."""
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
    add_synth_arguments(commands.add_parser("synth", parents=[common], help="a synthetic stereo clip with ground truth"))
    add_train_arguments(commands.add_parser("train", parents=[common], help="train or fine-tune the stereo network"))
    return parser


def add_predict_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``predict``."""
    run.add_argument("left", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_prediction_options(run)
    run.set_defaults(command=predict)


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
    run.add_argument("--schedule", choices=("stream", "official"), help=f"default: {recommended} stream")
    run.add_argument(
        "--flow", choices=registered_flow_backends(), help="default: the checkpoint's (raft for the authors')"
    )
    run.add_argument("--device", help="cpu, cuda, cuda:1, mps (default: CUDA, else MPS, else CPU)")
    run.add_argument(
        "--precision", choices=PRECISIONS, default="fp32",
        help="fp32 (exact, default), bf16 (CPU, CUDA: about 2x faster on CPUs with AVX-512 BF16), fp16 (CUDA, MPS)",
    )
    existing = run.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    existing.add_argument("--resume", action="store_true", help="finish an interrupted run into --out")


def add_cluster_options(run: argparse.ArgumentParser) -> None:
    """Where and how ``predict-many`` runs (``bidastereo.distributed``)."""
    cluster = run.add_argument_group("cluster (Ray)")
    cluster.add_argument(
        "--ray-address", metavar="ADDRESS", help="cluster for ray.init(address=...) (default: a local instance, loopback only)"
    )
    cluster.add_argument("--cpus-per-task", type=positive_number, default=1.0, help="CPUs a worker holds (default 1)")
    cluster.add_argument("--gpus-per-task", type=non_negative_number, default=0.0, help="GPUs (or a fraction) a worker holds")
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
        print(f"bidastereo: error: {message}", file=sys.stderr)
        return 2
