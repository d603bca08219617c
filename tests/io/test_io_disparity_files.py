"""Round trips of the disparity file formats: 16-bit PNG (KITTI x256), float32 .npy and PFM."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as strategies
from hypothesis.extra.numpy import arrays

from bidastereo.errors import InputError, ReadError, ShapeError
from bidastereo.io import (
    PNG16_MAX_DISPARITY,
    read_disparity,
    read_npy_disparity,
    read_pfm,
    read_png16_disparity,
    write_npy_disparity,
    write_pfm,
    write_png16_disparity,
)

SHAPES = strategies.tuples(strategies.integers(1, 9), strategies.integers(1, 9))
ANY_FLOAT32 = strategies.floats(width=32, allow_nan=True, allow_infinity=True)
PNG16_RANGE = strategies.floats(0.0, PNG16_MAX_DISPARITY, width=32)


def same_bits(first: np.ndarray, second: np.ndarray) -> bool:
    """Exact equality of float32 arrays, NaN payloads and signed zeros included."""
    return (
        first.shape == second.shape
        and first.dtype == second.dtype == np.float32
        and np.array_equal(first.view(np.uint32), second.view(np.uint32))
    )


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, SHAPES, elements=PNG16_RANGE))
def test_png16_round_trip_within_half_a_step(disparity: np.ndarray) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "disparity.png"
        write_png16_disparity(path, disparity)
        decoded = read_png16_disparity(path)
    assert decoded.dtype == np.float32 and decoded.shape == disparity.shape
    assert np.abs(decoded - disparity).max() <= 0.5 / 256 + 1e-6  # well inside 1/256 px


def test_png16_stores_the_kitti_integer(tmp_path: Path) -> None:
    path = tmp_path / "disparity.png"
    write_png16_disparity(path, np.array([[0.0, 1.0, 10.5, PNG16_MAX_DISPARITY]]))
    stored = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16
    np.testing.assert_array_equal(stored, [[0, 256, 2688, 65535]])


def test_png16_accepts_torch_tensors(tmp_path: Path) -> None:
    disparity = torch.full((3, 4), 2.5, requires_grad=True)
    write_png16_disparity(tmp_path / "disparity.png", disparity)
    np.testing.assert_array_equal(read_png16_disparity(tmp_path / "disparity.png"), 2.5)


def test_png16_out_of_range_is_refused_and_nothing_written(tmp_path: Path) -> None:
    path = tmp_path / "disparity.png"
    with pytest.raises(InputError, match=r"reaches 300\.0, above 255\.99609375.*clip=True"):
        write_png16_disparity(path, np.array([[1.0, 300.0]]))
    with pytest.raises(InputError, match="negative"):
        write_png16_disparity(path, np.array([[-0.5, 1.0]]))
    with pytest.raises(InputError, match="NaN"):
        write_png16_disparity(path, np.array([[np.nan, 1.0]]))
    assert list(tmp_path.iterdir()) == []


def test_png16_clip_is_explicit(tmp_path: Path) -> None:
    path = tmp_path / "disparity.png"
    write_png16_disparity(path, np.array([[1.0, 300.0, np.inf]]), clip=True)
    np.testing.assert_array_equal(
        read_png16_disparity(path), [[1.0, PNG16_MAX_DISPARITY, PNG16_MAX_DISPARITY]]
    )


def test_png16_reader_refuses_other_pngs(tmp_path: Path) -> None:
    path = tmp_path / "colour.png"
    cv2.imwrite(str(path), np.zeros((2, 2, 3), dtype=np.uint8))
    with pytest.raises(ReadError, match=r"'.*colour\.png' is not a 16-bit single-channel PNG"):
        read_png16_disparity(path)
    with pytest.raises(ReadError, match=r"'.*absent\.png' does not exist"):
        read_png16_disparity(tmp_path / "absent.png")


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, SHAPES, elements=ANY_FLOAT32))
def test_npy_round_trip_is_exact(disparity: np.ndarray) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "disparity.npy"
        write_npy_disparity(path, disparity)
        assert same_bits(read_npy_disparity(path), disparity)
        assert same_bits(read_disparity(path, "npy"), disparity)


def test_npy_converts_to_float32_and_checks_shape(tmp_path: Path) -> None:
    write_npy_disparity(tmp_path / "a.npy", np.arange(6, dtype=np.int64).reshape(2, 3))
    assert read_npy_disparity(tmp_path / "a.npy").dtype == np.float32
    with pytest.raises(ShapeError, match=r"\[H, W\] map, got shape \(1, 2, 3\)"):
        write_npy_disparity(tmp_path / "b.npy", np.zeros((1, 2, 3)))
    (tmp_path / "c.npy").write_bytes(b"garbage")
    with pytest.raises(ReadError, match=r"cannot decode '.*c\.npy'"):
        read_npy_disparity(tmp_path / "c.npy")


@settings(max_examples=40, deadline=None)
@given(
    arrays(
        np.float32,
        strategies.one_of(SHAPES, SHAPES.map(lambda shape: (*shape, 3))),
        elements=ANY_FLOAT32,
    )
)
def test_pfm_round_trip_is_exact(values: np.ndarray) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "values.pfm"
        write_pfm(path, values)
        assert same_bits(read_pfm(path), values)


def test_pfm_layout_is_little_endian_bottom_row_first(tmp_path: Path) -> None:
    path = tmp_path / "values.pfm"
    values = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype=np.float32)
    write_pfm(path, values)
    content = path.read_bytes()
    header = b"Pf\n3 2\n-1.0\n"
    assert content.startswith(header)
    samples = np.frombuffer(content[len(header) :], dtype="<f4")
    np.testing.assert_array_equal(samples, [4.0, 5.0, 6.0, 1.0, 2.0, 3.0])


def test_pfm_reader_accepts_big_endian(tmp_path: Path) -> None:
    path = tmp_path / "big.pfm"
    rows_bottom_first = np.array([[3.0, 4.0], [1.0, 2.0]], dtype=">f4")
    path.write_bytes(b"Pf\n2 2\n1.0\n" + rows_bottom_first.tobytes())
    np.testing.assert_array_equal(read_pfm(path), [[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(read_disparity(path, "pfm"), [[1.0, 2.0], [3.0, 4.0]])


def test_pfm_reader_refuses_malformed_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(ReadError, match="not a PFM file"):
        read_pfm(path)
    path.write_bytes(b"Pf\n2 2\n-1.0\n" + bytes(12))
    with pytest.raises(ReadError, match="takes 16 bytes of samples, but it holds 12"):
        read_pfm(path)
    write_pfm(tmp_path / "colour.pfm", np.zeros((2, 2, 3)))
    with pytest.raises(ReadError, match="3-channel PFM"):
        read_disparity(tmp_path / "colour.pfm", "pfm")
    with pytest.raises(ShapeError, match="PFM holds"):
        write_pfm(tmp_path / "four.pfm", np.zeros((2, 2, 4)))


@pytest.mark.outside_annotations
def test_read_disparity_dispatches_and_names_problems(tmp_path: Path) -> None:
    write_png16_disparity(tmp_path / "a.png", np.full((2, 3), 4.25))
    np.testing.assert_array_equal(read_disparity(tmp_path / "a.png", "png16"), 4.25)
    with pytest.raises(InputError, match=r"unknown disparity format 'exr'.*'sintel', 'png16'"):
        read_disparity(tmp_path / "a.png", "exr")  # type: ignore[arg-type]
    with pytest.raises(ReadError, match=r"'.*absent\.pfm' does not exist"):
        read_disparity(tmp_path / "absent.pfm", "pfm")
