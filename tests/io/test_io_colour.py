"""Colourised disparity on a fixed scale, and the colourizer that fixes its scale once."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bidastereo.errors import InputError, ShapeError
from bidastereo.io import DisparityColorizer, colorize_disparity, read_rgb_image, write_rgb_png


def inferno(levels: np.ndarray) -> np.ndarray:
    """OpenCV's INFERNO colours of uint8 levels, in RGB order."""
    return cv2.applyColorMap(levels.astype(np.uint8), cv2.COLORMAP_INFERNO)[:, :, ::-1]


def test_colours_follow_the_fixed_scale() -> None:
    disparity = np.array([[0.0, 5.0, 10.0, 20.0, -3.0, np.nan]], dtype=np.float32)
    image = colorize_disparity(disparity, max_disparity=10.0)
    assert image.dtype == np.uint8 and image.shape == (1, 6, 3)
    expected_levels = np.array([[0, 128, 255, 255, 0, 0]])  # clamped outside, NaN -> first colour
    np.testing.assert_array_equal(image, inferno(expected_levels))


def test_output_is_rgb() -> None:
    top = colorize_disparity(np.array([[10.0]]), max_disparity=10.0)[0, 0]
    assert top[0] > 200 and top[2] < 200  # INFERNO ends pale yellow: much red, little blue


def test_same_value_gets_the_same_colour_in_every_frame() -> None:
    narrow = np.array([[4.0, 5.0]])
    wide = np.array([[4.0, 50.0]])
    first = colorize_disparity(narrow, max_disparity=64.0)
    second = colorize_disparity(wide, max_disparity=64.0)
    np.testing.assert_array_equal(first[0, 0], second[0, 0])  # no per-frame normalisation


def test_min_disparity_and_bad_scales() -> None:
    image = colorize_disparity(np.array([[2.0, 6.0]]), max_disparity=6.0, min_disparity=2.0)
    np.testing.assert_array_equal(image, inferno(np.array([[0, 255]])))
    with pytest.raises(InputError, match="must be greater than min_disparity"):
        colorize_disparity(np.zeros((2, 2)), max_disparity=1.0, min_disparity=1.0)
    with pytest.raises(ShapeError, match=r"\[H, W\] map"):
        colorize_disparity(np.zeros((2, 2, 2)), max_disparity=1.0)


def test_colorizer_fixes_the_scale_from_the_first_window_and_keeps_it() -> None:
    colorizer = DisparityColorizer(percentile=100.0)
    window = np.stack([np.full((2, 2), 10.0), np.full((2, 2), 40.0)])
    images = colorizer(window)
    assert images.shape == (2, 2, 2, 3)
    assert colorizer.max_disparity == 40.0
    later = colorizer(np.full((2, 2), 80.0))  # a larger value later does not move the scale
    assert colorizer.max_disparity == 40.0
    np.testing.assert_array_equal(later, colorize_disparity(np.full((2, 2), 80.0), 40.0))


def test_colorizer_percentile_ignores_outliers() -> None:
    disparity = np.full((20, 20), 20.0)
    disparity[0, 0] = 1000.0
    colorizer = DisparityColorizer()
    colorizer.fix_scale(disparity)
    assert colorizer.max_disparity == pytest.approx(20.0)


def test_colorizer_with_a_given_scale_and_degenerate_input() -> None:
    given = DisparityColorizer(max_disparity=32.0)
    given(np.full((2, 2), 99.0))
    assert given.max_disparity == 32.0
    flat = DisparityColorizer(min_disparity=0.0)
    flat(np.full((2, 2), np.nan))
    assert flat.max_disparity == 1.0
    with pytest.raises(InputError, match="percentile"):
        DisparityColorizer(percentile=0.0)


def test_rgb_png_round_trip(tmp_path: Path) -> None:
    image = colorize_disparity(np.linspace(0, 10, 12).reshape(3, 4), max_disparity=10.0)
    write_rgb_png(tmp_path / "colour.png", image)
    np.testing.assert_array_equal(read_rgb_image(tmp_path / "colour.png"), image)
    with pytest.raises(InputError, match="uint8"):
        write_rgb_png(tmp_path / "float.png", image.astype(np.float32))
