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

The package holds one module per command group: :mod:`.prediction` (``predict``,
``predict-many``), :mod:`.rectification` (``rectify`` and the calibration options),
:mod:`.evaluation` (``evaluate``, ``demo``), :mod:`.training` (``synth``, ``train``, ``adapt``)
and :mod:`.checkpoints` (``convert-weights``, ``export-onnx``), on :mod:`.arguments` (the option
value types and shared helpers); this ``__init__`` builds the parser and runs a command. It may
import every layer of the package and the other applications (``bidastereo.apps``); nothing in
the package but ``bidastereo.__main__`` imports it, and its modules import one another only
downwards (``arguments``, then ``rectification``, then the commands, then this ``__init__``).
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from collections.abc import Sequence

from ..._version import __version__
from ...errors import BiDAStereoError
from .checkpoints import add_convert_arguments, add_export_arguments
from .evaluation import add_demo_arguments, add_evaluate_arguments
from .prediction import add_predict_arguments, add_predict_many_arguments
from .rectification import add_rectify_arguments
from .training import RECIPE_OPTIONS, add_adapt_arguments, add_synth_arguments, add_train_arguments

__all__ = ["RECIPE_OPTIONS", "build_parser", "configure_logging", "main"]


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
    add_convert_arguments(
        commands.add_parser("convert-weights", parents=[common], help="save a checkpoint as .safetensors")
    )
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
