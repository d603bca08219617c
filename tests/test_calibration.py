"""The calibration readers: a round trip through each format, and one clear error per bad file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bidastereo.geometry.calibration import (
    StereoCalibration,
    calibration_paths,
    read_calibration,
    read_kalibr_calibration,
    read_middlebury_calibration,
    read_opencv_calibration,
    read_ros_calibration,
    write_calibration,
)
from bidastereo.errors import InputError, OutputExistsError, ReadError
from bidastereo.geometry.rectification import Rectification
from rig_helpers import rig_calibration, write_kalibr, write_middlebury, write_ros


def assert_same(found: StereoCalibration, expected: StereoCalibration, coefficients: int | None = None) -> None:
    for name in ("left_matrix", "right_matrix", "rotation", "translation"):
        np.testing.assert_allclose(getattr(found, name), getattr(expected, name), rtol=1e-12, atol=1e-12, err_msg=name)
    for name in ("left_distortion", "right_distortion"):
        count = coefficients or len(getattr(expected, name))
        np.testing.assert_allclose(getattr(found, name)[:count], getattr(expected, name)[:count], atol=1e-15)
    assert found.image_size == expected.image_size
    assert found.model == expected.model


def rectified_rig() -> StereoCalibration:
    return Rectification.from_calibration(rig_calibration()).calibration


# --------------------------------------------------------------------------------- OpenCV
@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
def test_opencv_round_trip(tmp_path: Path, suffix: str):
    calibration = rig_calibration()
    path = write_calibration(tmp_path / f"stereo{suffix}", calibration)
    found = read_calibration(path)
    assert_same(found, calibration)
    assert found.unit == "m" and not found.rectified and str(path) in found.source


def test_opencv_fisheye_round_trip(tmp_path: Path):
    calibration = rig_calibration(model="fisheye")
    assert_same(read_calibration(write_calibration(tmp_path / "fisheye.yml", calibration)), calibration)


def test_opencv_pair_as_stereo_calib_writes_it(tmp_path: Path):
    """intrinsics.yml (M1 D1 M2 D2, here K1/K2) + extrinsics.yml (R T and the rectification), no size."""
    calibration = rig_calibration()
    intrinsics = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("K1", calibration.left_matrix), ("D1", calibration.left_distortion),
                       ("K2", calibration.right_matrix), ("D2", calibration.right_distortion)):  # fmt: skip
        intrinsics.write(key, np.array(value))
    intrinsics.release()
    extrinsics = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    extrinsics.write("R", np.array(calibration.rotation))
    extrinsics.write("T", np.array(calibration.translation).reshape(3, 1))
    extrinsics.write("R1", np.eye(3))  # stereo_calib writes the rectification too; it is recomputed
    extrinsics.release()
    found = read_calibration(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    assert found.image_size is None and found.unit is None  # stereo_calib writes neither
    assert_same(found, calibration.with_image_size(None))
    with pytest.raises(ReadError, match=r"intrinsics\.yml.* has no R"):
        read_opencv_calibration(tmp_path / "intrinsics.yml")


def test_write_calibration_refuses_to_overwrite(tmp_path: Path):
    path = write_calibration(tmp_path / "rig.yml", rig_calibration())
    with pytest.raises(OutputExistsError, match="rig.yml"):
        write_calibration(path, rig_calibration())
    write_calibration(path, rig_calibration(), overwrite=True)
    with pytest.raises(InputError, match="rig.txt"):
        write_calibration(tmp_path / "rig.txt", rig_calibration())


def _edited_opencv(tmp_path: Path, **changes: object) -> Path:
    calibration = rig_calibration()
    path = tmp_path / "bad.yml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    values = {"M1": calibration.left_matrix, "D1": calibration.left_distortion, "M2": calibration.right_matrix,
              "D2": calibration.right_distortion, "R": calibration.rotation,
              "T": np.array(calibration.translation).reshape(3, 1)} | changes  # fmt: skip
    for key, value in values.items():
        if value is not None:
            storage.write(key, np.array(value, dtype=np.float64))
    storage.release()
    return path


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"T": None}, r"bad\.yml' has no T"),
        ({"M1": None}, r"has no M1 \(nor K1\)"),
        ({"M1": np.diag([-300.0, 300.0, 1.0])}, r"bad\.yml.*M1.* focal length that is not positive"),
        ({"R": np.diag([1.0, 1.0, 0.5])}, r"bad\.yml.*R.* is not a rotation"),
        ({"R": np.diag([1.0, 1.0, -1.0])}, r"bad\.yml.*R.* is not a rotation"),
        ({"D2": np.zeros(3)}, r"bad\.yml.*D2 has 3 coefficients"),
        ({"T": np.zeros((3, 1))}, r"bad\.yml.*T is zero"),
    ],
)
def test_bad_opencv_files_name_the_file_and_the_key(tmp_path: Path, changes: dict, message: str):
    path = _edited_opencv(tmp_path, **changes)
    with pytest.raises(ReadError, match=message):
        read_calibration(path)


def test_unreadable_and_missing_files(tmp_path: Path):
    garbage = tmp_path / "calibration.xml"
    garbage.write_text("<opencv_storage><M1>not closed")
    with pytest.raises(ReadError, match="calibration.xml"):
        read_calibration(garbage)
    with pytest.raises(ReadError, match="does not exist"):
        read_calibration(tmp_path / "absent.yml")
    unknown = tmp_path / "other.yaml"
    unknown.write_text("fruit: apple\n")
    with pytest.raises(ReadError, match=r"other\.yaml.*not a calibration"):
        read_calibration(unknown)


def test_the_frames_size_must_be_the_calibrations(tmp_path: Path):
    path = write_calibration(tmp_path / "rig.yml", rig_calibration())
    with pytest.raises(InputError, match=r"rig\.yml.*240x320.*image_width/image_height.*480x640"):
        Rectification.from_calibration(read_calibration(path), (480, 640))


# --------------------------------------------------------------------------------- Kalibr
@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_kalibr_round_trip(tmp_path: Path, model: str):
    calibration = rig_calibration(model=model)
    write_kalibr(tmp_path / "camchain.yaml", calibration)
    found = read_calibration(tmp_path / "camchain.yaml")
    assert_same(found, calibration, coefficients=4)
    assert found is not None and found.unit == "m"
    assert read_kalibr_calibration(tmp_path / "camchain.yaml").model == model


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda text: text.replace("  T_cn_cnm1:\n", "  T_other:\n"), r"camchain\.yaml' cam1 has no T_cn_cnm1"),
        (lambda text: text.replace("distortion_model: radtan", "distortion_model: fov", 1),
         r"camchain\.yaml' cam0: distortion_model 'fov' is not supported"),
        (lambda text: text.replace("camera_model: pinhole", "camera_model: omni", 1), r"cam0: camera_model 'omni'"),
        (lambda text: text.replace("intrinsics: [300.0", "intrinsics: [-300.0", 1), r"cam0.*focal length"),
        (lambda text: text.replace("  - [0.998", "  - [0.5", 1), r"camchain\.yaml'?: cam1 T_cn_cnm1 \(rotation\) is not a rotation"),
        (lambda text: text.replace("resolution: [320, 240]", "resolution: [320]", 1), r"cam0.*resolution must be 2"),
        (lambda text: text + "  bad: [unclosed\n", r"camchain\.yaml' is not valid YAML"),
    ],
)
def test_bad_kalibr_files_name_the_file_and_the_key(tmp_path: Path, edit, message: str):
    path = tmp_path / "camchain.yaml"
    write_kalibr(path, rig_calibration())
    path.write_text(edit(path.read_text()))
    with pytest.raises(ReadError, match=message):
        read_calibration(path)


# --------------------------------------------------------------------------------- ROS camera_info
def test_ros_pair_round_trip(tmp_path: Path):
    rectified = rectified_rig()
    write_ros(tmp_path / "left.yaml", tmp_path / "right.yaml", rectified)
    found = read_calibration(tmp_path / "left.yaml", tmp_path / "right.yaml")
    assert found.rectified and found.unit == "m"
    assert_same(found, rectified)
    geometry = Rectification.from_calibration(found).geometry
    expected = Rectification.from_calibration(rig_calibration()).geometry
    assert geometry.focal_px == pytest.approx(expected.focal_px, rel=1e-12)
    assert geometry.baseline == pytest.approx(expected.baseline, rel=1e-12)
    assert geometry.doffs == 0.0
    with pytest.raises(InputError, match="right camera's file too"):
        read_calibration(tmp_path / "left.yaml")


@pytest.mark.parametrize(
    ("side", "edit", "message"),
    [
        ("left", lambda text: text.replace("projection_matrix:", "projection:"), r"left\.yaml' has no projection_matrix"),
        ("right", lambda text: text.replace("data: [358", "data: [-358").replace("data: [-358", "data: [358", 1),
         r"right\.yaml.*projection_matrix.*focal length"),
        ("right", lambda text: text.replace("image_width: 320", "image_width: 640"), r"image_width/image_height differ"),
        ("right", lambda text: text.replace("image_height: 240\n", ""), r"right\.yaml' has no image_height"),
    ],
)
def test_bad_ros_files_name_the_file_and_the_key(tmp_path: Path, side: str, edit, message: str):
    write_ros(tmp_path / "left.yaml", tmp_path / "right.yaml", rectified_rig())
    path = tmp_path / f"{side}.yaml"
    path.write_text(edit(path.read_text()))
    with pytest.raises(ReadError, match=message):
        read_ros_calibration(tmp_path / "left.yaml", tmp_path / "right.yaml")


def test_swapped_ros_files_are_refused(tmp_path: Path):
    write_ros(tmp_path / "left.yaml", tmp_path / "right.yaml", rectified_rig())
    with pytest.raises(ReadError, match=r"right\.yaml.*look swapped"):
        read_calibration(tmp_path / "right.yaml", tmp_path / "left.yaml")


def test_ros_files_of_cameras_that_are_not_a_rectified_pair(tmp_path: Path):
    rectified = rectified_rig()
    other = StereoCalibration(
        rectified.left_matrix, None, np.diag([400.0, 400.0, 1.0]) + np.array([[0, 0, 150.0], [0, 0, 120.0], [0, 0, 0]]),
        None, np.eye(3), rectified.translation, image_size=rectified.image_size, rectified=True,
    )  # fmt: skip
    write_ros(tmp_path / "left.yaml", tmp_path / "right.yaml", other)
    with pytest.raises(ReadError, match="not those of a rectified pair"):
        read_calibration(tmp_path / "left.yaml", tmp_path / "right.yaml")


# --------------------------------------------------------------------------------- Middlebury
def test_middlebury_round_trip_with_doffs(tmp_path: Path):
    rectified = rectified_rig()
    shifted = StereoCalibration(  # Middlebury's cameras differ in cx: depth = f B / (d + doffs)
        rectified.left_matrix, None, np.array(rectified.right_matrix) + np.array([[0, 0, 25.0], [0, 0, 0], [0, 0, 0]]),
        None, np.eye(3), rectified.translation, image_size=rectified.image_size, rectified=True,
    )  # fmt: skip
    write_middlebury(tmp_path / "calib.txt", shifted)
    found = read_calibration(tmp_path / "calib.txt")
    assert_same(found, shifted)
    assert found.rectified and found.unit == "m"
    geometry = Rectification.from_calibration(found).geometry
    assert geometry.doffs == pytest.approx(25.0)
    disparity = np.array([[10.0, 0.0]], np.float32)
    expected = geometry.focal_px * shifted.baseline / 35.0
    np.testing.assert_allclose(geometry.depth(disparity), [[expected, 0.0]], rtol=1e-6)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda text: text.replace("baseline=", "base="), r"calib\.txt' has no baseline"),
        (lambda text: text.replace("doffs=0.0", "doffs=12.0"), r"calib\.txt'?: doffs = 12 is not cam1's cx minus cam0's"),
        (lambda text: text.replace("width=320", "width=wide"), r"calib\.txt'?: width is not a number"),
        (lambda text: text.replace("cam0=[358", "cam0=[-358"), r"calib\.txt'?: cam0 has a focal length"),
        (lambda text: text.replace("cam1=[", "cam1=[1 2; "), r"calib\.txt'?: cam1 is not a numeric matrix"),
        (lambda text: text + "a line without an equals sign\n", r"calib\.txt' line 13 is not KEY=VALUE"),
    ],
)
def test_bad_middlebury_files_name_the_file_and_the_key(tmp_path: Path, edit, message: str):
    path = tmp_path / "calib.txt"
    write_middlebury(path, rectified_rig())
    path.write_text(edit(path.read_text()))
    with pytest.raises(ReadError, match=message):
        read_middlebury_calibration(path)


def test_a_single_file_format_takes_no_second_file(tmp_path: Path):
    write_middlebury(tmp_path / "calib.txt", rectified_rig())
    with pytest.raises(InputError, match="holds both cameras"):
        read_calibration(tmp_path / "calib.txt", tmp_path / "calib.txt")


def test_the_calibration_is_frozen_and_its_arrays_read_only():
    calibration = rig_calibration()
    with pytest.raises(AttributeError):
        calibration.unit = "mm"
    with pytest.raises(ValueError):
        calibration.rotation[0, 0] = 2.0


def test_a_calibration_is_one_file_or_a_pair():
    assert calibration_paths("rig.yml") == (Path("rig.yml"),)
    assert calibration_paths(Path("rig.yml")) == (Path("rig.yml"),)
    assert calibration_paths(["intrinsics.yml", Path("extrinsics.yml")]) == (Path("intrinsics.yml"), Path("extrinsics.yml"))
    for files, shown in ((["a.yml", "b.yml", "c.yml"], "got 3: a.yml b.yml c.yml"), ((), "got 0: none")):
        with pytest.raises(InputError, match=f"one file or a pair of files .*{shown}"):
            calibration_paths(files)
