"""The check before predicting: it stops a pair that is not rectified and a swapped one, and lets the
rectified pairs of the tests through (synthetic clips, the real frames of ../shared/real-demo)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from requirements import skip_unless_required

from bidastereo.errors import InputError
from bidastereo.io import open_stereo
from bidastereo.geometry.rectification import Rectification
from bidastereo.geometry.rectification_check import MAX_MEDIAN_DY, check_rectification, measure_rectification
from bidastereo.training.synthetic import QUICK_START, SceneOptions, generate_clip
from rig_helpers import render_rig, rotation

DEMO = Path(__file__).resolve().parents[2] / "shared" / "real-demo"


def synthetic_pairs(seed: int, options: SceneOptions | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    clip = generate_clip(seed, options)
    return list(zip(clip.left, clip.right))


def rotated(pairs, degrees: tuple[float, float, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The right views turned by ``degrees`` about their centre: the homography K R K^-1 of a
    camera rotated in place (focal length: the width)."""
    height, width = pairs[0][0].shape[:2]
    camera = np.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]])
    homography = camera @ rotation(degrees) @ np.linalg.inv(camera)
    return [(left, cv2.warpPerspective(right, homography, (width, height))) for left, right in pairs]


@pytest.fixture(scope="module")
def demo() -> Path:
    if not (DEMO / "left").is_dir():
        skip_unless_required(f"real demo frames not found at {DEMO}", "BIDASTEREO_REQUIRE_REFERENCE")
    return DEMO


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_synthetic_clips_pass(seed: int):
    for options in (None, QUICK_START):
        measured = check_rectification(synthetic_pairs(seed, options))
        assert measured.conclusive and measured.median_dy <= 0.5 and measured.negative_share < 0.1


def test_the_real_frames_pass_well_under_a_second(demo: Path):
    measured = check_rectification(open_stereo(demo / "left", demo / "right"))
    assert measured.conclusive and measured.median_dy <= 0.5 and measured.negative_share < 0.1
    assert measured.seconds < 1.0


@pytest.mark.parametrize("degrees", [(2.0, 0.0, 0.0), (0.0, 0.0, 1.5), (1.0, -2.0, 1.0)])
def test_a_rotated_pair_is_stopped_saying_what_was_measured(degrees: tuple[float, float, float]):
    pairs = rotated(synthetic_pairs(0), degrees)
    measured = measure_rectification(pairs)
    assert measured.conclusive and measured.median_dy > MAX_MEDIAN_DY
    with pytest.raises(InputError, match=r"does not look rectified.*median vertical offset.* is \d+\.\d px") as error:
        check_rectification(pairs)
    assert "calibration=" in str(error.value) and "--" not in str(error.value)  # the library's words
    assert error.value.cli_hint == "--calibration FILE, --rectify auto, or --no-rectification-check"


def test_a_swapped_pair_is_stopped(demo: Path):
    for pairs in (
        [(right, left) for left, right in synthetic_pairs(1)],
        [(right, left) for left, right in open_stereo(demo / "left", demo / "right")],
    ):
        with pytest.raises(InputError, match=r"looks swapped: \d+% of \d+ matched features.*Pass the left view first") as error:
            check_rectification(pairs)
        assert error.value.cli_hint == "swap LEFT and RIGHT, or --no-rectification-check"


def test_the_rendered_rig_is_stopped_until_rectified():
    rig = render_rig()
    with pytest.raises(InputError, match="does not look rectified"):
        check_rectification([(rig.left.image, rig.right.image)])
    left, right = Rectification.from_calibration(rig.calibration).rectify(rig.left.image, rig.right.image)
    assert check_rectification([(left, right)]).median_dy < 0.5
    with pytest.raises(InputError, match="looks swapped"):
        check_rectification([(right, left)])


def test_too_few_features_to_tell_let_the_input_through(caplog: pytest.LogCaptureFixture):
    flat = np.full((64, 80, 3), 128, np.uint8)
    with caplog.at_level(logging.WARNING, logger="bidastereo"):
        measured = check_rectification([(flat, flat)] * 3)
    assert not measured.conclusive and measured.frames == 3
    assert "too few to tell" in caplog.text


def test_the_check_reads_only_the_first_frames():
    pairs = synthetic_pairs(0)
    read = []

    def counted():
        for pair in pairs:
            read.append(1)
            yield pair

    measured = measure_rectification(counted(), frames=2)
    assert measured.frames <= 2 and len(read) <= 2
