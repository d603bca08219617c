"""``bidastereo evaluate`` (scores of predicted files, against ground truth or on the stereo
frames) and ``bidastereo demo`` (the quick-start clip predicted, scored and pictured, offline).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ...atomic import check_output_path
from ...errors import InputError
from ...io import AtomicFile
from ...metrics import DEFAULT_MAX_FB_ERROR, DEFAULT_RELATIVE_FB_ERROR, aggregate_metrics
from ...training.evaluation import (
    FORMAT_SUFFIXES,
    FRAME_METRIC_COLUMNS,
    find_frame_sequences,
    find_sequences,
    json_numbers,
    metrics_table,
    score_frame_sequence,
    score_sequence,
)
from ..jobs import NetworkSettings, OutputOptions, PredictionJob, run_prediction
from .arguments import positive_integer, progress_bar_wanted

logger = logging.getLogger(__name__)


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


# --------------------------------------------------------------------------------- demo
def demo(arguments: argparse.Namespace) -> int:
    """``bidastereo demo``: the whole main job offline, on the embedded default (``bidastereo-compact``):
    write the quick-start synthetic clip, predict it, score it against its exact ground truth,
    and write a picture (left frame, ground truth, prediction)."""
    import numpy as np

    from ...io import colorize_disparity, write_rgb_png
    from ...metrics import sequence_metrics
    from ...training.synthetic import QUICK_START, generate_clip, save_clip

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
