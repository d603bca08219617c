"""The commands that make data and weights: ``bidastereo synth`` (a procedural clip with exact
ground truth), ``bidastereo train`` (a recipe in a resumable run folder) and ``bidastereo adapt``
(fine-tuning on the user's footage, without ground truth; ``docs/adaptation.md``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import get_args

import torch

from ...atomic import check_output_path
from ...errors import InputError
from ...flow import registered_flow_backends
from ...hub import list_pretrained
from ...io.ground_truth import DisparityFormat
from ...model import resolve_device
from ...precision import PRECISIONS
from ...training.recipes import RECIPES
from .arguments import (
    even_iterations,
    frame_size,
    non_negative_number,
    positive_integer,
    positive_number,
    progress_bar_wanted,
)
from .rectification import add_rectification_options, calibration_files


# --------------------------------------------------------------------------------- synth and train
def synth(arguments: argparse.Namespace) -> int:
    """Write a procedural clip with its exact ground truth (``bidastereo.synthetic``)."""
    from ...training.synthetic import SceneOptions, generate_clip, save_clip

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

    from ...training import Recipe, Trainer, export_weights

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

    from ...adaptation import AdaptOptions
    from ...io import open_stereo
    from ...model import StereoVideoModel
    from ...training.loop import CHECKPOINT_NAME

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
        arguments.left, arguments.right, calibration=files or None,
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
                     "run; not part of a shipped model), fast and fast-2 to fast-10 (the fast model's stretches; "
                     "fast-6 adds the edge refinement and photo textures, fast-7 to fast-9 continue it, fast-10 weighs "
                     "depth edges 1 + 4), fast-6-ablation-both|textures|refinement "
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
