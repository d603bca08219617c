"""Lazy readers of stereo sequences: two image folders, two video files, or one side-by-side video.

Every reader yields ``(left, right)`` pairs of RGB ``uint8`` ``[H, W, 3]`` numpy arrays, one pair
at a time, so a long video never has to fit in memory. Iterating a reader again starts over from
the first frame. Sizes are checked while reading: every frame must have the size of the first
one, and left and right must match, otherwise :class:`~bidastereo.errors.ShapeError` names the
file and both sizes. The optional ``resize=(height, width)`` is applied after those checks, to
each view (see :func:`~bidastereo.io.images.resize_frame` for the interpolation used).

:func:`open_stereo` picks the reader from the paths it is given.
"""

from __future__ import annotations

import abc
import re
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import closing
from pathlib import Path

import cv2
import numpy as np

from ..atomic import PathLike
from ..errors import InputError, ReadError, ShapeError
from ..geometry.calibration import StereoCalibration, calibration_paths, read_calibration
from ..geometry.rectification import Rectification, RectifiedGeometry
from .images import FrameSize, bgr_to_rgb, check_frame_size, read_rgb_image, resize_frame

#: File extensions (compared in lower case) that :class:`StereoFrameFolders` reads.
IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg"})

#: A left and a right frame, RGB ``uint8`` ``[H, W, 3]``.
StereoPair = tuple[np.ndarray, np.ndarray]


def natural_sort_key(name: str) -> tuple[tuple[str | int, ...], str]:
    """Sort key that orders digit runs by value: ``frame2`` before ``frame10``, case-insensitive."""
    parts = re.split(r"(\d+)", name.casefold())
    # re.split with a capturing group puts the digit runs at the odd positions.
    return tuple(int(part) if index % 2 else part for index, part in enumerate(parts)), name


def _describe_size(frame: np.ndarray) -> str:
    """``"480x640 (HxW)"`` for a frame of height 480 and width 640."""
    return f"{frame.shape[0]}x{frame.shape[1]} (HxW)"


def _check_same_size(frame: np.ndarray, source: str, reference: np.ndarray, origin: str) -> None:
    """Raise :class:`ShapeError` if ``frame`` (from ``source``) and ``reference`` differ in size."""
    if frame.shape[:2] != reference.shape[:2]:
        raise ShapeError(
            f"{source} is {_describe_size(frame)}, but {origin} is {_describe_size(reference)}"
        )


class StereoReader(abc.ABC):
    """A lazily read stereo sequence; iterate it for ``(left, right)`` RGB ``uint8`` pairs."""

    def __init__(self, resize: FrameSize | None) -> None:
        self.resize = check_frame_size(resize)

    @property
    @abc.abstractmethod
    def frame_count(self) -> int | None:
        """The number of frame pairs, or ``None`` where it is not known before reading."""

    def frame_name(self, index: int) -> str:
        """A name for output files of frame ``index``: ``frame_000007`` by default."""
        return f"frame_{index:06d}"

    @abc.abstractmethod
    def __iter__(self) -> Iterator[StereoPair]:
        """Yield the ``(left, right)`` pairs from the first frame on."""

    def _resized(self, left: np.ndarray, right: np.ndarray) -> StereoPair:
        """Apply the ``resize`` option to both views."""
        return resize_frame(left, self.resize), resize_frame(right, self.resize)


def _list_images(folder: Path, side: str) -> list[Path]:
    """The image files of ``folder`` in natural order; raises if it is missing or has none."""
    if not folder.exists():
        raise ReadError(f"{side} folder '{folder}' does not exist")
    if not folder.is_dir():
        raise ReadError(f"{side} folder '{folder}' is not a folder")
    images = [
        path
        for path in folder.iterdir()
        if path.suffix.lower() in IMAGE_EXTENSIONS
        and not path.name.startswith(".")
        and path.is_file()
    ]
    if not images:
        extensions = "/".join(sorted(extension[1:] for extension in IMAGE_EXTENSIONS))
        raise ReadError(f"{side} folder '{folder}' has no {extensions} images")
    return sorted(images, key=lambda path: natural_sort_key(path.name))


class StereoFrameFolders(StereoReader):
    """Stereo frames stored as images, one folder per view, matched by natural-sort position.

    Reads ``.png``, ``.jpg`` and ``.jpeg`` files (any case; hidden files are skipped). The
    folders must exist, hold at least one image, and hold the same number of images.
    :attr:`frame_names` are the left images' stems, for naming outputs after the inputs.
    """

    def __init__(
        self, left_dir: PathLike, right_dir: PathLike, resize: FrameSize | None = None
    ) -> None:
        super().__init__(resize)
        self.left_dir = Path(left_dir)
        self.right_dir = Path(right_dir)
        self.left_paths = _list_images(self.left_dir, "left")
        self.right_paths = _list_images(self.right_dir, "right")
        if len(self.left_paths) != len(self.right_paths):
            raise InputError(
                f"left has {len(self.left_paths)} frames, right has {len(self.right_paths)} "
                f"(folders '{self.left_dir}' and '{self.right_dir}')"
            )
        self.frame_names = [path.stem for path in self.left_paths]
        repeated = sorted(name for name, count in Counter(self.frame_names).items() if count > 1)
        if repeated:
            raise InputError(
                f"left folder '{self.left_dir}' has several images named {repeated[0]!r} "
                "(different extensions); outputs named after the frames would collide"
            )

    @property
    def frame_count(self) -> int:
        """The number of frame pairs."""
        return len(self.left_paths)

    def __len__(self) -> int:
        return len(self.left_paths)

    def frame_name(self, index: int) -> str:
        """The stem of left image ``index`` (``"frame_0007"`` for ``frame_0007.png``)."""
        return self.frame_names[index]

    def __iter__(self) -> Iterator[StereoPair]:
        first_left: np.ndarray | None = None
        first_path: Path | None = None
        for left_path, right_path in zip(self.left_paths, self.right_paths):
            left = read_rgb_image(left_path)
            right = read_rgb_image(right_path)
            if first_left is None:
                first_left, first_path = left, left_path
            _check_same_size(
                left, f"frame '{left_path}'", first_left, f"the first frame '{first_path}'"
            )
            _check_same_size(
                right, f"right frame '{right_path}'", left, f"left frame '{left_path}'"
            )
            yield self._resized(left, right)


def _open_capture(path: Path, description: str) -> cv2.VideoCapture:
    """Open ``path`` with OpenCV; raises :class:`ReadError` naming it if that fails."""
    if not path.is_file():
        raise ReadError(f"{description} '{path}' does not exist")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise ReadError(f"cannot open {description} '{path}' (corrupt or unsupported format)")
    return capture


def _probe_video(path: Path, description: str) -> tuple[int | None, int | None]:
    """The ``(frame count, frame width)`` a video's header gives, ``None`` where it gives none."""
    capture = _open_capture(path, description)
    try:
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
    finally:
        capture.release()
    return (count if count > 0 else None), (width if width > 0 else None)


def _video_frames(path: Path, description: str) -> Iterator[np.ndarray]:
    """Decode the frames of a video as RGB ``uint8`` arrays, releasing it when done or closed."""
    capture = _open_capture(path, description)
    try:
        while True:
            success, frame = capture.read()
            if not success:
                return
            yield bgr_to_rgb(frame)
    finally:
        capture.release()


class StereoVideoFiles(StereoReader):
    """Stereo frames stored as two video files, decoded in step with OpenCV.

    :attr:`frame_count` comes from the containers' headers, which can be missing or wrong: it is
    ``None`` when either header gives no count or the two disagree. The true length shows while
    reading: if one video ends before the other, :class:`~bidastereo.errors.InputError` says
    which one ended after how many frames.
    """

    def __init__(
        self, left_path: PathLike, right_path: PathLike, resize: FrameSize | None = None
    ) -> None:
        super().__init__(resize)
        self.left_path = Path(left_path)
        self.right_path = Path(right_path)
        left_count, _ = _probe_video(self.left_path, "left video")
        right_count, _ = _probe_video(self.right_path, "right video")
        self._frame_count = left_count if left_count == right_count else None

    @property
    def frame_count(self) -> int | None:
        """The frame count both headers agree on, or ``None``."""
        return self._frame_count

    def __iter__(self) -> Iterator[StereoPair]:
        left_frames = _video_frames(self.left_path, "left video")
        right_frames = _video_frames(self.right_path, "right video")
        with closing(left_frames), closing(right_frames):
            first_left: np.ndarray | None = None
            index = 0
            while True:
                left = next(left_frames, None)
                right = next(right_frames, None)
                if left is None and right is None:
                    return
                if left is None or right is None:
                    ended, ended_path, other, other_path = (
                        ("left", self.left_path, "right", self.right_path)
                        if left is None
                        else ("right", self.right_path, "left", self.left_path)
                    )
                    raise InputError(
                        f"the {ended} video '{ended_path}' ended after {index} frames, while the "
                        f"{other} video '{other_path}' has more"
                    )
                if first_left is None:
                    first_left = left
                _check_same_size(
                    left, f"frame {index} of '{self.left_path}'", first_left, "its first frame"
                )
                _check_same_size(
                    right,
                    f"frame {index} of the right video '{self.right_path}'",
                    left,
                    f"frame {index} of the left video '{self.left_path}'",
                )
                yield self._resized(left, right)
                index += 1


def _check_even_width(width: int, path: Path) -> None:
    """Raise :class:`ShapeError` if a side-by-side frame cannot be cut into two equal halves."""
    if width % 2:
        raise ShapeError(
            f"side-by-side video '{path}' has an odd width ({width}); it cannot be split into "
            "equal left and right halves"
        )


class SideBySideVideo(StereoReader):
    """Stereo frames stored as one video whose frames hold the left view | the right view.

    Each frame is cut at half its width (the width must be even); ``resize`` applies to each
    half. :attr:`frame_count` is the header's count, or ``None`` when it gives none.
    """

    def __init__(self, path: PathLike, resize: FrameSize | None = None) -> None:
        super().__init__(resize)
        self.path = Path(path)
        self._frame_count, width = _probe_video(self.path, "side-by-side video")
        if width is not None:
            _check_even_width(width, self.path)

    @property
    def frame_count(self) -> int | None:
        """The header's frame count, or ``None``."""
        return self._frame_count

    def __iter__(self) -> Iterator[StereoPair]:
        with closing(_video_frames(self.path, "side-by-side video")) as frames:
            for frame in frames:
                width = frame.shape[1]
                _check_even_width(width, self.path)
                half = width // 2
                left = np.ascontiguousarray(frame[:, :half])
                right = np.ascontiguousarray(frame[:, half:])
                yield self._resized(left, right)


class RectifiedStereo(StereoReader):
    """The pairs of ``reader``, rectified by ``rectification`` (its maps, computed once).

    Frame count and names are the wrapped reader's; every frame must have the size the
    rectification is for (:class:`~bidastereo.errors.ShapeError` otherwise). :attr:`geometry`:
    the rectified camera (``None`` for an uncalibrated rectification), which
    :meth:`~bidastereo.StereoVideoModel.predict` hands to its result.
    """

    def __init__(self, reader: StereoReader, rectification: Rectification) -> None:
        super().__init__(None)
        self.reader = reader
        self.rectification = rectification
        self.frame_names = getattr(reader, "frame_names", None)

    @property
    def geometry(self) -> RectifiedGeometry | None:
        return self.rectification.geometry

    @property
    def frame_count(self) -> int | None:
        return self.reader.frame_count

    def frame_name(self, index: int) -> str:
        return self.reader.frame_name(index)

    def __iter__(self) -> Iterator[StereoPair]:
        with closing(iter(self.reader)) as pairs:
            for left, right in pairs:
                yield self.rectification.rectify(left, right)


def open_stereo(
    left: PathLike,
    right: PathLike | None = None,
    *,
    resize: FrameSize | None = None,
    calibration: StereoCalibration | PathLike | Sequence[PathLike] | None = None,
    alpha: float = 0.0,
) -> StereoReader:
    """Open a stereo input, choosing the reader from what the paths are.

    * two folders: :class:`StereoFrameFolders`;
    * two files: :class:`StereoVideoFiles`;
    * one file (``right`` omitted): :class:`SideBySideVideo`.

    With ``calibration`` (a :class:`~bidastereo.calibration.StereoCalibration`, or the file or
    pair of files :func:`~bidastereo.calibration.read_calibration` reads), the reader is wrapped in
    a :class:`RectifiedStereo` that yields rectified pairs, with the
    maps computed once for OpenCV's free scaling ``alpha``; ``resize`` cannot be combined with it
    (a calibration is for the frames' own resolution).
    """
    reader = _open_reader(left, right, resize)
    if calibration is None:
        return reader
    if resize is not None:
        raise InputError("resize cannot be combined with a calibration, which is for the frames' own resolution")
    if not isinstance(calibration, StereoCalibration):
        calibration = read_calibration(*calibration_paths(calibration))
    with closing(iter(reader)) as pairs:
        first = next(pairs, None)
    if first is None:
        raise InputError("the stereo input has no frames")
    return RectifiedStereo(reader, Rectification.from_calibration(calibration, first[0].shape[:2], alpha=alpha))


def _open_reader(left: PathLike, right: PathLike | None, resize: FrameSize | None) -> StereoReader:
    """The reader of :func:`open_stereo`, without rectification."""
    left_path = Path(left)
    if not left_path.exists():
        raise ReadError(f"stereo input '{left_path}' does not exist")
    if right is None:
        if left_path.is_dir():
            raise InputError(
                f"'{left_path}' is a folder: pass the right-view folder too, or give a single "
                "side-by-side video file"
            )
        return SideBySideVideo(left_path, resize=resize)
    right_path = Path(right)
    if not right_path.exists():
        raise ReadError(f"stereo input '{right_path}' does not exist")
    if left_path.is_dir() and right_path.is_dir():
        return StereoFrameFolders(left_path, right_path, resize=resize)
    if left_path.is_file() and right_path.is_file():
        return StereoVideoFiles(left_path, right_path, resize=resize)
    raise InputError(
        f"'{left_path}' and '{right_path}' must be two folders of images or two video files, "
        "not one of each"
    )
