"""Writing RGB frames (colourised disparity, say) to a video file with OpenCV, atomically.

Frames go to a hidden temporary file next to the destination, created with the first frame;
:meth:`VideoWriter.close` renames it onto the destination once the container is finalised. A writer that is abandoned
because of an exception (inside a ``with`` block) deletes the temporary file, so no truncated
video is ever left under the destination name.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from ..arrays import ArrayLike, as_rgb_image
from ..atomic import AtomicFile, PathLike
from ..errors import InputError, ShapeError
from .images import rgb_to_bgr


class VideoWriter:
    """Writes RGB ``uint8`` ``[H, W, 3]`` frames to ``path``; the first frame fixes the size.

    ``codec`` is an OpenCV FourCC: ``"mp4v"`` (MPEG-4 Part 2, for ``.mp4``; the default) and
    ``"MJPG"`` (for ``.avi``) work with the ``opencv-python-headless`` wheels. Video codecs
    are lossy and usually need even frame sizes. Use it as a context manager, or call
    :meth:`close` to finish the file; a writer discarded or dropped unclosed saves nothing.
    """

    def __init__(
        self, path: PathLike, fps: float = 30.0, *, codec: str = "mp4v", overwrite: bool = False
    ) -> None:
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be a positive number, got {fps!r}")
        if not (isinstance(codec, str) and len(codec) == 4):
            raise InputError(f"codec must be a four-character FourCC such as 'mp4v', got {codec!r}")
        self.fps = float(fps)
        self.codec = codec
        self._output = AtomicFile(path, overwrite=overwrite)
        self.path = self._output.path
        self._writer: cv2.VideoWriter | None = None
        self._frame_size: tuple[int, int] | None = None
        self._closed = False
        self._discarded = False
        self.frame_count = 0

    def write(self, frame: ArrayLike) -> None:
        """Append one RGB ``uint8`` ``[H, W, 3]`` frame of the size of the first one."""
        if self._closed:
            raise InputError(f"the video writer for '{self.path}' is closed")
        image = as_rgb_image(frame, name="frame")
        size = (image.shape[0], image.shape[1])
        if self._writer is None:
            self._writer = cv2.VideoWriter(
                str(self._output.open()),
                cv2.VideoWriter_fourcc(*self.codec),
                self.fps,
                (size[1], size[0]),
            )
            if not self._writer.isOpened():
                self.discard()
                raise InputError(
                    f"OpenCV cannot write '{self.path}' with codec {self.codec!r} at "
                    f"{size[0]}x{size[1]} (HxW); try 'mp4v' with .mp4 or 'MJPG' with .avi"
                )
            self._frame_size = size
        elif size != self._frame_size:
            raise ShapeError(
                f"frame {self.frame_count} is {size[0]}x{size[1]} (HxW), but the video "
                f"'{self.path}' is {self._frame_size[0]}x{self._frame_size[1]}"
            )
        self._writer.write(rgb_to_bgr(image))
        self.frame_count += 1

    def close(self) -> Path:
        """Finish the video and move it to ``path``; a video without frames is not created."""
        if self._discarded:
            raise InputError(f"the video writer for '{self.path}' was discarded; nothing was saved")
        if self._closed:
            return self.path
        if self._writer is None:
            self.discard()
            raise InputError(f"no frames were written, so '{self.path}' was not created")
        self._writer.release()
        self._closed = True
        return self._output.commit()

    def discard(self) -> None:
        """Stop writing and delete the temporary file; ``path`` is left as it was."""
        if self._writer is not None:
            self._writer.release()
        self._closed = True
        self._discarded = True
        self._output.discard()

    def __del__(self) -> None:
        # A writer dropped without close() or discard() must not leave its temporary file.
        if not getattr(self, "_closed", True):
            self.discard()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exception_type: type[BaseException] | None,
        exception: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exception_type is None:
            self.close()
        else:
            self.discard()
