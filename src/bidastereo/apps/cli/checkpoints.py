"""The commands that write a checkpoint in another form: ``bidastereo convert-weights``
(``.safetensors``) and ``bidastereo export-onnx`` (one window of its network as an ONNX graph).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ...atomic import check_output_path
from ...hub import list_pretrained
from ...weights import convert_checkpoint
from .arguments import even_iterations, frame_size, positive_integer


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
    from ...export import export_onnx
    from ...model import StereoVideoModel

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


def add_convert_arguments(convert: argparse.ArgumentParser) -> None:
    """The options of ``convert-weights``."""
    convert.add_argument("source", metavar="IN", help="checkpoint (.pth, .pt, .safetensors)")
    convert.add_argument("destination", metavar="OUT", help="output .safetensors file")
    convert.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    convert.set_defaults(command=convert_weights)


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
