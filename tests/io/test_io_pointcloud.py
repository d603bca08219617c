"""write_ply / read_ply: vertex count, back-projected coordinates and colours."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bidastereo.errors import ReadError, ShapeError
from bidastereo.io import read_ply, write_ply

FOCAL_PX = 100.0
BASELINE = 0.5


def scene() -> tuple[np.ndarray, np.ndarray]:
    """A 2x3 disparity with one invalid pixel, and an image coloured by pixel index."""
    disparity = np.array([[1.0, 2.0, 0.0], [5.0, 10.0, 4.0]], dtype=np.float32)
    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3) * 10
    return disparity, image


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
def test_ply_has_one_vertex_per_valid_pixel_in_place(tmp_path: Path, binary: bool) -> None:
    disparity, image = scene()
    path = write_ply(tmp_path / "cloud.ply", disparity, image, FOCAL_PX, BASELINE, binary=binary)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert ("binary_little_endian" in header) == binary
    cloud = read_ply(path)
    assert cloud.points.shape == (5, 3) and cloud.points.dtype == np.float32
    assert cloud.colours.shape == (5, 3) and cloud.colours.dtype == np.uint8
    # Pixel (u=2, v=1): d=4 -> Z = 100 * 0.5 / 4 = 12.5; cx = 1, cy = 0.5 (the image centre).
    last = cloud.points[-1]
    np.testing.assert_allclose(last, [(2 - 1) * 12.5 / 100, (1 - 0.5) * 12.5 / 100, 12.5])
    np.testing.assert_array_equal(cloud.colours[-1], image[1, 2])
    # Row-major order over the valid pixels: (0,0), (0,1), (1,0), (1,1), (1,2).
    np.testing.assert_allclose(cloud.points[:, 2], [50.0, 25.0, 10.0, 5.0, 12.5])


def test_ply_principal_point_and_max_depth(tmp_path: Path) -> None:
    disparity, image = scene()
    path = write_ply(
        tmp_path / "cloud.ply", disparity, image, FOCAL_PX, BASELINE, cx=0.0, cy=0.0, max_depth=20.0
    )
    cloud = read_ply(path)
    np.testing.assert_allclose(cloud.points[:, 2], [10.0, 5.0, 12.5])  # 50 and 25 are too far
    np.testing.assert_allclose(cloud.points[0], [0.0, 10.0 / 100, 10.0])  # pixel (u=0, v=1)


def test_ply_with_no_valid_pixel_is_empty(tmp_path: Path) -> None:
    _, image = scene()
    for binary in (True, False):
        path = tmp_path / f"empty-{binary}.ply"
        write_ply(path, np.zeros((2, 3)), image, FOCAL_PX, BASELINE, binary=binary)
        assert read_ply(path).points.shape == (0, 3)


def test_ply_errors(tmp_path: Path) -> None:
    disparity, image = scene()
    with pytest.raises(ShapeError, match=r"image is 2x2 \(HxW\) but disparity is 2x3"):
        write_ply(tmp_path / "a.ply", disparity, image[:, :2], FOCAL_PX, BASELINE)
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    with pytest.raises(ReadError, match="not a PLY file"):
        read_ply(tmp_path / "bad.ply")
    path = write_ply(tmp_path / "cut.ply", disparity, image, FOCAL_PX, BASELINE)
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(ReadError, match=r"declares 5 vertices \(75 bytes\)"):
        read_ply(path)
