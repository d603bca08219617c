"""Tests of the user-backend example ``examples/precomputed_flow_backend.py``."""

from __future__ import annotations

import importlib.util
import runpy
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bidastereo.errors import InputError, ShapeError
from bidastereo.flow.base import check_flow_output

EXAMPLE_PATH = Path(__file__).resolve().parents[2] / "examples" / "precomputed_flow_backend.py"


def load_example() -> ModuleType:
    """Import the example file as a module."""
    spec = importlib.util.spec_from_file_location("precomputed_flow_backend", EXAMPLE_PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


example = load_example()


def write_pair(folder: Path, index: int, backward: np.ndarray, forward: np.ndarray) -> None:
    """Write the two flow files of pair ``(index, index + 1)``."""
    np.save(folder / f"backward_{index:06d}.npy", backward)
    np.save(folder / f"forward_{index:06d}.npy", forward)


def test_constant_flows_are_read_in_quarter_resolution_pixels(tmp_path: Path) -> None:
    for index in (12, 13):
        flow = np.broadcast_to(np.array([4.0 * index, -2.0], dtype=np.float32), (32, 64, 2))
        write_pair(tmp_path, index, flow, -flow)
    frames = torch.zeros(3, 3, 32, 64)
    backend = example.PrecomputedFlow(tmp_path)

    result = backend.compute(frames, [1, 0], frame_ids=[12, 13, 14])

    forward, backward = check_flow_output(backend, result, 2, 32, 64, frames.device)
    for k, index in enumerate((13, 12)):
        expected = torch.tensor([index, -0.5]).view(2, 1, 1).expand(2, 8, 16)
        torch.testing.assert_close(backward[k], expected)
        torch.testing.assert_close(forward[k], -expected)


def test_unpadded_flows_are_padded_like_the_frames(tmp_path: Path) -> None:
    rows, columns = np.mgrid[0:20, 0:27].astype(np.float32)
    flow = np.stack([columns, rows], axis=-1)  # varies everywhere, so a misplaced pad shows
    write_pair(tmp_path, 0, flow, 2 * flow)
    frames = torch.zeros(2, 3, 32, 32)

    forward, backward = example.PrecomputedFlow(tmp_path).compute(frames, [0])

    padded = F.pad(torch.from_numpy(flow).permute(2, 0, 1)[None], (2, 3, 6, 6), mode="replicate")
    expected = 0.25 * F.interpolate(padded, size=(8, 8), mode="bilinear", align_corners=True)
    torch.testing.assert_close(backward, expected)
    torch.testing.assert_close(forward, 2 * expected)


def test_without_frame_ids_the_chunk_starts_at_frame_zero(tmp_path: Path) -> None:
    write_pair(tmp_path, 0, np.ones((32, 32, 2), np.float32), np.zeros((32, 32, 2), np.float32))
    forward, backward = example.PrecomputedFlow(tmp_path).compute(torch.zeros(2, 3, 32, 32), [0])
    assert float(backward.mean()) == pytest.approx(0.25)
    assert float(forward.abs().max()) == 0.0


def test_no_pairs_give_empty_flows(tmp_path: Path) -> None:
    frames = torch.zeros(1, 3, 32, 32)
    backend = example.PrecomputedFlow(tmp_path)
    forward, backward = check_flow_output(backend, backend.compute(frames, []), 0, 32, 32, frames.device)
    assert forward.shape == backward.shape == (0, 2, 8, 8)


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="forward_000007.npy"):
        example.PrecomputedFlow(tmp_path).compute(torch.zeros(2, 3, 32, 32), [0], frame_ids=[7, 8])


def test_wrong_inputs_are_refused(tmp_path: Path) -> None:
    write_pair(tmp_path, 0, np.zeros((40, 32, 2), np.float32), np.zeros((40, 32, 2), np.float32))
    backend = example.PrecomputedFlow(tmp_path)
    frames = torch.zeros(2, 3, 32, 32)
    with pytest.raises(ShapeError, match="backward_000000.npy|forward_000000.npy"):
        backend.compute(frames, [0])
    with pytest.raises(InputError, match="not consecutive"):
        backend.compute(frames, [0], frame_ids=[0, 2])
    with pytest.raises(InputError, match="outside"):
        backend.compute(frames, [1])


def test_the_demo_runs(capsys: pytest.CaptureFixture[str]) -> None:
    runpy.run_path(str(EXAMPLE_PATH), run_name="__main__")
    output = capsys.readouterr().out
    assert "forward (2, 2, 24, 32)" in output
    assert "forward_000020.npy" in output
