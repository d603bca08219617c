"""The ``bidastereo`` command line (also ``python -m bidastereo``); see ``docs/cli.md``.

* ``predict``: disparity of a stereo video (two frame folders, two videos or one side-by-side
  video), streamed frame by frame into files, with optional depth, previews and point clouds;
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
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from . import __version__
from .errors import BiDAStereoError, CheckpointError, InputError
from .evaluation import FORMAT_SUFFIXES, find_sequences, json_numbers, metrics_table, score_sequence
from .flow import registered_flow_backends
from .hub import list_pretrained
from .io import AtomicFile, StereoFrameFolders, StereoReader, open_stereo
from .io.atomic import check_output_path
from .io.images import FrameSize, resize_frame
from .metrics import aggregate_metrics
from .model import StereoVideoModel, resolve_device
from .outputs import DISPARITY_SUFFIXES, VISUALISATIONS, ExistingPolicy, OutputOptions, PredictionWriter
from .schedule import Schedule, make_schedule
from .weights import convert_checkpoint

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
    options = output_options(arguments)
    plan = make_schedule(arguments.schedule, arguments.window, arguments.overlap)
    device = checked_device(arguments.device)
    checkpoint = checked_checkpoint(arguments.checkpoint)
    reader = open_stereo(arguments.left, arguments.right)
    names = reader.frame_names if isinstance(reader, StereoFrameFolders) else None
    input_size = first_frame_size(reader)
    if reader.frame_count is not None:
        check_point_cloud_frames(options.ply_frames, reader.frame_count)
    writer = PredictionWriter(
        Path(arguments.out),
        options,
        run_settings(arguments, options, plan, checkpoint),
        existing=existing_policy(arguments),
        scale_frames=plan.window_size,
    )
    writer.check(names)
    if arguments.resume and names is not None and writer.is_complete(names):
        print(f"every output exists already in '{arguments.out}'; nothing to do")
        return 0
    logger.info("input: %d x %d (HxW), %s frames", *input_size, reader.frame_count or "unknown number of")

    model = StereoVideoModel.from_pretrained(checkpoint, flow=arguments.flow, device=device, progress=True)
    left_images: dict[int, np.ndarray] = {}
    frames = model.stream(
        network_inputs(reader, arguments.resize, options.ply_frames, left_images),
        iters=arguments.iters,
        window=arguments.window,
        overlap=arguments.overlap,
        schedule=arguments.schedule,
    )
    start, count = time.perf_counter(), 0
    with writer, tqdm(total=reader.frame_count, unit="frame", desc="disparity", disable=None) as bar:
        for index, disparity in frames:
            writer.write(index, reader.frame_name(index), to_input_size(disparity, input_size).numpy(), left_images.pop(index, None))
            count += 1
            bar.update()
    check_point_cloud_frames(options.ply_frames, count)
    elapsed = max(time.perf_counter() - start, 1e-9)
    print(
        f"{count} frames in {elapsed:.1f} s ({count / elapsed:.2f} frames/s): wrote {writer.files_written} "
        f"files, kept {writer.files_kept} existing, in '{arguments.out}'"
    )
    return 0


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
    """``--checkpoint``: an existing file or a registered name (downloaded once, on purpose)."""
    if Path(value).expanduser().is_file():
        return value
    if value in list_pretrained():
        logger.info("checkpoint %r is downloaded into the cache unless it is there already", value)
        return value
    raise CheckpointError(
        f"--checkpoint {value!r} is neither an existing file nor a registered name ({', '.join(list_pretrained())})"
    )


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
    arguments: argparse.Namespace, options: OutputOptions, plan: Schedule, checkpoint: str
) -> dict[str, object]:
    """Everything that determines the output values; ``--resume`` requires the same."""
    checkpoint_path = Path(checkpoint).expanduser()
    return {
        "bidastereo": __version__,
        "left": str(Path(arguments.left).resolve()),
        "right": str(Path(arguments.right).resolve()) if arguments.right is not None else None,
        "checkpoint": str(checkpoint_path.resolve()) if checkpoint_path.is_file() else checkpoint,
        "resize": list(arguments.resize) if arguments.resize else None,
        "iters": arguments.iters,
        "window": plan.window_size,
        "overlap": getattr(plan, "overlap", None),
        "schedule": plan.name,
        "flow": arguments.flow,
        "device": str(resolve_device(arguments.device)),  # float results differ between devices
        "focal": options.focal,
        "baseline": options.baseline,
        "viz_max": options.viz_max,
    }


def network_inputs(
    reader: StereoReader, size: FrameSize | None, keep: frozenset[int], kept: dict[int, np.ndarray]
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The reader's pairs at the network's size; input-size left frames in ``keep`` go to ``kept``."""
    for index, (left, right) in enumerate(reader):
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
def evaluate(arguments: argparse.Namespace) -> int:
    """``bidastereo evaluate``: EPE and temporal EPE of predicted files against ground truth."""
    if arguments.json is not None:
        check_output_path(Path(arguments.json), overwrite=arguments.overwrite)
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
    frames = sum(count for _, count, _ in rows)
    overall = aggregate_metrics([metrics for _, _, metrics in rows], weights=[count for _, count, _ in rows])
    total_row = [("all (frame-weighted)", frames, overall)] if len(rows) > 1 else []
    print(metrics_table(rows + total_row))
    if arguments.json is not None:
        report = {
            "pred": str(arguments.pred),
            "gt": str(arguments.gt),
            "strict": arguments.strict,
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
    convert = commands.add_parser("convert-weights", parents=[common], help="save a checkpoint as .safetensors")
    convert.add_argument("source", metavar="IN", help="checkpoint (.pth, .pt, .safetensors)")
    convert.add_argument("destination", metavar="OUT", help="output .safetensors file")
    convert.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    convert.set_defaults(command=convert_weights)
    add_evaluate_arguments(commands.add_parser("evaluate", parents=[common], help="metrics against ground truth"))
    return parser


def add_predict_arguments(run: argparse.ArgumentParser) -> None:
    """The options of ``predict``."""
    run.add_argument("left", help="left frame folder, left video, or a side-by-side video")
    run.add_argument("right", nargs="?", help="right frame folder or right video (none for side-by-side)")
    run.add_argument("--checkpoint", required=True, help=f"weights file or name ({', '.join(list_pretrained())})")
    run.add_argument("--out", required=True, metavar="DIR", help="output folder")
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
    run.add_argument("--window", type=int, default=20, help="frames processed together (default 20)")
    run.add_argument("--overlap", type=int, help="frames shared by windows (stream; default max(1, window // 5))")
    run.add_argument("--iters", type=even_iterations, default=20, help="refinement iterations (default 20)")
    run.add_argument("--schedule", choices=("stream", "official"), default="stream", help="default stream")
    run.add_argument("--flow", choices=registered_flow_backends(), default="raft", help="default raft")
    run.add_argument("--device", help="cpu, cuda, cuda:1, mps (default: CUDA, else MPS, else CPU)")
    existing = run.add_mutually_exclusive_group()
    existing.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    existing.add_argument("--resume", action="store_true", help="finish an interrupted run into --out")
    run.set_defaults(command=predict)


def add_evaluate_arguments(score: argparse.ArgumentParser) -> None:
    """The options of ``evaluate``."""
    score.add_argument("--pred", required=True, metavar="DIR", help="predictions (or a predict --out folder)")
    score.add_argument("--gt", required=True, metavar="DIR", help="ground truth (or one subfolder per sequence)")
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
