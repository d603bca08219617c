"""One window of a BiDAStereo network as an ONNX graph: its export, its metadata, and the graph run
by onnxruntime (:mod:`bidastereo.export` describes the graph's inputs and outputs)."""

from __future__ import annotations

import importlib.util
import json
import os
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from .._version import __version__
from ..config import BiDAStereoConfig
from ..errors import CheckpointError, InputError, ReadError, ShapeError
from ..inference.settings import check_settings, resolve_settings
from ..atomic import check_output_path, write_bytes_atomically
from ..network import BiDAStereoNet
from ..ops import Padding

__all__ = ["METADATA_KEY", "ExportedWindow", "OnnxWindow", "WindowGraph", "export_network", "export_onnx", "read_onnx_metadata"]

#: The key of the JSON metadata in the ONNX file's ``metadata_props``.
METADATA_KEY = "bidastereo"
#: Graph inputs and outputs, in order.
INPUT_NAMES = ("left", "right", "flow_forward", "flow_backward", "motion_state", "carried")
OUTPUT_NAMES = ("disparity", "motion_state_out")
#: The layout of the graph's inputs and outputs (a version of this module's contract).
GRAPH_FORMAT = 1
#: GridSample on 4D tensors appeared in opset 16; PyTorch's exporter writes 18 by default.
MIN_OPSET = 16


def require_onnx(*, exporting: bool = False) -> None:
    """One clear error when the ``onnx`` extra is missing (``exporting``: PyTorch's exporter's onnxscript too)."""
    for name in ("onnx", "onnxruntime") + (("onnxscript",) if exporting else ()):
        if importlib.util.find_spec(name) is None:
            raise InputError(
                f"{name} is not installed: ONNX export and the onnxruntime engine need the onnx extra, "
                "pip install 'bidastereo[onnx]' (onnx, onnxruntime and onnxscript)"
            )


class WindowGraph(nn.Module):
    """The function the ONNX graph computes: one window of ``network`` at ``iters`` iterations."""

    def __init__(self, network: BiDAStereoNet, iters: int) -> None:
        super().__init__()
        self.network, self.iters = network, iters

    def forward(
        self, left: Tensor, right: Tensor, flow_forward: Tensor, flow_backward: Tensor, motion_state: Tensor, carried: Tensor
    ) -> tuple[Tensor, Tensor]:
        frames = left.shape[0]
        features = self.network.encode(torch.cat([left, right]))
        learned = self.network.initial_motion_state(frames, *motion_state.shape[-2:])
        state = torch.where(carried.view(-1, 1, 1, 1) > 0.5, motion_state, learned)
        output = self.network.refine(
            features[:frames], features[frames:], flow_forward, flow_backward, frames, self.iters,
            initial_motion_state=state, images=(left, right) if self.network.refinement is not None else None,
        )  # fmt: skip
        return output.x_flow[:, 0].abs(), output.coarsest_motion_state


def example_inputs(config: BiDAStereoConfig, frames: int, height: int, width: int) -> tuple[Tensor, ...]:
    """Inputs of the graph for ``frames`` padded frames of ``height x width`` (seeded, in range)."""
    generator = torch.Generator().manual_seed(0)
    coarsest = config.stereo.scales[0]
    state = config.stereo.motion_state_dim
    images = [torch.rand(frames, 3, height, width, generator=generator) * 255 for _ in range(2)]
    flows = [torch.randn(frames - 1, 2, height // 4, width // 4, generator=generator) for _ in range(2)]
    motion = torch.randn(frames, state, height // coarsest, width // coarsest, generator=generator)
    return (*images, *flows, motion, torch.zeros(frames))


@runtime_checkable
class ExportableModel(Protocol):
    """What :func:`export_onnx` reads of a :class:`~bidastereo.StereoVideoModel`: its network, its
    checkpoint's recommended settings and its flow backend (named in the graph's metadata)."""

    network: BiDAStereoNet
    recommended: Mapping[str, object]
    flow: object


@dataclass(frozen=True)
class ExportedWindow:
    """What :func:`export_onnx` wrote."""

    path: Path
    seconds: float  # the export, the check and the write
    bytes: int
    metadata: Mapping[str, object]


def export_onnx(
    model: ExportableModel,
    path: str | os.PathLike[str],
    *,
    frames: int = 10,
    height: int = 256,
    width: int = 320,
    iters: int | None = None,
    opset: int = 18,
    dynamic: bool = True,
    overwrite: bool = False,
) -> ExportedWindow:
    """Export one window of ``model``'s stereo network (a :class:`~bidastereo.StereoVideoModel`)
    to ``path`` as an ONNX graph, traced on ``frames`` frames of ``height x width`` padded as
    ``predict`` pads them.

    ``iters``: the refinement iterations (baked into the graph; default the checkpoint's
    recommendation, else 20). ``dynamic``: the window's length and the padded size stay dynamic
    axes (PyTorch's exporter allows it: the graph runs any window of at least
    ``metadata["min_frames"]`` frames at any padded size); ``False`` fixes them to the example's.
    Written atomically; an existing file is kept unless ``overwrite``. It takes minutes: the
    iterations are unrolled into the graph.
    """
    iters = check_settings(**resolve_settings(model.recommended, iters=iters))[0]
    for name, value in (("frames", frames), ("height", height), ("width", width), ("opset", opset)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(f"{name} must be a positive integer, got {value!r}")
    config = model.network.config
    padding = Padding.for_size(height, width, config.pad_multiple, config.min_padded_size)
    extra = {"recommended": dict(model.recommended), "flow": getattr(model.flow, "name", None)}
    return export_network(
        model.network, path, frames=frames, padded_size=padding.padded_size(height, width), iters=iters, opset=opset,
        dynamic=dynamic, overwrite=overwrite, extra_metadata=extra,
    )  # fmt: skip


def export_network(
    network: BiDAStereoNet,
    path: str | os.PathLike[str],
    *,
    frames: int,
    padded_size: tuple[int, int],
    iters: int,
    opset: int = 18,
    dynamic: bool = True,
    overwrite: bool = False,
    extra_metadata: Mapping[str, object] | None = None,
) -> ExportedWindow:
    """:func:`export_onnx` for a bare network and an already padded size (multiples of the config's ``pad_multiple``)."""
    require_onnx(exporting=True)
    import onnx

    config = network.config
    if frames < 3:
        raise InputError(f"frames must be at least 3 (the window the graph is traced on), got {frames}")
    if opset < MIN_OPSET:
        raise InputError(f"opset must be at least {MIN_OPSET} (ONNX's GridSample), got {opset}")
    if any(side % config.pad_multiple or side < config.min_padded_size for side in padded_size):
        raise InputError(
            f"padded size {padded_size} must be multiples of {config.pad_multiple} of at least {config.min_padded_size}"
        )
    path = Path(path)
    check_output_path(path, overwrite=overwrite)
    started = time.perf_counter()
    device = next(network.parameters()).device
    graph = WindowGraph(network.to("cpu"), iters).eval()
    inputs = example_inputs(config, frames, *padded_size)
    dynamic_shapes = None
    if dynamic:
        auto = torch.export.Dim.AUTO
        dynamic_shapes = {name: {axis: auto for axis in range(x.dim()) if axis != 1} for name, x in zip(INPUT_NAMES, inputs)}
    try:
        with torch.no_grad(), warnings.catch_warnings(), _annotations_unchecked():
            warnings.filterwarnings("ignore", message=".*LeafSpec", category=FutureWarning)  # PyTorch's own, internal
            program = torch.export.export(graph, inputs, dynamic_shapes=dynamic_shapes, strict=False)
            exported = torch.onnx.export(
                program, (), None, dynamo=True, opset_version=opset, input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES), optimize=True, verbose=False,
            )  # fmt: skip
    finally:
        network.to(device)
    dynamic_frames, dynamic_size, min_frames = _dynamic_axes(program, frames)
    metadata = {
        "format": GRAPH_FORMAT,
        "bidastereo_version": __version__,
        "torch_version": torch.__version__,
        "config": config.to_dict(),
        "iters": iters,
        "opset": opset,
        "frames": frames,
        "padded_size": list(padded_size),
        "dynamic_frames": dynamic_frames,
        "dynamic_size": dynamic_size,
        "min_frames": min_frames,
        "inputs": list(INPUT_NAMES),
        "outputs": list(OUTPUT_NAMES),
        **(extra_metadata or {}),
    }
    metadata = json.loads(json.dumps(metadata))  # as read back: tuples become lists
    proto = exported.model_proto
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata)
    proto.producer_name, proto.doc_string = "bidastereo", "One window of a BiDAStereo network (docs/export.md)."
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    write_bytes_atomically(path, data, overwrite=overwrite)
    return ExportedWindow(path, time.perf_counter() - started, len(data), metadata)


@contextmanager
def _annotations_unchecked() -> Iterator[None]:
    """The run-time checker of ``BIDASTEREO_TYPECHECK=1`` off while PyTorch traces: tracing passes
    symbolic sizes (``torch.SymInt``) where the annotations say ``int``."""
    if os.environ.get("BIDASTEREO_TYPECHECK") != "1":
        yield
        return
    import jaxtyping

    previous = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", previous)


def _dynamic_axes(program, frames: int) -> tuple[bool, bool, int]:
    """Whether the exported program kept the window length and the size dynamic, and its fewest frames."""
    placeholders = {node.name: node.meta["val"] for node in program.graph.nodes if node.op == "placeholder"}
    left = placeholders["left"].shape
    dynamic_frames = not isinstance(left[0], int)
    dynamic_size = not isinstance(left[2], int) and not isinstance(left[3], int)
    min_frames = frames
    if dynamic_frames:
        symbol = left[0].node.expr
        bounds = program.range_constraints.get(symbol)
        min_frames = max(int(bounds.lower), 2) if bounds is not None else frames
    return dynamic_frames, dynamic_size, min_frames


def read_onnx_metadata(path: str | os.PathLike[str]) -> dict:
    """The bidastereo metadata of an exported ONNX file; one clear error if it has none."""
    require_onnx()
    import onnx

    path = Path(path)
    if not path.is_file():
        raise ReadError(f"ONNX file '{path}' does not exist")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as error:  # onnx raises DecodeError, ValueError, ... for a foreign file
        raise CheckpointError(f"'{path}' is not an ONNX file ({type(error).__name__}: {error})") from None
    entries = {entry.key: entry.value for entry in proto.metadata_props}
    if METADATA_KEY not in entries:
        raise CheckpointError(
            f"ONNX file '{path}' has no bidastereo metadata: it was not written by bidastereo.export.export_onnx "
            "(or `bidastereo export-onnx`), so its inputs and settings are unknown"
        )
    try:
        metadata = json.loads(entries[METADATA_KEY])
    except json.JSONDecodeError as error:
        raise CheckpointError(f"ONNX file '{path}': its bidastereo metadata is not JSON ({error})") from None
    if not isinstance(metadata, dict) or metadata.get("format") != GRAPH_FORMAT:
        raise CheckpointError(
            f"ONNX file '{path}': bidastereo graph format {metadata.get('format') if isinstance(metadata, dict) else None!r}, "
            f"this version reads format {GRAPH_FORMAT}; export it again"
        )
    return metadata


class OnnxWindow:
    """An exported window graph run by onnxruntime: ``window(left, right, ...)`` as :class:`WindowGraph`."""

    def __init__(
        self, path: str | os.PathLike[str], *, threads: int | None = None, providers: Sequence[str] = ("CPUExecutionProvider",)
    ) -> None:
        self.metadata = read_onnx_metadata(path)
        import onnxruntime

        self.path = Path(path)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: onnxruntime warns about unused initializers
        self.session = onnxruntime.InferenceSession(str(self.path), options, providers=list(providers))
        self.config = BiDAStereoConfig.from_dict(self.metadata["config"])
        self.iters: int = self.metadata["iters"]

    def check(self, frames: int, height: int, width: int) -> None:
        """Raise a :class:`ShapeError` unless the graph runs a window of ``frames`` padded ``height x width`` frames."""
        metadata = self.metadata
        exported_height, exported_width = metadata["padded_size"]
        if not metadata["dynamic_size"] and (height, width) != (exported_height, exported_width):
            raise ShapeError(
                f"ONNX graph '{self.path}' was exported for padded frames of {exported_height}x{exported_width} "
                f"(static size) but got {height}x{width}; export it again for this size"
            )
        if not metadata["dynamic_frames"] and frames != metadata["frames"]:
            raise ShapeError(
                f"ONNX graph '{self.path}' was exported for windows of {metadata['frames']} frames (static) but got {frames}"
            )
        if frames < metadata["min_frames"]:
            raise ShapeError(f"ONNX graph '{self.path}' runs windows of at least {metadata['min_frames']} frames, got {frames}")

    def accepts(self, frames: int, height: int, width: int) -> bool:
        try:
            self.check(frames, height, width)
        except ShapeError:
            return False
        return True

    def __call__(
        self, left: Tensor, right: Tensor, flow_forward: Tensor, flow_backward: Tensor, motion_state: Tensor, carried: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``(disparity [T, H, W], motion_state_out)`` as float32 CPU tensors."""
        self.check(left.shape[0], *left.shape[-2:])
        feeds = {
            name: x.detach().to("cpu", torch.float32).contiguous().numpy()
            for name, x in zip(INPUT_NAMES, (left, right, flow_forward, flow_backward, motion_state, carried))
        }
        disparity, state = self.session.run(list(OUTPUT_NAMES), feeds)
        return torch.from_numpy(disparity), torch.from_numpy(state)
