"""Sintel ground truth: the RGB-encoded disparity PNG and the occlusion mask."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from io_helpers import write_image

from bidastereo.errors import ReadError
from bidastereo.io import read_disparity, read_sintel_disparity, read_sintel_occlusion


def encode_sintel(disparity: np.ndarray) -> np.ndarray:
    """The Sintel encoding, as RGB: R = d / 4, G = (d * 2^6) % 256, B = (d * 2^14) % 256."""
    scaled = np.floor(disparity.astype(np.float64) * 2**14).astype(np.int64)
    red = scaled >> 16
    green = (scaled >> 8) & 255
    blue = scaled & 255
    return np.stack([red, green, blue], axis=-1).astype(np.uint8)


def test_sintel_disparity_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    disparity = rng.integers(0, 1024 * 2**14, size=(5, 7)) / 2**14  # on the 1/16384 grid
    path = write_image(tmp_path / "frame_0001.png", encode_sintel(disparity))
    decoded = read_sintel_disparity(path)
    assert decoded.dtype == np.float32 and decoded.shape == (5, 7)
    np.testing.assert_array_equal(decoded, disparity.astype(np.float32))
    np.testing.assert_array_equal(read_disparity(path, "sintel"), decoded)


def test_sintel_channels_are_read_in_rgb_order(tmp_path: Path) -> None:
    rgb = np.array([[[1, 0, 0], [0, 1, 0], [0, 0, 1]]], dtype=np.uint8)
    decoded = read_sintel_disparity(write_image(tmp_path / "d.png", rgb))
    np.testing.assert_array_equal(decoded, [[4.0, 1 / 64, 1 / 16384]])


def test_sintel_disparity_refuses_other_images(tmp_path: Path) -> None:
    path = tmp_path / "grey.png"
    cv2.imwrite(str(path), np.zeros((2, 2), dtype=np.uint8))
    with pytest.raises(ReadError, match=r"'.*grey\.png' is not a Sintel disparity PNG"):
        read_sintel_disparity(path)


@pytest.mark.parametrize("occluded_value", [1, 255])
def test_sintel_occlusion_mask(tmp_path: Path, occluded_value: int) -> None:
    mask = np.array([[0, occluded_value], [occluded_value, 0]], dtype=np.uint8)
    path = tmp_path / "occlusion.png"
    cv2.imwrite(str(path), mask)
    occluded = read_sintel_occlusion(path)
    assert occluded.dtype == np.bool_
    np.testing.assert_array_equal(occluded, [[False, True], [True, False]])
    with pytest.raises(ReadError, match=r"'.*absent\.png' does not exist"):
        read_sintel_occlusion(tmp_path / "absent.png")
