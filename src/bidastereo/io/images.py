"""Image decoding, encoding, channel order and resizing shared by the readers and writers.

OpenCV stores colour images as BGR; everything bidastereo hands out or takes in is RGB. The
swap happens only in :func:`bgr_to_rgb` and :func:`rgb_to_bgr`, which every reader and writer
calls, so no other code has to think about channel order.

Files are read with :func:`numpy.fromfile` and decoded with :func:`cv2.imdecode` (rather than
:func:`cv2.imread`) so that a missing file and an undecodable one give distinct messages, and
non-ASCII paths work on every platform.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..arrays import ArrayLike, as_rgb_image
from ..atomic import AtomicFile, PathLike
from ..errors import InputError, ReadError

#: An output frame size, ``(height, width)`` in pixels.
FrameSize = tuple[int, int]


def bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    """Return the RGB version of an OpenCV BGR ``[H, W, 3]`` image (a new array)."""
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def rgb_to_bgr(image: np.ndarray) -> np.ndarray:
    """Return the OpenCV BGR version of an RGB ``[H, W, 3]`` image (a new array)."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


def decode_image_file(path: PathLike, flags: int) -> np.ndarray:
    """Decode the image file ``path`` with OpenCV ``flags``; channel order is OpenCV's."""
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"image file '{path}' does not exist")
    try:
        encoded = np.fromfile(path, dtype=np.uint8)
    except OSError as error:
        raise ReadError(f"cannot read image file '{path}': {error}") from error
    image = cv2.imdecode(encoded, flags) if encoded.size else None
    if image is None:
        raise ReadError(f"cannot decode image file '{path}' (corrupt or not an image)")
    return image


def read_rgb_image(path: PathLike) -> np.ndarray:
    """Read an image file as RGB ``uint8`` ``[H, W, 3]`` (grey images are expanded to RGB)."""
    return bgr_to_rgb(decode_image_file(path, cv2.IMREAD_COLOR))


def encode_png(image: np.ndarray) -> bytes:
    """Encode an OpenCV-ordered ``uint8``/``uint16`` image as PNG bytes."""
    success, encoded = cv2.imencode(".png", image)
    if not success:
        raise InputError(f"OpenCV could not encode a {image.dtype} {image.shape} image as PNG")
    return encoded.tobytes()


def write_rgb_png(path: PathLike, image: ArrayLike, *, overwrite: bool = False) -> Path:
    """Write an RGB ``uint8`` ``[H, W, 3]`` image (a colourised disparity, say) as a PNG."""
    rgb = as_rgb_image(image)
    with AtomicFile(path, overwrite=overwrite) as output:
        output.temporary_path.write_bytes(encode_png(rgb_to_bgr(rgb)))
    return output.path


def _is_positive_integer(value: object) -> bool:
    """Whether ``value`` is a positive ``int`` (numpy integers included, booleans not)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0


def check_frame_size(size: FrameSize | None) -> FrameSize | None:
    """Validate a ``resize`` option: ``None`` or two positive integers ``(height, width)``."""
    if size is None:
        return None
    if (
        not isinstance(size, (tuple, list))
        or len(size) != 2
        or not all(_is_positive_integer(value) for value in size)
    ):
        raise InputError(f"resize must be None or (height, width) positive integers, got {size!r}")
    return int(size[0]), int(size[1])


def resize_frame(frame: np.ndarray, size: FrameSize | None) -> np.ndarray:
    """Resize ``frame`` to ``size`` = ``(height, width)``; ``None`` or the same size returns it.

    Shrinking in both directions uses ``cv2.INTER_AREA`` (averages, no aliasing); any growth uses
    ``cv2.INTER_LINEAR``.
    """
    if size is None:
        return frame
    height, width = frame.shape[:2]
    if (height, width) == size:
        return frame
    shrinking = size[0] <= height and size[1] <= width
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(frame, (size[1], size[0]), interpolation=interpolation)
