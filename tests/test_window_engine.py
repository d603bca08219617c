"""The registry of window engines (bidastereo.inference.window_engine): an engine registered by
name runs a model's windows, and every wrong name, device or network gets one clear error.

The engine here runs :class:`bidastereo.export.WindowGraph` (the network's window as the ONNX
graph computes it) in PyTorch, so it needs no onnxruntime and must predict what PyTorch predicts.
"""

from __future__ import annotations

import pytest
import torch
from model_helpers import random_clip, tiny_model

from bidastereo import InputError
from bidastereo.export import WindowGraph
from bidastereo.inference import window_engine
from bidastereo.inference.window_engine import WindowEngine, make_engine, register_engine, registered_engines
from bidastereo.network import BiDAStereoNet


class GraphInPyTorch:
    """A window engine that runs the window graph in PyTorch, counting the windows it runs."""

    name = "graph-in-pytorch"

    def __init__(self, network: BiDAStereoNet) -> None:
        self.network = network
        self.windows_run = 0

    def window(self, iters: int) -> GraphRun:
        return GraphRun(self, WindowGraph(self.network, iters))


class GraphRun:
    def __init__(self, engine: GraphInPyTorch, graph: WindowGraph) -> None:
        self.engine = engine
        self.graph = graph

    def accepts(self, frames: int, height: int, width: int) -> bool:
        return frames >= 2

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.engine.windows_run += 1
        with torch.no_grad():
            return self.graph(*inputs)


@pytest.fixture(autouse=True)
def registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test's registrations are undone after it."""
    monkeypatch.setattr(window_engine, "_REGISTRY", dict(window_engine._REGISTRY))


def test_the_package_registers_onnxruntime() -> None:
    assert registered_engines() == ("pytorch", "onnxruntime")
    assert make_engine("pytorch", tiny_model().network, torch.device("cpu")) is None


def test_a_registered_engine_runs_the_windows_and_predicts_what_pytorch_predicts() -> None:
    register_engine("graph-in-pytorch", GraphInPyTorch, devices=("cpu",))
    assert registered_engines() == ("pytorch", "graph-in-pytorch", "onnxruntime")
    left, right = random_clip(6, 40, 48, seed=3)
    expected = tiny_model(flow="dis").predict(left, right, iters=2, window=4).disparity
    model = tiny_model(flow="dis", engine="graph-in-pytorch")
    assert model.engine == "graph-in-pytorch" and isinstance(model._engine, WindowEngine)
    result = model.predict(left, right, iters=2, window=4)
    assert model._engine.windows_run >= 2
    assert float((result.disparity - expected).abs().max()) <= 1e-3


def test_an_engine_object_of_the_model_network_is_used_as_it_is() -> None:
    register_engine("graph-in-pytorch", GraphInPyTorch, devices=("cpu",))
    model = tiny_model(flow="dis")
    engine = GraphInPyTorch(model.network)
    assert make_engine(engine, model.network, torch.device("cpu")) is engine
    with pytest.raises(InputError, match="this GraphInPyTorch was built for another network than the model's"):
        make_engine(engine, tiny_model(seed=1).network, torch.device("cpu"))


def test_wrong_names_devices_and_registrations_get_one_clear_error() -> None:
    network = tiny_model().network
    with pytest.raises(InputError, match=r"engine must be one of \('pytorch', 'onnxruntime'\)"):
        make_engine("tensorrt", network, torch.device("cpu"))
    with pytest.raises(InputError, match="or a registered engine's object"):
        make_engine(GraphInPyTorch(network), network, torch.device("cpu"))  # its name is not registered
    register_engine("graph-in-pytorch", GraphInPyTorch, devices=("cuda",))
    with pytest.raises(InputError, match=r"engine='graph-in-pytorch' runs on cuda; use device='cuda' \(got cpu\)"):
        make_engine("graph-in-pytorch", network, torch.device("cpu"))
    with pytest.raises(InputError, match=r"engine=.onnxruntime. runs on cpu; use device=.cpu. \(got meta\)"):
        make_engine("onnxruntime", network, torch.device("meta"))
    for name in ("", "pytorch"):
        with pytest.raises(InputError, match="an engine name must be a non-empty string other than 'pytorch'"):
            register_engine(name, GraphInPyTorch, devices=("cpu",))
    with pytest.raises(InputError, match="must name the device types it runs on"):
        register_engine("graph-in-pytorch", GraphInPyTorch, devices=())
