"""The real-frame measures of ``benchmarks/quality.py``: agreement with SGBM where its left-right check passes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quality():
    spec = importlib.util.spec_from_file_location("quality", ROOT / "benchmarks" / "quality.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def occluding_pair() -> tuple[np.ndarray, np.ndarray]:
    """Background at disparity 2, a foreground strip at disparity 6: columns 10-19 of the left view,
    4-13 of the right view. Left columns 6-9 are background the foreground hides from the right camera."""
    left, right = np.full((3, 30), 2.0), np.full((3, 30), 2.0)
    left[:, 10:20], right[:, 4:14] = 6.0, 6.0
    return left, right


def test_a_disparity_equal_to_the_reference_agrees_everywhere(quality):
    reference = np.random.default_rng(0).uniform(0, 20, size=(2, 8, 12))
    mask = np.ones(reference.shape, bool)
    assert quality.within_shares(reference.copy(), reference, mask) == {1: 1.0, 3: 1.0}


def test_a_disparity_off_by_2_px_is_within_3_px_but_not_1(quality):
    reference = np.random.default_rng(1).uniform(0, 20, size=(2, 8, 12))
    mask = np.zeros(reference.shape, bool)
    mask[:, 2:6] = True
    shifted = reference + 2.0
    shifted[~mask] = reference[~mask]  # pixels outside the mask do not count
    assert quality.within_shares(shifted, reference, mask) == {1: 0.0, 3: 1.0}
    assert all(np.isnan(v) for v in quality.within_shares(shifted, reference, np.zeros_like(mask)).values())


def test_the_lr_check_marks_an_occlusion_inconsistent(quality):
    left, right = occluding_pair()
    consistent = quality.lr_consistent(left, right)
    assert not consistent[:, 6:10].any()  # occluded: their match lands on the foreground
    assert not consistent[:, :2].any()  # their match falls outside the right view
    assert consistent[:, 2:6].all() and consistent[:, 10:].all()
    left[1, 25] = np.nan
    right[2, 18] = np.nan  # the match of left column 20
    consistent = quality.lr_consistent(left, right)
    assert not consistent[1, 25] and not consistent[2, 20] and consistent[2, 21]


def test_holes_take_the_background_disparity(quality):
    left, _ = occluding_pair()
    left[:, 6:10] = np.nan  # what a matcher leaves where the left-right check fails
    left[0, :4] = np.nan  # no value to the left: the one to the right
    left[2] = np.nan
    filled = quality.fill_holes(left)
    assert (filled[:2, 6:10] == 2.0).all() and (filled[0, :4] == 2.0).all() and (filled[2] == 0.0).all()
    assert (filled[:2, 10:20] == 6.0).all()


def test_sgbm_right_view_disparity_sees_the_same_shift(quality):
    """A texture shifted by 8 px: SGBM's right-view disparity is 8 too, and the pair passes the check."""
    texture = np.random.default_rng(2).integers(0, 256, size=(48, 104, 3)).astype(np.uint8)
    texture = np.repeat(np.repeat(texture, 2, axis=0), 2, axis=1)  # blobs of 2x2 px: matchable
    left, right = texture[None, :, 16:144], texture[None, :, 24:152]  # right pixel x shows left pixel x + 8
    left_view = quality.sgbm_video(left, right, 32)
    right_view = quality.sgbm_right_video(left, right, 32)
    middle = (slice(None), slice(16, -16), slice(40, -40))
    assert np.nanmedian(left_view[middle]) == pytest.approx(8, abs=0.5)
    assert np.nanmedian(right_view[middle]) == pytest.approx(8, abs=0.5)
    assert quality.lr_consistent(left_view, right_view)[middle].mean() > 0.9
