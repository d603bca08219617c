"""Flow backends as the model uses them: selection, the contract check, both schedules."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import random_clip, tiny_model

from bidastereo import FlowBackend, FlowBackendError, register_flow_backend, registered_flow_backends
from bidastereo.flow import DISFlow, RAFTFlow, create_flow_backend

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "precomputed_flow_backend.py"


def load_example():
    spec = importlib.util.spec_from_file_location("precomputed_flow_backend", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Broken(FlowBackend):
    """Returns flows damaged in one way."""

    def __init__(self, damage: str) -> None:
        self.name = f"broken-{damage}"
        self.damage = damage

    def compute(self, frames, pairs, *, frame_ids=None):
        flow = frames.new_zeros((len(pairs), 2, frames.shape[-2] // 4, frames.shape[-1] // 4))
        if self.damage == "shape":
            flow = flow[..., :-1]
        elif self.damage == "nan":
            flow = flow + float("nan")
        elif self.damage == "dtype":
            flow = flow.double()
        elif self.damage == "device":
            flow = flow.to("meta")
        elif self.damage == "single":
            return flow
        return flow, flow.clone()


@pytest.mark.parametrize(
    "damage, message",
    [
        ("shape", r"flow backend 'broken-shape' returned forward flow of shape \(2, 2, 32, 31\), expected \(2, 2, 32, 32\)"),
        ("nan", "flow backend 'broken-nan' returned forward flow with NaN or infinite values"),
        ("dtype", "flow backend 'broken-dtype' returned forward flow of dtype torch.float64, expected torch.float32"),
        ("device", "flow backend 'broken-device' returned forward flow on meta, expected cpu"),
        ("single", "flow backend 'broken-single' must return a \\(forward, backward\\) pair, got Tensor"),
    ],
)
def test_a_backend_breaking_the_contract_is_named(damage, message):
    left, right = random_clip(3)
    with pytest.raises(FlowBackendError, match=message):
        tiny_model().predict(left, right, iters=2, flow=Broken(damage))


def test_unknown_backend_lists_the_registered_ones():
    with pytest.raises(FlowBackendError, match="unknown flow backend 'pwc'; registered backends: 'dis', 'raft'"):
        create_flow_backend("pwc")


def test_raft_needs_checkpoint_weights():
    with pytest.raises(FlowBackendError, match="needs the RAFT weights"):
        create_flow_backend("raft")


def test_a_third_party_backend_can_register_a_name(monkeypatch):
    from bidastereo.flow import base

    monkeypatch.setattr(base, "_REGISTRY", dict(base._REGISTRY))  # the registration ends with the test
    built = []

    def factory(**options):
        built.append(sorted(options))
        return Broken("none")

    register_flow_backend("zero", factory)
    assert registered_flow_backends() == ["dis", "raft", "zero"]
    left, right = random_clip(3)
    result = tiny_model().predict(left, right, iters=2, flow="zero")
    assert torch.isfinite(result.disparity).all() and result.settings["flow"] == "broken-none"  # the backend ran
    assert built == [["device", "raft"]]  # the model built it once, with what the docstring promises
    with pytest.raises(FlowBackendError, match="non-empty string"):
        register_flow_backend("", lambda **_: None)


@pytest.mark.parametrize("schedule", ["stream", "official"])
@pytest.mark.parametrize("backend", ["raft", "dis", "example"])
def test_every_built_in_backend_and_the_example_give_finite_disparity(backend, schedule, tmp_path):
    left, right = random_clip(5, 40, 48)
    if backend == "example":
        rng = np.random.default_rng(0)
        for n in range(4):
            np.save(tmp_path / f"backward_{n:06d}.npy", rng.normal(size=(40, 48, 2)).astype(np.float32))
            np.save(tmp_path / f"forward_{n:06d}.npy", rng.normal(size=(40, 48, 2)).astype(np.float32))
        backend = load_example().PrecomputedFlow(tmp_path)
    result = tiny_model().predict(left, right, iters=2, window=4, schedule=schedule, flow=backend)
    assert result.disparity.shape == (5, 40, 48) and torch.isfinite(result.disparity).all()
    assert result.settings["flow"] == (backend if isinstance(backend, str) else backend.name)


def test_from_pretrained_selects_the_backend_by_name(reference_weights):
    from bidastereo import StereoVideoModel

    assert isinstance(StereoVideoModel.from_pretrained(reference_weights, device="cpu", flow="dis").flow, DISFlow)
    assert isinstance(StereoVideoModel.from_pretrained(reference_weights, device="cpu").flow, RAFTFlow)
