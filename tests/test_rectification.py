"""Rectification on a ray-cast rig that is not rectified, against its exact geometry (tests/rig_helpers.py):
rows after rectification, depth on the original left grid, points in the original left camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bidastereo import DisparityResult
from bidastereo.geometry.calibration import StereoCalibration, read_calibration, write_calibration
from bidastereo.errors import InputError, ShapeError
from bidastereo.io import RectifiedStereo, open_stereo, write_rgb_png
from bidastereo.geometry.rectification import Rectification, estimate_rectification
from model_helpers import tiny_model
from rig_helpers import (
    HEIGHT,
    WIDTH,
    RenderedRig,
    render_rig,
    rectified_disparity,
    rig_calibration,
    write_kalibr,
    write_middlebury,
    write_ros,
)


@pytest.fixture(scope="module")
def rig() -> RenderedRig:
    return render_rig()


@pytest.fixture(scope="module")
def fisheye_rig() -> RenderedRig:
    return render_rig(rig_calibration(model="fisheye"))


def correspondences(rig: RenderedRig) -> tuple[np.ndarray, np.ndarray]:
    """Every left pixel seen by both cameras and the exact right position of its point."""
    rows, columns = np.nonzero(rig.seen_by_both)
    return np.stack([columns, rows], axis=1).astype(np.float64), rig.right_pixels[rig.seen_by_both]


def inside_surfaces(view) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood sees one surface only: away from depth edges, where a pixel of
    the original grid can fall between a foreground and a background sample of the rectified one."""
    ids = view.ids.astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    return cv2.dilate(ids, kernel) == cv2.erode(ids, kernel)


def calibration_file(tmp_path: Path, calibration: StereoCalibration, format_name: str) -> Path:
    if format_name == "kalibr":
        write_kalibr(tmp_path / "camchain.yaml", calibration)
        return tmp_path / "camchain.yaml"
    return write_calibration(tmp_path / f"rig.{format_name}", calibration)


@pytest.mark.parametrize("format_name", ["yml", "xml", "json", "kalibr"])
@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_rectification_puts_exact_correspondences_on_one_row(
    tmp_path: Path, rig: RenderedRig, fisheye_rig: RenderedRig, model: str, format_name: str
):
    rendered = fisheye_rig if model == "fisheye" else rig
    rectification = Rectification.from_calibration(read_calibration(calibration_file(tmp_path, rendered.calibration, format_name)))
    left, right = correspondences(rendered)
    before = np.abs(left[:, 1] - right[:, 1])
    assert np.median(before) > 3.0  # the rig is far from rectified: several pixels
    rectified_left, rectified_right = rectification.rectify_points(left, "left"), rectification.rectify_points(right, "right")
    after = np.abs(rectified_left[:, 1] - rectified_right[:, 1])
    assert after.max() < 0.1
    assert (rectified_left[:, 0] - rectified_right[:, 0]).min() > 0  # left view on the left: disparities > 0


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_depth_on_the_original_left_grid_is_the_rendered_depth(rig: RenderedRig, fisheye_rig: RenderedRig, model: str):
    rig = fisheye_rig if model == "fisheye" else rig
    rectification = Rectification.from_calibration(rig.calibration)
    depth = rectification.depth_on_left(rectified_disparity(rig, rectification))
    assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
    seen = rig.seen_by_both
    known = seen & (depth > 0)
    assert known.sum() > 0.7 * seen.sum()  # alpha=0 cuts the borders off the rectified frames
    error = np.abs(depth - rig.left.depth) / rig.left.depth
    smooth = known & inside_surfaces(rig.left)
    assert error[smooth].max() < 0.01
    assert (known & ~smooth).sum() < 0.05 * known.sum()  # the depth-edge pixels left out are few
    assert np.all(depth[~np.isfinite(rig.left.depth) | (depth == 0)] == 0)


def test_alpha_one_keeps_every_original_pixel(rig: RenderedRig):
    whole = Rectification.from_calibration(rig.calibration, alpha=1.0)
    cropped = Rectification.from_calibration(rig.calibration, alpha=0.0)
    seen = rig.seen_by_both
    coverage = [
        ((r.depth_on_left(rectified_disparity(rig, r)) > 0) & seen).sum() / seen.sum() for r in (cropped, whole)
    ]
    assert coverage[1] > 0.99 > coverage[0]
    left, _ = whole.rectify(rig.left.image, rig.right.image)
    assert (left.sum(axis=-1) == 0).mean() > 0.01  # the black border alpha=1 brings


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_points_are_the_rendered_points_in_the_left_camera(rig: RenderedRig, fisheye_rig: RenderedRig, model: str):
    rig = fisheye_rig if model == "fisheye" else rig
    rectification = Rectification.from_calibration(rig.calibration)
    disparity = rectified_disparity(rig, rectification)
    points = rectification.points_on_left(disparity)
    known = rig.seen_by_both & (points[..., 2] > 0) & inside_surfaces(rig.left)
    error = np.linalg.norm(points[known] - rig.left.points[known], axis=-1) / rig.left.depth[known]
    assert error.max() < 0.01
    left, _ = rectification.rectify(rig.left.image, rig.right.image)
    cloud = rectification.point_cloud(disparity, left, max_depth=8.0)
    assert len(cloud.points) == ((points[..., 2] > 0) & (points[..., 2] <= 8.0)).sum()
    assert cloud.colours.dtype == np.uint8 and cloud.points.dtype == np.float32


def test_rectified_formats_are_not_remapped(tmp_path: Path, rig: RenderedRig):
    rectification = Rectification.from_calibration(rig.calibration)
    write_ros(tmp_path / "left.yaml", tmp_path / "right.yaml", rectification.calibration)
    write_middlebury(tmp_path / "calib.txt", rectification.calibration)
    for files in ((tmp_path / "left.yaml", tmp_path / "right.yaml"), (tmp_path / "calib.txt",)):
        identity = Rectification.from_calibration(read_calibration(*files))
        left, right = identity.rectify(rig.left.image, rig.right.image)
        assert left is rig.left.image and right is rig.right.image
        assert identity.geometry.focal_px == pytest.approx(rectification.geometry.focal_px)
        assert identity.geometry.baseline == pytest.approx(rectification.geometry.baseline)
        disparity = rectified_disparity(rig, rectification)
        np.testing.assert_allclose(identity.depth_on_left(disparity), rectification.geometry.depth(disparity), rtol=1e-5)


def test_the_reader_stage(tmp_path: Path, rig: RenderedRig):
    for side, image in (("left", rig.left.image), ("right", rig.right.image)):
        (tmp_path / side).mkdir()
        for name in ("a1", "a2"):
            write_rgb_png(tmp_path / side / f"{name}.png", image)
    path = write_calibration(tmp_path / "rig.yml", rig.calibration)
    reader = open_stereo(tmp_path / "left", tmp_path / "right", calibration=path)
    assert isinstance(reader, RectifiedStereo) and reader.frame_count == 2
    assert reader.frame_names == ["a1", "a2"] and reader.frame_name(1) == "a2"
    expected = Rectification.from_calibration(rig.calibration).rectify(rig.left.image, rig.right.image)
    for left, right in reader:
        np.testing.assert_array_equal(left, expected[0])
        np.testing.assert_array_equal(right, expected[1])
    with pytest.raises(InputError, match="resize cannot be combined"):
        open_stereo(tmp_path / "left", tmp_path / "right", calibration=path, resize=(120, 160))
    small = write_calibration(tmp_path / "small.yml", rig.calibration.with_image_size((120, 160)))
    with pytest.raises(ShapeError, match=r"small\.yml.*120x160.*image_width/image_height.*240x320"):
        open_stereo(tmp_path / "left", tmp_path / "right", calibration=small)


@pytest.mark.slow
def test_depth_needs_no_arguments_with_a_calibrated_input(tmp_path: Path, rig: RenderedRig):
    for side, image in (("left", rig.left.image), ("right", rig.right.image)):
        (tmp_path / side).mkdir()
        write_rgb_png(tmp_path / side / "a.png", image)
    reader = open_stereo(tmp_path / "left", tmp_path / "right", calibration=rig.calibration)
    result = tiny_model().predict(reader)
    geometry = reader.geometry
    assert result.geometry == geometry
    expected = geometry.focal_px * geometry.baseline / result.disparity.clamp(min=1e-6)
    np.testing.assert_allclose(result.depth().numpy(), torch.where(result.disparity > 0, expected, 0).numpy(), rtol=1e-5)
    np.testing.assert_allclose(result.depth(10.0, 2.0).numpy(), result.depth(10.0, baseline=2.0).numpy())
    with pytest.raises(InputError, match="both focal_px and baseline"):
        result.depth(10.0)
    plain = DisparityResult(result.disparity, {}, 1.0)
    with pytest.raises(InputError, match="needs focal_px and baseline"):
        plain.depth()


def test_an_estimated_rectification(rig: RenderedRig):
    rectification, residual = estimate_rectification([(rig.left.image, rig.right.image)])
    # A homography cannot undo lens distortion: the residual is a fraction of a pixel, not 0.
    assert residual < 1.0 and rectification.geometry is None and rectification.calibration is None
    left, right = correspondences(rig)
    rectified_left, rectified_right = rectification.rectify_points(left, "left"), rectification.rectify_points(right, "right")
    assert np.median(np.abs(rectified_left[:, 1] - rectified_right[:, 1])) < 1.0  # before: several pixels
    assert np.mean(rectified_left[:, 0] - rectified_right[:, 0] > 0) > 0.99
    with pytest.raises(InputError, match="relative only"):
        rectification.depth_on_left(np.ones((HEIGHT, WIDTH), np.float32))


def test_a_rectification_from_homographies_warps_as_opencv_does(rig: RenderedRig):
    shift = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # the right view 3 px to the right
    rectification = Rectification.from_homographies((HEIGHT, WIDTH), np.eye(3), shift, source="two homographies")
    left, right = rectification.rectify(rig.left.image, rig.right.image)
    assert np.array_equal(left, rig.left.image) and rectification.geometry is None
    expected = cv2.warpPerspective(rig.right.image, shift, (WIDTH, HEIGHT))
    assert np.abs(right[:, 4:].astype(int) - expected[:, 4:].astype(int)).max() <= 1
    points = np.array([[10.0, 20.0], [30.5, 7.25]])
    assert np.allclose(rectification.rectify_points(points, "right"), points + [3.0, 0.0])
    with pytest.raises(InputError, match="finite 3x3 matrices"):
        Rectification.from_homographies((HEIGHT, WIDTH), np.eye(3), np.eye(2), source="bad")


def test_an_estimate_needs_texture():
    flat = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    with pytest.raises(InputError, match="too little texture"):
        estimate_rectification([(flat, flat)])


def test_rigs_this_library_cannot_rectify_are_refused():
    calibration = rig_calibration()
    swapped = StereoCalibration(
        calibration.left_matrix, None, calibration.right_matrix, None, np.eye(3), (0.25, 0.0, 0.0), source="'rig.yml'"
    )
    with pytest.raises(InputError, match=r"'rig\.yml'.*right camera sits to the left.*look swapped"):
        Rectification.from_calibration(swapped, (HEIGHT, WIDTH))
    vertical = StereoCalibration(
        calibration.left_matrix, None, calibration.right_matrix, None, np.eye(3), (0.0, -0.25, 0.0), source="'rig.yml'"
    )
    with pytest.raises(InputError, match=r"'rig\.yml'.*not mostly horizontal"):
        Rectification.from_calibration(vertical, (HEIGHT, WIDTH))
    with pytest.raises(InputError, match="alpha must be"):
        Rectification.from_calibration(calibration, alpha=1.5)
