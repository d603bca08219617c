"""StereoVideoFiles, SideBySideVideo and VideoWriter on small synthetic videos.

Video codecs are lossy, so pixel values are compared with a tolerance; solid-colour frames
survive mp4v/MJPG compression within a few levels.
"""

from __future__ import annotations

import gc
from pathlib import Path

import cv2
import numpy as np
import pytest
from io_helpers import TEST_CODEC, TEST_VIDEO_SUFFIX, solid_frame, write_video

from bidastereo.errors import InputError, OutputExistsError, ReadError, ShapeError
from bidastereo.io import SideBySideVideo, StereoVideoFiles, VideoWriter
from bidastereo.io import frames as frames_module

TOLERANCE = 12  # grey levels


def colour_of(frame: np.ndarray) -> np.ndarray:
    """The mean RGB colour of a frame."""
    return frame.reshape(-1, 3).mean(axis=0)


def left_frames(count: int, size: tuple[int, int] = (32, 48)) -> list[np.ndarray]:
    """Reddish frames growing brighter in green."""
    return [solid_frame(*size, (220, 30 * index, 20)) for index in range(count)]


def right_frames(count: int, size: tuple[int, int] = (32, 48)) -> list[np.ndarray]:
    """Bluish frames growing brighter in green."""
    return [solid_frame(*size, (20, 30 * index, 220)) for index in range(count)]


@pytest.mark.parametrize(("codec", "suffix"), [(TEST_CODEC, TEST_VIDEO_SUFFIX), ("MJPG", ".avi")])
def test_codecs_used_by_the_tests_round_trip(tmp_path: Path, codec: str, suffix: str) -> None:
    path = write_video(tmp_path / f"video{suffix}", left_frames(3), codec=codec)
    capture = cv2.VideoCapture(str(path))
    decoded = []
    while True:
        success, frame = capture.read()
        if not success:
            break
        decoded.append(frame)
    capture.release()
    assert len(decoded) == 3


def test_two_videos_are_read_in_step(tmp_path: Path) -> None:
    left_path = write_video(tmp_path / "left.mp4", left_frames(5))
    right_path = write_video(tmp_path / "right.mp4", right_frames(5))
    reader = StereoVideoFiles(left_path, right_path)
    assert reader.frame_count == 5
    assert reader.frame_name(3) == "frame_000003"
    pairs = list(reader)
    assert len(pairs) == 5
    for index, (left, right) in enumerate(pairs):
        assert left.shape == right.shape == (32, 48, 3) and left.dtype == np.uint8
        np.testing.assert_allclose(colour_of(left), (220, 30 * index, 20), atol=TOLERANCE)
        np.testing.assert_allclose(colour_of(right), (20, 30 * index, 220), atol=TOLERANCE)


def test_resize_applies_to_video_frames(tmp_path: Path) -> None:
    left_path = write_video(tmp_path / "left.mp4", left_frames(2))
    right_path = write_video(tmp_path / "right.mp4", right_frames(2))
    for left, right in StereoVideoFiles(left_path, right_path, resize=(16, 24)):
        assert left.shape == right.shape == (16, 24, 3)


def test_a_video_ending_early_is_reported(tmp_path: Path) -> None:
    left_path = write_video(tmp_path / "left.mp4", left_frames(5))
    right_path = write_video(tmp_path / "right.mp4", right_frames(3))
    reader = StereoVideoFiles(left_path, right_path)
    assert reader.frame_count is None  # the headers disagree
    frames = iter(reader)
    for _ in range(3):
        next(frames)
    with pytest.raises(InputError, match=r"right video '.*right\.mp4' ended after 3 frames"):
        next(frames)


def test_videos_of_different_sizes_are_refused(tmp_path: Path) -> None:
    left_path = write_video(tmp_path / "left.mp4", left_frames(2))
    right_path = write_video(tmp_path / "right.mp4", right_frames(2, size=(32, 64)))
    with pytest.raises(ShapeError, match=r"right video .* is 32x64 \(HxW\).* is 32x48"):
        list(StereoVideoFiles(left_path, right_path))


def test_missing_or_undecodable_video_names_the_file(tmp_path: Path) -> None:
    good = write_video(tmp_path / "good.mp4", left_frames(1))
    with pytest.raises(ReadError, match=r"right video '.*absent\.mp4' does not exist"):
        StereoVideoFiles(good, tmp_path / "absent.mp4")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video at all" * 10)
    with pytest.raises(ReadError, match=r"cannot open left video '.*broken\.mp4'"):
        StereoVideoFiles(broken, good)


def test_side_by_side_video_is_split_in_halves(tmp_path: Path) -> None:
    joined = [np.concatenate([left, right], axis=1) for left, right in
              zip(left_frames(4), right_frames(4))]
    path = write_video(tmp_path / "sbs.mp4", joined)
    reader = SideBySideVideo(path)
    assert reader.frame_count == 4
    pairs = list(reader)
    assert len(pairs) == 4
    for index, (left, right) in enumerate(pairs):
        assert left.shape == right.shape == (32, 48, 3)
        assert left.flags.c_contiguous and right.flags.c_contiguous
        # Compare away from the seam, where the codec blurs the colour edge.
        np.testing.assert_allclose(colour_of(left[:, :40]), (220, 30 * index, 20), atol=TOLERANCE)
        np.testing.assert_allclose(colour_of(right[:, 8:]), (20, 30 * index, 220), atol=TOLERANCE)


class OddWidthCapture:
    """Stands in for cv2.VideoCapture: OpenCV's encoders round widths to even numbers."""

    def __init__(self, path: str) -> None:
        self.remaining = 2

    def isOpened(self) -> bool:  # noqa: N802 - the OpenCV name
        return True

    def get(self, property_id: int) -> float:
        return {cv2.CAP_PROP_FRAME_COUNT: 2.0, cv2.CAP_PROP_FRAME_WIDTH: 0.0}.get(property_id, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self.remaining:
            return False, None
        self.remaining -= 1
        return True, np.zeros((4, 7, 3), dtype=np.uint8)

    def release(self) -> None:
        pass


@pytest.mark.outside_annotations
def test_side_by_side_odd_width_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "odd.mp4"
    path.write_bytes(b"stand-in")
    monkeypatch.setattr(frames_module.cv2, "VideoCapture", OddWidthCapture)
    reader = SideBySideVideo(path)  # the header gives no width: caught on the first frame
    with pytest.raises(ShapeError, match=r"'.*odd\.mp4' has an odd width \(7\)"):
        list(reader)


def test_video_writer_round_trip_and_atomic_rename(tmp_path: Path) -> None:
    path = tmp_path / "out.mp4"
    frames = left_frames(4)
    with VideoWriter(path, fps=10, codec=TEST_CODEC) as writer:
        for frame in frames:
            writer.write(frame)
        assert not path.exists()  # frames go to a temporary file until close
        assert len(list(tmp_path.iterdir())) == 1
    assert writer.frame_count == 4
    assert sorted(tmp_path.iterdir()) == [path]
    pairs = list(SideBySideVideo(path))
    assert len(pairs) == 4
    for index, (left, right) in enumerate(pairs):
        np.testing.assert_allclose(colour_of(left), (220, 30 * index, 20), atol=TOLERANCE)


def test_video_writer_leaves_nothing_when_abandoned(tmp_path: Path) -> None:
    path = tmp_path / "out.mp4"
    with pytest.raises(RuntimeError, match="boom"):
        with VideoWriter(path) as writer:
            writer.write(left_frames(1)[0])
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="no frames were written"):
        with VideoWriter(path):
            pass
    assert list(tmp_path.iterdir()) == []
    dropped = VideoWriter(path)
    dropped.write(left_frames(1)[0])
    del dropped
    gc.collect()
    assert list(tmp_path.iterdir()) == []


def test_video_writer_creates_its_temporary_file_with_the_first_frame(tmp_path: Path) -> None:
    """Not in the constructor: an interrupt between it and the first frame would leak the file."""
    writer = VideoWriter(tmp_path / "out.mp4")
    assert list(tmp_path.iterdir()) == []
    writer.write(left_frames(1)[0])
    (temporary,) = tmp_path.iterdir()
    assert temporary.name.startswith(".out.") and temporary.suffix == ".mp4"
    writer.discard()
    assert list(tmp_path.iterdir()) == []


def test_video_writer_checks_frames_and_existing_files(tmp_path: Path) -> None:
    path = tmp_path / "out.mp4"
    path.write_bytes(b"precious")
    with pytest.raises(OutputExistsError, match="exists already"):
        VideoWriter(path)
    assert path.read_bytes() == b"precious"
    with VideoWriter(path, overwrite=True) as writer:
        writer.write(left_frames(1)[0])
        with pytest.raises(ShapeError, match=r"frame 1 is 16x16 \(HxW\)"):
            writer.write(solid_frame(16, 16, (0, 0, 0)))
        with pytest.raises(ShapeError, match=r"RGB \[H, W, 3\]"):
            writer.write(np.zeros((32, 48), dtype=np.uint8))
    assert path.read_bytes() != b"precious"
    with pytest.raises(InputError, match="fps"):
        VideoWriter(tmp_path / "other.mp4", fps=0)
