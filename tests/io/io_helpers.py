"""Helpers for the I/O tests: write synthetic images and videos with plain OpenCV.

They flip RGB to BGR by hand rather than through bidastereo, so a channel-order bug in the
library cannot cancel itself out in a round trip.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

#: Codec and container this OpenCV build writes and reads back (mp4v/.mp4 and MJPG/.avi work).
TEST_CODEC = "mp4v"
TEST_VIDEO_SUFFIX = ".mp4"


def write_image(path: Path, rgb: np.ndarray) -> Path:
    """Write an RGB ``uint8`` image to ``path`` with OpenCV."""
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))
    return path


def solid_frame(height: int, width: int, rgb: Sequence[int]) -> np.ndarray:
    """An RGB ``uint8`` frame of one colour."""
    frame = np.empty((height, width, 3), dtype=np.uint8)
    frame[:] = np.asarray(rgb, dtype=np.uint8)
    return frame


def write_video(
    path: Path, frames: Sequence[np.ndarray], codec: str = TEST_CODEC, fps: float = 10.0
) -> Path:
    """Write RGB frames as a video with ``cv2.VideoWriter``."""
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (width, height))
    assert writer.isOpened()
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
    writer.release()
    return path
