"""StereoFrameFolders, natural sorting, resizing and open_stereo's choice of reader."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from io_helpers import solid_frame, write_image, write_video

from bidastereo.errors import InputError, ReadError, ShapeError
from bidastereo.io import (
    SideBySideVideo,
    StereoFrameFolders,
    StereoVideoFiles,
    natural_sort_key,
    open_stereo,
)


def make_folders(
    root: Path,
    left_names: list[str],
    right_names: list[str] | None = None,
    size: tuple[int, int] = (8, 12),
) -> tuple[Path, Path]:
    """Folders of solid-colour images: left frame i is (10 i, 100, 200), right (200, 100, 10 i)."""
    left_dir, right_dir = root / "left", root / "right"
    left_dir.mkdir()
    right_dir.mkdir()
    for index, name in enumerate(left_names):
        write_image(left_dir / name, solid_frame(*size, (10 * index, 100, 200)))
    for index, name in enumerate(right_names if right_names is not None else left_names):
        write_image(right_dir / name, solid_frame(*size, (200, 100, 10 * index)))
    return left_dir, right_dir


def test_natural_sort_puts_frame2_before_frame10() -> None:
    names = ["frame10.png", "frame2.png", "Frame1.png", "frame2b.png", "a.png"]
    assert sorted(names, key=natural_sort_key) == [
        "a.png",
        "Frame1.png",
        "frame2.png",
        "frame2b.png",
        "frame10.png",
    ]


def test_folders_yield_rgb_pairs_in_natural_order(tmp_path: Path) -> None:
    names = ["frame1.png", "frame2.png", "frame10.png"]
    left_dir, right_dir = make_folders(tmp_path, names)
    reader = StereoFrameFolders(left_dir, right_dir)
    assert len(reader) == 3
    assert reader.frame_count == 3
    assert reader.frame_names == ["frame1", "frame2", "frame10"]
    assert reader.frame_name(2) == "frame10"
    pairs = list(reader)
    assert len(pairs) == 3
    for index, (left, right) in enumerate(pairs):
        assert left.dtype == np.uint8 and left.shape == (8, 12, 3)
        assert tuple(left[0, 0]) == (10 * index, 100, 200)  # RGB, not BGR
        assert tuple(right[0, 0]) == (200, 100, 10 * index)
    assert len(list(reader)) == 3  # iterating again starts over


def test_folders_read_jpg_and_skip_other_files(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["a1.jpg", "a2.JPEG"], ["b1.png", "b2.jpg"])
    (left_dir / "notes.txt").write_text("not a frame")
    (left_dir / ".hidden.png").write_bytes(b"")
    reader = StereoFrameFolders(left_dir, right_dir)
    assert reader.frame_names == ["a1", "a2"]
    left, _ = next(iter(reader))
    assert np.abs(left[0, 0].astype(int) - (0, 100, 200)).max() <= 4  # JPEG is lossy


def test_folders_with_different_counts_are_refused(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(
        tmp_path, [f"{index}.png" for index in range(4)], [f"{index}.png" for index in range(3)]
    )
    with pytest.raises(InputError, match="left has 4 frames, right has 3"):
        StereoFrameFolders(left_dir, right_dir)


def test_missing_and_empty_folders_are_named(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReadError, match="left folder '.*nowhere' does not exist"):
        StereoFrameFolders(tmp_path / "nowhere", tmp_path / "empty")
    left_dir, _ = make_folders(tmp_path, ["1.png"])
    with pytest.raises(ReadError, match="right folder '.*empty' has no"):
        StereoFrameFolders(left_dir, tmp_path / "empty")


def test_unreadable_image_names_the_file(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png", "2.png"])
    (right_dir / "2.png").write_bytes(b"this is not a png")
    reader = StereoFrameFolders(left_dir, right_dir)  # lazy: construction still succeeds
    frames = iter(reader)
    next(frames)
    with pytest.raises(ReadError, match=r"cannot decode image file '.*right.2\.png'"):
        next(frames)


def test_frame_of_another_size_names_the_file_and_both_sizes(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png", "2.png"])
    write_image(left_dir / "2.png", solid_frame(6, 12, (0, 0, 0)))
    expected = r"'.*left.2\.png' is 6x12 \(HxW\), but the first frame '.*1\.png' is 8x12"
    with pytest.raises(ShapeError, match=expected):
        list(StereoFrameFolders(left_dir, right_dir))


def test_left_right_size_mismatch_names_both(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png"])
    write_image(right_dir / "1.png", solid_frame(8, 10, (0, 0, 0)))
    with pytest.raises(ShapeError, match=r"right frame '.*1\.png' is 8x10.*left frame .* is 8x12"):
        list(StereoFrameFolders(left_dir, right_dir))


def test_duplicate_stems_are_refused(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png", "1.jpg"], ["1.png", "2.png"])
    with pytest.raises(InputError, match="several images named '1'"):
        StereoFrameFolders(left_dir, right_dir)


def test_resize_uses_area_when_shrinking_and_linear_when_growing(tmp_path: Path) -> None:
    left_dir, right_dir = tmp_path / "left", tmp_path / "right"
    left_dir.mkdir()
    right_dir.mkdir()
    image = np.random.default_rng(0).integers(0, 256, (8, 12, 3), dtype=np.uint8)
    write_image(left_dir / "1.png", image)
    write_image(right_dir / "1.png", image)
    [(small, _)] = StereoFrameFolders(left_dir, right_dir, resize=(4, 6))
    np.testing.assert_array_equal(small, cv2.resize(image, (6, 4), interpolation=cv2.INTER_AREA))
    [(large, _)] = StereoFrameFolders(left_dir, right_dir, resize=(16, 18))
    expected = cv2.resize(image, (18, 16), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(large, expected)


@pytest.mark.outside_annotations
@pytest.mark.parametrize("resize", [(0, 4), (4,), "4x4", (4.0, 4), (True, 4)])
def test_bad_resize_is_refused(tmp_path: Path, resize: object) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png"])
    with pytest.raises(InputError, match="resize must be"):
        StereoFrameFolders(left_dir, right_dir, resize=resize)  # type: ignore[arg-type]


def test_open_stereo_picks_the_reader(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png"])
    assert isinstance(open_stereo(left_dir, right_dir), StereoFrameFolders)
    frames = [solid_frame(16, 32, (100, 100, 100))] * 2
    left_video = write_video(tmp_path / "left.mp4", frames)
    right_video = write_video(tmp_path / "right.mp4", frames)
    assert isinstance(open_stereo(left_video, right_video), StereoVideoFiles)
    side_by_side = open_stereo(left_video, resize=(8, 8))
    assert isinstance(side_by_side, SideBySideVideo)
    assert side_by_side.resize == (8, 8)


def test_open_stereo_names_a_missing_path_and_refuses_mixtures(tmp_path: Path) -> None:
    left_dir, right_dir = make_folders(tmp_path, ["1.png"])
    with pytest.raises(ReadError, match="'.*missing.mp4' does not exist"):
        open_stereo(tmp_path / "missing.mp4")
    with pytest.raises(ReadError, match="'.*nothing' does not exist"):
        open_stereo(left_dir, tmp_path / "nothing")
    with pytest.raises(InputError, match="is a folder"):
        open_stereo(left_dir)
    with pytest.raises(InputError, match="not one of each"):
        open_stereo(left_dir, left_dir / "1.png")
