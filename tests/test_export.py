"""ONNX export of one window, and the onnxruntime engine (bidastereo.export, bidastereo.export.engine).

Each export takes minutes (the iterations are unrolled), so the graphs are exported once per
session: the tiny network's through :func:`export_onnx` (dynamic and static), the tiny and the
shipped ``bidastereo-compact`` networks' through the engine, into one session cache folder.
Skipped when the ``onnx`` extra is not installed, unless ``BIDASTEREO_REQUIRE_ONNX=1`` (set by ``.ci/run``).
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import random_clip, tiny_model
from requirements import skip_unless_required

from bidastereo import BiDAStereoConfig, CheckpointError, InputError, OutputExistsError, ReadError, ShapeError, StereoVideoModel
from bidastereo.apps.cli import main
from bidastereo.weights import save_trained_weights

pytestmark = pytest.mark.slow  # each test exports an ONNX graph or runs one (the export takes tens of seconds)

ONNX_MISSING = any(importlib.util.find_spec(name) is None for name in ("onnx", "onnxruntime", "onnxscript"))


@pytest.fixture(scope="module", autouse=True)
def onnx_installed() -> None:
    if ONNX_MISSING:
        skip_unless_required('onnx, onnxruntime or onnxscript is not installed (pip install -e ".[test,onnx]")',
                             "BIDASTEREO_REQUIRE_ONNX")  # fmt: skip


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory: pytest.TempPathFactory):
    """The tiny network at 2 iterations, traced on 5 frames padded to 128x128 (tiny's smallest): the
    graph that the engine exports for it too."""
    from bidastereo.export import export_onnx

    path = tmp_path_factory.mktemp("export") / "tiny.onnx"
    return export_onnx(tiny_model(flow="dis"), path, frames=5, height=40, width=48, iters=2)


@pytest.fixture(scope="module")
def onnx_cache(tmp_path_factory: pytest.TempPathFactory, tiny_export) -> Iterator[Path]:
    """The module's cache folder (``$BIDASTEREO_CACHE``), holding the tiny graph under the engine's key
    for it (one export less); ``bidastereo-compact``'s is exported by the engine on first use."""
    from bidastereo.export.engine import OnnxRuntimeEngine

    folder = tmp_path_factory.mktemp("cache")
    key = OnnxRuntimeEngine(tiny_model().network, cache=folder).key(2)
    (folder / "onnx").mkdir()
    shutil.copyfile(tiny_export.path, folder / "onnx" / f"{key}.onnx")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("BIDASTEREO_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("checkpoint")
    recommended = {"iters": 2, "window": 4}
    # float32, so that its network is tiny_model()'s, whose graph onnx_cache holds already
    path = folder / "tiny.safetensors"
    return save_trained_weights(path, tiny_model().network, flow="dis", recommended=recommended, dtype=torch.float32)


@pytest.fixture(scope="module")
def tiny_static(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``bidastereo export-onnx --static`` of the tiny checkpoint: the file and what the command printed."""
    out = tmp_path_factory.mktemp("cli") / "tiny-static.onnx"
    arguments = ["export-onnx", str(tiny_checkpoint), str(out), "--frames", "4", "--size", "40x48", "--static"]
    with pytest.MonkeyPatch.context() as patch:
        printed = io.StringIO()
        patch.setattr(sys, "stdout", printed)
        assert main(arguments) == 0
    return out, printed.getvalue()


def window_inputs(config, frames: int, height: int, width: int, seed: int, carried: list[bool]) -> tuple[torch.Tensor, ...]:
    """Graph inputs of plausible range: frames in [0, 255], flows of a few pixels, a state where carried."""
    generator = torch.Generator().manual_seed(seed)
    coarsest = config.stereo.scales[0]
    images = [torch.rand(frames, 3, height, width, generator=generator) * 255 for _ in range(2)]
    flows = [3 * torch.randn(frames - 1, 2, height // 4, width // 4, generator=generator) for _ in range(2)]
    state = torch.randn(frames, config.stereo.motion_state_dim, height // coarsest, width // coarsest, generator=generator)
    return (*images, *flows, state, torch.tensor([float(c) for c in carried]))


def assert_close_px(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """The issue's agreement: within 1e-4 px on average and 1e-3 px at most."""
    difference = (actual - expected).abs()
    assert float(difference.max()) <= 1e-3, float(difference.max())
    assert float(difference.mean()) <= 1e-4, float(difference.mean())


# --------------------------------------------------------------------------------- export_onnx
def test_export_writes_a_checked_graph_with_metadata_and_standard_operators(tiny_export) -> None:
    import onnx

    from bidastereo import __version__
    from bidastereo.export import read_onnx_metadata

    model = onnx.load(str(tiny_export.path))
    onnx.checker.check_model(model, full_check=True)
    metadata = read_onnx_metadata(tiny_export.path)
    assert metadata == tiny_export.metadata
    assert metadata["bidastereo_version"] == __version__
    assert metadata["iters"] == 2 and metadata["padded_size"] == [128, 128]  # tiny's min_padded_size
    assert metadata["dynamic_frames"] and metadata["dynamic_size"] and metadata["min_frames"] <= 3
    assert BiDAStereoConfig.from_dict(metadata["config"]) == tiny_model().config
    assert [i.name for i in model.graph.input] == list(metadata["inputs"])
    assert [o.name for o in model.graph.output] == list(metadata["outputs"])
    assert tiny_export.bytes == tiny_export.path.stat().st_size
    # No custom operators: every node is in ONNX's default domain (or a function the file defines).
    local = {function.name for function in model.functions}
    domains = {node.domain for node in model.graph.node if node.op_type not in local}
    domains |= {node.domain for function in model.functions for node in function.node if node.op_type not in local}
    assert domains <= {"", "ai.onnx"}
    assert "GridSample" in {node.op_type for node in model.graph.node} | {
        node.op_type for function in model.functions for node in function.node
    }


@pytest.mark.parametrize(("frames", "height", "width", "carried"), [
    (5, 128, 128, [False] * 5),  # the traced window
    (7, 160, 192, [True, True, False, False, False, True, False]),  # another length and size, some state carried
    (3, 128, 160, [True] * 3),
])  # fmt: skip
def test_onnxruntime_window_equals_pytorch(tiny_export, frames: int, height: int, width: int, carried: list[bool]) -> None:
    from bidastereo.export import OnnxWindow, WindowGraph

    network = tiny_model(flow="dis").network
    inputs = window_inputs(network.config, frames, height, width, seed=frames, carried=carried)
    with torch.no_grad():
        expected_disparity, expected_state = WindowGraph(network, 2)(*inputs)
    disparity, state = OnnxWindow(tiny_export.path, threads=1)(*inputs)
    assert disparity.shape == (frames, height, width)
    assert_close_px(disparity, expected_disparity)
    assert float((state - expected_state).abs().max()) <= 1e-4


def test_the_graph_starts_uncarried_frames_from_the_learned_state(tiny_export) -> None:
    """``carried = 0`` ignores the state input: the same window as PyTorch's without carried state."""
    from bidastereo.export import OnnxWindow

    network = tiny_model(flow="dis").network
    inputs = window_inputs(network.config, 4, 128, 128, seed=1, carried=[False] * 4)
    with torch.no_grad():
        features = network.encode(torch.cat(inputs[:2]))
        expected = network.refine(features[:4], features[4:], inputs[2], inputs[3], 4, 2).x_flow[:, 0].abs()
    graph = OnnxWindow(tiny_export.path, threads=1)
    assert_close_px(graph(*inputs)[0], expected)
    other_state = (*inputs[:4], torch.randn_like(inputs[4]), inputs[5])
    assert torch.equal(graph(*other_state)[0], graph(*inputs)[0])


def test_a_static_graph_refuses_other_sizes_and_lengths_clearly(tiny_static) -> None:
    from bidastereo.export import OnnxWindow, read_onnx_metadata

    path, _ = tiny_static
    metadata = read_onnx_metadata(path)
    assert not metadata["dynamic_frames"] and not metadata["dynamic_size"]
    network = tiny_model().network
    graph = OnnxWindow(path, threads=1)
    inputs = window_inputs(network.config, 4, 128, 128, seed=2, carried=[False] * 4)
    assert graph(*inputs)[0].shape == (4, 128, 128)
    with pytest.raises(ShapeError, match=r"exported for padded frames of 128x128 \(static size\) but got 128x160"):
        graph(*window_inputs(network.config, 4, 128, 160, seed=2, carried=[False] * 4))
    with pytest.raises(ShapeError, match="exported for windows of 4 frames"):
        graph(*window_inputs(network.config, 5, 128, 128, seed=2, carried=[False] * 5))


def test_foreign_corrupt_and_missing_onnx_files_get_one_clear_error(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    from bidastereo.export import OnnxWindow, read_onnx_metadata

    identity = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "foreign",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])], [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )  # fmt: skip
    foreign = tmp_path / "foreign.onnx"
    onnx.save(helper.make_model(identity), str(foreign))
    with pytest.raises(CheckpointError, match="has no bidastereo metadata"):
        OnnxWindow(foreign)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x00not a protobuf\xff" * 10)
    with pytest.raises(CheckpointError, match="is not an ONNX file"):
        read_onnx_metadata(corrupt)
    with pytest.raises(ReadError, match="does not exist"):
        read_onnx_metadata(tmp_path / "missing.onnx")


def test_export_checks_its_arguments_before_any_work(tmp_path: Path) -> None:
    from bidastereo.export import export_onnx

    model = tiny_model(flow="dis")
    existing = tmp_path / "taken.onnx"
    existing.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError, match="exists already"):
        export_onnx(model, existing, iters=2)
    assert existing.read_bytes() == b"keep me"
    with pytest.raises(InputError, match="frames must be at least 3"):
        export_onnx(model, tmp_path / "a.onnx", frames=2, iters=2)
    with pytest.raises(InputError, match="opset must be at least 16"):
        export_onnx(model, tmp_path / "a.onnx", opset=13, iters=2)
    with pytest.raises(InputError, match="iters must be an even integer"):
        export_onnx(model, tmp_path / "a.onnx", iters=3)
    with pytest.raises(InputError, match="does not exist"):
        export_onnx(model, tmp_path / "no-folder" / "a.onnx", iters=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.onnx"]


# --------------------------------------------------------------------------------- the engine
def test_engine_predicts_what_pytorch_predicts_on_every_schedule(onnx_cache: Path) -> None:
    left, right = random_clip(9, 40, 48, seed=3)
    pytorch, onnxruntime = tiny_model(flow="dis"), tiny_model(flow="dis", engine="onnxruntime")
    assert onnxruntime.engine == "onnxruntime" and pytorch.engine == "pytorch"
    runs = [
        {"schedule": "stream", "window": 5, "overlap": 2},
        {"schedule": "stream", "window": 5, "overlap": 2, "carry_state": True},
        {"schedule": "official", "window": 4},
        {"schedule": "online", "window": 4, "lookahead": 1, "carry_state": True},
    ]
    for settings in runs:
        expected = pytorch.predict(left, right, iters=2, **settings).disparity
        assert_close_px(onnxruntime.predict(left, right, iters=2, **settings).disparity, expected)
    assert len(list((onnx_cache / "onnx").glob("*.onnx"))) == 1  # one export for every schedule and length


def test_engine_reuses_the_cached_graph_and_runs_short_windows_in_pytorch(onnx_cache: Path) -> None:
    model = tiny_model(flow="dis", engine="onnxruntime")
    model.predict(*random_clip(3, 40, 48), iters=2, window=3)  # exported by the test above, or now
    cached = {p: p.stat().st_mtime_ns for p in (onnx_cache / "onnx").glob("*.onnx")}
    left, right = random_clip(2, 40, 48, seed=4)  # a 2-frame video: its one window is shorter than the graph's minimum
    expected = tiny_model(flow="dis").predict(left, right, iters=2).disparity
    assert torch.equal(model.predict(left, right, iters=2).disparity, expected)
    again = tiny_model(flow="dis", engine="onnxruntime")
    again.predict(*random_clip(4, 40, 48), iters=2, window=4)
    assert {p: p.stat().st_mtime_ns for p in (onnx_cache / "onnx").glob("*.onnx")} == cached


def test_engine_settings_are_checked() -> None:
    model = tiny_model(flow="dis", engine="onnxruntime")
    with pytest.raises(InputError, match="runs the fp32 graph; precision 'bf16' needs engine='pytorch'"):
        model.predict(*random_clip(3, 40, 48), iters=2, precision="bf16")
    with pytest.raises(InputError, match="engine must be one of"):
        tiny_model(engine="tensorrt")


def test_compact_window_and_a_30_frame_clip_match_pytorch(onnx_cache: Path) -> None:
    """The shipped ``bidastereo-compact`` at its recommended settings: one window, then a whole predict."""
    left, right = random_clip(30, 64, 96, seed=5)
    pytorch = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    onnxruntime = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu", engine="onnxruntime")
    expected = pytorch.predict(left, right)
    result = onnxruntime.predict(left, right)
    assert result.settings == expected.settings
    assert_close_px(result.disparity, expected.disparity)
    from bidastereo.export import WindowGraph

    graph = onnxruntime._engine.window(expected.settings["iters"])
    inputs = window_inputs(pytorch.config, 10, 64, 96, seed=6, carried=[True] * 2 + [False] * 8)
    with torch.no_grad():
        reference = WindowGraph(pytorch.network, expected.settings["iters"])(*inputs)
    assert_close_px(graph(*inputs)[0], reference[0])


# --------------------------------------------------------------------------------- the command line
def test_cli_exports_a_checkpoint_with_its_settings(tiny_static, tiny_checkpoint: Path, capsys) -> None:
    from bidastereo.export import read_onnx_metadata

    path, printed = tiny_static
    assert f"wrote '{path}'" in printed and "2 iterations" in printed and "static axes" in printed
    metadata = read_onnx_metadata(path)
    assert metadata["recommended"] == {"iters": 2, "window": 4} and metadata["flow"] == "dis"
    assert metadata["frames"] == 4 and metadata["padded_size"] == [128, 128]
    before = path.read_bytes()
    assert main(["export-onnx", str(tiny_checkpoint), str(path), "--frames", "4", "--size", "40x48"]) == 2
    assert "exists already" in capsys.readouterr().err
    assert path.read_bytes() == before


def test_cli_predicts_with_the_onnxruntime_engine(tiny_checkpoint: Path, onnx_cache: Path, tmp_path: Path) -> None:
    from bidastereo.io import write_rgb_png

    left, right = random_clip(5, 40, 48, seed=7)
    for side, video in (("left", left), ("right", right)):
        (tmp_path / side).mkdir()
        for index, frame in enumerate(video):
            write_rgb_png(tmp_path / side / f"{index:04d}.png", frame.permute(1, 2, 0).numpy())
    for engine in ("pytorch", "onnxruntime"):
        arguments = ["predict", str(tmp_path / "left"), str(tmp_path / "right"), "--out", str(tmp_path / engine)]
        assert main([*arguments, "--checkpoint", str(tiny_checkpoint), "--engine", engine, "--threads", "1"]) == 0
    for index in range(5):
        expected = torch.from_numpy(np.load(tmp_path / "pytorch" / "disparity" / f"{index:04d}.npy"))
        assert_close_px(torch.from_numpy(np.load(tmp_path / "onnxruntime" / "disparity" / f"{index:04d}.npy")), expected)
    assert json.loads((tmp_path / "onnxruntime" / "predict.json").read_text())["engine"] == "onnxruntime"
    assert "engine" not in json.loads((tmp_path / "pytorch" / "predict.json").read_text())


def test_the_example_runs_the_graph_with_onnxruntime_alone(tiny_export, tmp_path: Path) -> None:
    """``examples/onnx_window.py`` (tests/test_examples.py leaves it to this module, which has a graph)."""
    script = Path(__file__).resolve().parents[1] / "examples" / "onnx_window.py"
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, str(script), str(tiny_export.path)], cwd=tmp_path, env=environment, capture_output=True,
        text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "ran with onnxruntime only" in result.stdout and "frame 4: disparity median" in result.stdout


def test_a_network_with_the_edge_refinement_exports_and_runs_in_onnxruntime(tmp_path: Path) -> None:
    """The graph carries the refinement (it needs the frames, which the graph takes anyway)."""
    from bidastereo.export import OnnxWindow, WindowGraph, export_onnx
    from bidastereo.network import BiDAStereoNet

    torch.manual_seed(5)
    config = tiny_model().config.with_refinement()
    network = BiDAStereoNet(config).eval()
    torch.nn.init.normal_(network.refinement.residual.weight, std=0.05)
    model = StereoVideoModel(network, None, flow="dis", device="cpu")
    exported = export_onnx(model, tmp_path / "refined.onnx", frames=3, height=40, width=48, iters=2)
    inputs = window_inputs(config, 3, 128, 128, seed=1, carried=[False, True, False])
    with torch.no_grad():
        expected, _ = WindowGraph(network, 2)(*inputs)
        torch.nn.init.zeros_(network.refinement.residual.weight)
        unrefined, _ = WindowGraph(network, 2)(*inputs)
    disparity, _ = OnnxWindow(exported.path, threads=1)(*inputs)
    assert_close_px(disparity, expected)
    assert float((disparity - unrefined).abs().max()) > 1e-2  # the refinement is in the graph
