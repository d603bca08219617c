"""A stereo rig's calibration (:class:`StereoCalibration`) and readers of the files people have.

Formats (``docs/calibration.md`` shows one example of each):

* **OpenCV FileStorage** (YAML, XML or JSON), with the names OpenCV's ``stereo_calib`` sample
  writes: ``M1 D1 M2 D2`` (``K1``/``K2`` accepted for ``M1``/``M2``) and ``R T``, in one file or
  in its ``intrinsics.yml`` + ``extrinsics.yml`` pair; optional ``image_width``/``image_height``,
  ``unit``, ``model`` (``pinhole`` or ``fisheye``) and ``rectified`` (1: the frames are rectified
  already). :func:`write_calibration` writes this format.
* **Kalibr** ``camchain.yaml``: ``cam0``, ``cam1`` with ``camera_model: pinhole``,
  ``distortion_model: radtan`` or ``equidistant`` (OpenCV's fisheye model), ``intrinsics``,
  ``distortion_coeffs``, ``resolution`` and ``cam1``'s ``T_cn_cnm1``; metres.
* **ROS camera_info** pairs (``left.yaml``, ``right.yaml``), read as the calibration of frames
  rectified already (``image_rect``): the projection matrices ``P`` give the focal length, the
  principal points and the baseline (``-P_right[0, 3] / P_right[0, 0]``); metres.
* **Middlebury** ``calib.txt``: ``cam0``, ``cam1``, ``doffs``, ``baseline`` (millimetres,
  converted to metres), ``width``, ``height``; rectified already.

Convention (OpenCV's): ``R``, ``T`` take a point from the left camera's frame to the right
camera's, ``x_right = R @ x_left + T``; camera frames are x right, y down, z forward. For a rig
whose right camera sits ``B`` to the right of the left one, ``T`` is about ``(-B, 0, 0)``.

A bad file raises one :class:`~bidastereo.errors.ReadError` that names the file and the key: a
missing key, a non-positive focal length, a rotation that is not one, a distortion model this
library does not rectify.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from ..atomic import AtomicFile, PathLike
from ..errors import InputError, ReadError

__all__ = [
    "CameraModel",
    "Numbers",
    "StereoCalibration",
    "calibration_paths",
    "read_calibration",
    "read_kalibr_calibration",
    "read_middlebury_calibration",
    "read_opencv_calibration",
    "read_ros_calibration",
    "write_calibration",
]

#: ``"pinhole"``: OpenCV's pinhole model with its radial-tangential distortion (4, 5, 8, 12 or 14
#: coefficients); ``"fisheye"``: OpenCV's fisheye (equidistant) model, 4 coefficients.
CameraModel = Literal["pinhole", "fisheye"]

_PINHOLE_COEFFICIENTS = (4, 5, 8, 12, 14)

#: A matrix or a vector as given: an array, or (nested) lists of numbers; held as float64 arrays.
Numbers = np.ndarray | Sequence[float] | Sequence[Sequence[float]]

#: The keys :func:`read_opencv_calibration` reads (``K1``/``K2``: other names of ``M1``/``M2``).
_OPENCV_KEYS = ("M1", "K1", "D1", "M2", "K2", "D2", "R", "T", "image_width", "image_height", "unit", "model", "rectified")


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Both cameras of a stereo rig: intrinsics, distortion, model, and the left-to-right pose.

    ``left_matrix``/``right_matrix``: 3x3 intrinsic matrices (pixels); ``*_distortion``: OpenCV's
    coefficients for ``model``; ``rotation`` (3x3) and ``translation`` (3,): ``x_right = R @
    x_left + T``, ``T`` in ``unit`` (``None``: not stated by the file; depth comes in T's unit).
    ``image_size``: ``(height, width)`` the calibration is for (``None``: the frames' size, for
    files that do not say). ``rectified``: the frames are rectified already (ROS camera_info,
    Middlebury), so nothing is remapped and the matrices are the rectified cameras'. ``source``:
    the file(s) it was read from, and ``size_key`` the key giving the size there, both named in
    errors. Arrays are float64 copies, read-only.
    """

    left_matrix: Numbers
    left_distortion: Numbers | None  # None or empty: no distortion
    right_matrix: Numbers
    right_distortion: Numbers | None
    rotation: Numbers
    translation: Numbers
    image_size: tuple[int, int] | None = None
    model: CameraModel = "pinhole"
    unit: str | None = "m"
    rectified: bool = False
    source: str = "the calibration"
    size_key: str = "image_size"

    def __post_init__(self) -> None:
        values = (getattr(self, name) for name in _ARRAY_FIELDS)
        for name, value in _checked_arrays(self.source, {}, str(self.model), values).items():
            object.__setattr__(self, name, value)
        if self.image_size is not None:
            size = tuple(int(value) for value in self.image_size)
            if len(size) != 2 or min(size) < 1:
                raise ReadError(f"{self.source}: image_size must be (height, width) > 0, got {self.image_size!r}")
            object.__setattr__(self, "image_size", size)

    @property
    def baseline(self) -> float:
        """The distance between the two camera centres, in :attr:`unit`."""
        return float(np.linalg.norm(self.translation))

    def with_image_size(self, size: tuple[int, int] | None) -> StereoCalibration:
        """The same calibration, for frames of ``size`` ``(height, width)`` (files that give none)."""
        return replace(self, image_size=size)


# --------------------------------------------------------------------------------- checks
def _array(value: object, source: str, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a read-only float64 array of ``shape`` (a 3-vector may come as 3x1 or 1x3)."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ReadError(f"{source}: {key} is not a numeric matrix: {value!r}") from None
    if array.size == math.prod(shape) and (len(shape) == 1 or array.ndim == 1):  # a flat list of the values
        array = array.reshape(shape)
    if array.shape != shape:
        expected, found = "x".join(map(str, shape)), "x".join(map(str, array.shape))
        raise ReadError(f"{source}: {key} must be {expected}, got shape {found}")
    if not np.all(np.isfinite(array)):
        raise ReadError(f"{source}: {key} holds values that are not finite")
    array.setflags(write=False)
    return array


def _distortion(value: object, model: str, source: str, key: str) -> np.ndarray:
    """Distortion coefficients as a read-only float64 vector of a length ``model`` accepts."""
    if model not in ("pinhole", "fisheye"):
        raise ReadError(f"{source}: model must be 'pinhole' or 'fisheye', got {model!r}")
    array = np.array(value if value is not None else [], dtype=np.float64).reshape(-1)
    if array.size == 0:
        array = np.zeros(4 if model == "fisheye" else 5)
    allowed = (4,) if model == "fisheye" else _PINHOLE_COEFFICIENTS
    if array.size not in allowed:
        raise ReadError(
            f"{source}: {key} has {array.size} coefficients; the {model} model takes "
            + " or ".join(map(str, allowed))
        )
    if not np.all(np.isfinite(array)):
        raise ReadError(f"{source}: {key} holds values that are not finite")
    array.setflags(write=False)
    return array


def _check_camera_matrix(matrix: np.ndarray, source: str, key: str) -> None:
    """A camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with positive focal lengths."""
    if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise ReadError(
            f"{source}: {key} has a focal length that is not positive (fx={matrix[0, 0]:g}, fy={matrix[1, 1]:g})"
        )
    if not np.allclose(matrix[2], (0.0, 0.0, 1.0)) or matrix[1, 0] != 0:
        raise ReadError(f"{source}: {key} is not a camera matrix (its last row must be 0 0 1): {matrix.tolist()}")


def _check_rotation(rotation: np.ndarray, source: str, key: str) -> None:
    """A rotation: orthonormal (to the 1e-3 that files printed with 4 decimals keep) and det +1."""
    error = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
    if error > 1e-3 or np.linalg.det(rotation) < 0:
        raise ReadError(
            f"{source}: {key} is not a rotation (|R R^T - I| = {error:.2g}, det = {np.linalg.det(rotation):.3g})"
        )


#: The array fields of :class:`StereoCalibration`, in order.
_ARRAY_FIELDS = ("left_matrix", "left_distortion", "right_matrix", "right_distortion", "rotation", "translation")


def _checked_arrays(source: str, keys: dict[str, str], model: str, values: Iterable[object]) -> dict[str, np.ndarray]:
    """The six arrays (in field order) as read-only float64 arrays, each checked under the name
    ``keys`` gives it (default: the field's), so that an error names the key a user can find."""
    checked = {}
    for name, value in zip(_ARRAY_FIELDS, values):
        key = keys.get(name, name)
        if name.endswith("distortion"):
            checked[name] = _distortion(value, model, source, key)
            continue
        checked[name] = _array(value, source, key, (3,) if name == "translation" else (3, 3))
        if name.endswith("matrix"):
            _check_camera_matrix(checked[name], source, key)
        elif name == "rotation":
            _check_rotation(checked[name], source, key)
        elif not np.linalg.norm(checked[name]) > 0:
            raise ReadError(f"{source}: {key} is zero; a stereo rig needs a baseline")
    return checked


def _build(source: str, keys: dict[str, str], *values: object, **options: object) -> StereoCalibration:
    """The calibration of ``values`` (the six arrays, in field order), checked under the file's keys."""
    checked = _checked_arrays(source, keys, str(options.get("model", "pinhole")), values)
    return StereoCalibration(**checked, source=source, **options)


# --------------------------------------------------------------------------------- reading
def calibration_paths(files: PathLike | Sequence[PathLike]) -> tuple[Path, ...]:
    """A calibration's files, one or a pair (what :func:`read_calibration` takes), as a tuple of
    paths: the one place that rule is checked."""
    paths = (files,) if isinstance(files, (str, os.PathLike)) or not isinstance(files, Sequence) else tuple(files)
    if not 1 <= len(paths) <= 2:
        raise InputError(
            f"a calibration is one file or a pair of files (intrinsics + extrinsics, left + right camera_info), "
            f"got {len(paths)}: {' '.join(str(path) for path in paths) or 'none'}",
            cli_hint="--calibration takes at most two files: put it after the inputs",
        )
    return tuple(Path(path) for path in paths)


def read_calibration(path: PathLike, second: PathLike | None = None) -> StereoCalibration:
    """Read a calibration, the format found from the file: see the module's list.

    ``second``: the other file of a pair: ``extrinsics.yml`` after ``intrinsics.yml`` (OpenCV),
    ``right.yaml`` after ``left.yaml`` (ROS camera_info).
    """
    path = _existing(path)
    if path.suffix.lower() == ".txt":
        _no_second(path, second, "Middlebury")
        return read_middlebury_calibration(path)
    if path.suffix.lower() in (".xml", ".json"):
        return read_opencv_calibration(path, second)
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.lstrip().startswith("%YAML") or re.search(r"^(M1|K1)\s*:", text, re.MULTILINE):
        return read_opencv_calibration(path, second)
    if re.search(r"^cam0\s*:", text, re.MULTILINE):
        _no_second(path, second, "Kalibr camchain")
        return read_kalibr_calibration(path)
    if re.search(r"^projection_matrix\s*:", text, re.MULTILINE):
        if second is None:
            raise InputError(f"'{path}' is a ROS camera_info file: pass the right camera's file too")
        return read_ros_calibration(path, second)
    raise ReadError(
        f"'{path}' is not a calibration this library reads: no %YAML header (OpenCV), cam0 (Kalibr) "
        "or projection_matrix (ROS camera_info); see docs/calibration.md"
    )


def _existing(path: PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"calibration file '{path}' does not exist")
    return path


def _no_second(path: Path, second: PathLike | None, kind: str) -> None:
    if second is not None:
        raise InputError(f"'{path}' is a {kind} file, which holds both cameras; pass it alone, not with '{second}'")


def read_opencv_calibration(path: PathLike, extrinsics: PathLike | None = None) -> StereoCalibration:
    """An OpenCV FileStorage file (YAML, XML, JSON) with ``M1 D1 M2 D2 R T``, or the pair
    ``intrinsics`` (``M1 D1 M2 D2``) + ``extrinsics`` (``R T``) that ``stereo_calib`` writes."""
    files = [_existing(path)] + ([_existing(extrinsics)] if extrinsics is not None else [])
    nodes: dict[str, tuple[np.ndarray | float | str, Path]] = {}
    for file in files:
        storage = _open_storage(file)
        try:
            for key in _OPENCV_KEYS:
                node = storage.getNode(key)
                if node.empty() or key in nodes:
                    continue
                if node.isString():
                    nodes[key] = (node.string(), file)
                elif node.isReal() or node.isInt():
                    nodes[key] = (node.real(), file)
                else:
                    matrix = node.mat()
                    if matrix is None:
                        raise ReadError(f"'{file}': {key} is not a matrix (an opencv-matrix node)")
                    nodes[key] = (matrix, file)
        finally:
            storage.release()
    source = " + ".join(f"'{file}'" for file in files)

    used: dict[str, str] = {}

    def get(*keys: str) -> np.ndarray | float | str:
        for key in keys:
            if key in nodes:
                used[keys[0]] = key
                return nodes[key][0]
        raise ReadError(f"{source} has no {' (nor '.join(keys)}{')' * (len(keys) - 1)}")

    size = None
    if "image_width" in nodes or "image_height" in nodes:
        size = tuple(_integer(get(key), source, key) for key in ("image_height", "image_width"))
    model = nodes.get("model", ("pinhole", None))[0]
    unit = nodes.get("unit", (None, None))[0]
    rectified = bool(nodes.get("rectified", (0, None))[0])
    values = (get("M1", "K1"), get("D1"), get("M2", "K2"), get("D2"), get("R"), get("T"))
    keys = {"left_matrix": used["M1"], "left_distortion": "D1", "right_matrix": used["M2"], "right_distortion": "D2",
            "rotation": "R", "translation": "T"}  # fmt: skip
    return _build(
        source, keys, *values, image_size=size, model=model, unit=unit, rectified=rectified,
        size_key="image_width/image_height",
    )


def _open_storage(path: Path) -> cv2.FileStorage:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:  # a parse error may come as either
        raise ReadError(f"'{path}' is not a readable OpenCV FileStorage file: {error}") from None
    if not storage.isOpened():
        raise ReadError(f"'{path}' is not a readable OpenCV FileStorage file")
    return storage


def _integer(value: object, source: str, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < 1:
        raise ReadError(f"{source}: {key} must be a positive integer, got {value!r}")
    return int(value)


def _load_yaml(path: Path) -> dict:
    import yaml

    try:
        content = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ReadError(f"'{path}' is not valid YAML: {error}") from None
    if not isinstance(content, dict):
        raise ReadError(f"'{path}' does not hold a YAML mapping")
    return content


def _key(mapping: dict, key: str, source: str) -> object:
    if not isinstance(mapping, dict) or key not in mapping:
        raise ReadError(f"{source} has no {key}")
    return mapping[key]


def read_kalibr_calibration(path: PathLike) -> StereoCalibration:
    """A Kalibr ``camchain.yaml``: ``cam0`` (left) and ``cam1`` (right, with ``T_cn_cnm1``)."""
    path = _existing(path)
    content = _load_yaml(path)
    matrices, distortions, sizes, models = [], [], [], []
    for camera in ("cam0", "cam1"):
        entry = _key(content, camera, f"'{path}'")
        where = f"'{path}' {camera}"
        if _key(entry, "camera_model", where) != "pinhole":
            raise ReadError(f"{where}: camera_model {entry['camera_model']!r} is not supported; only pinhole is")
        distortion_model = _key(entry, "distortion_model", where)
        if distortion_model not in ("radtan", "equidistant"):
            raise ReadError(
                f"{where}: distortion_model {distortion_model!r} is not supported; radtan or equidistant are"
            )
        models.append("pinhole" if distortion_model == "radtan" else "fisheye")
        intrinsics = _array(_key(entry, "intrinsics", where), where, "intrinsics", (4,))
        fx, fy, cx, cy = intrinsics
        matrices.append(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
        distortions.append(_key(entry, "distortion_coeffs", where))
        width, height = _array(_key(entry, "resolution", where), where, "resolution", (2,))
        sizes.append((_integer(float(height), where, "resolution"), _integer(float(width), where, "resolution")))
    if models[0] != models[1] or sizes[0] != sizes[1]:
        raise ReadError(f"'{path}': cam0 and cam1 differ in distortion_model or resolution; both must be the same")
    pose = _array(_key(content["cam1"], "T_cn_cnm1", f"'{path}' cam1"), f"'{path}' cam1", "T_cn_cnm1", (4, 4))
    keys = {"left_matrix": "cam0 intrinsics", "left_distortion": "cam0 distortion_coeffs",
            "right_matrix": "cam1 intrinsics", "right_distortion": "cam1 distortion_coeffs",
            "rotation": "cam1 T_cn_cnm1 (rotation)", "translation": "cam1 T_cn_cnm1 (translation)"}  # fmt: skip
    return _build(
        f"'{path}'", keys, matrices[0], distortions[0], matrices[1], distortions[1], pose[:3, :3], pose[:3, 3],
        image_size=sizes[0], model=models[0], unit="m", size_key="cam0 resolution",
    )


def _ros_matrix(content: dict, key: str, shape: tuple[int, int], source: str) -> np.ndarray:
    return _array(_key(_key(content, key, source), "data", f"{source} {key}"), source, f"{key}.data", shape)


def read_ros_calibration(left: PathLike, right: PathLike) -> StereoCalibration:
    """A pair of ROS ``camera_info`` YAML files, as the calibration of rectified frames.

    The rectified cameras are the projection matrices' ``P[:, :3]``; the baseline is
    ``-P_right[0, 3] / P_right[0, 0]`` (ROS stores ``-fx * B`` there), in metres.
    """
    paths = [_existing(left), _existing(right)]
    projections, sizes = [], []
    for path in paths:
        content = _load_yaml(path)
        source = f"'{path}'"
        projection = _ros_matrix(content, "projection_matrix", (3, 4), source)
        _check_camera_matrix(projection[:, :3], source, "projection_matrix")
        projections.append(projection)
        sizes.append((_integer(_key(content, "image_height", source), source, "image_height"),
                      _integer(_key(content, "image_width", source), source, "image_width")))  # fmt: skip
    (left_p, right_p), source = projections, f"'{paths[0]}' + '{paths[1]}'"
    if sizes[0] != sizes[1]:
        raise ReadError(f"{source}: image_width/image_height differ ({sizes[0]} and {sizes[1]}, HxW)")
    if left_p[0, 3] != 0:
        raise ReadError(
            f"'{paths[0]}': projection_matrix has P[0, 3] = {left_p[0, 3]:g}, the left camera's is 0: the files "
            "look swapped (pass the left camera's first)"
        )
    baseline = -right_p[0, 3] / right_p[0, 0]
    if not baseline > 0:
        raise ReadError(
            f"'{paths[1]}': projection_matrix P[0, 3] = {right_p[0, 3]:g} gives no positive baseline "
            "(ROS stores -fx * baseline there for the right camera)"
        )
    _check_rectified_pair(left_p[:, :3], right_p[:, :3], source, "projection_matrix")
    return StereoCalibration(
        left_p[:, :3], None, right_p[:, :3], None, np.eye(3), (-baseline, 0.0, 0.0),
        image_size=sizes[0], unit="m", rectified=True, source=source, size_key="image_width/image_height",
    )  # fmt: skip


def _check_rectified_pair(left: np.ndarray, right: np.ndarray, source: str, key: str) -> None:
    """Rectified cameras share fx, fy and cy (their principal points may differ along x only)."""
    same = np.isclose([left[0, 0], left[1, 1], left[1, 2]], [right[0, 0], right[1, 1], right[1, 2]], rtol=1e-6)
    if not same.all() or not math.isclose(left[0, 0], left[1, 1], rel_tol=1e-6):
        raise ReadError(
            f"{source}: the {key} of the two cameras are not those of a rectified pair (they must share fx = fy "
            f"and cy; left {left[0, 0]:g}, {left[1, 1]:g}, {left[1, 2]:g}, right {right[0, 0]:g}, {right[1, 1]:g}, "
            f"{right[1, 2]:g})"
        )


def read_middlebury_calibration(path: PathLike) -> StereoCalibration:
    """A Middlebury ``calib.txt`` (``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``baseline`` in mm, ...)."""
    path = _existing(path)
    source = f"'{path}'"
    values: dict[str, str] = {}
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        key, equals, value = line.partition("=")
        if not equals:
            raise ReadError(f"{source} line {number} is not KEY=VALUE: {line!r}")
        values[key.strip()] = value.strip()

    def number(key: str) -> float:
        try:
            return float(_key(values, key, source))
        except ValueError:
            raise ReadError(f"{source}: {key} is not a number: {values[key]!r}") from None

    def matrix(key: str) -> np.ndarray:
        rows = _key(values, key, source).strip("[]").split(";")
        try:
            return _array([[float(item) for item in row.split()] for row in rows], source, key, (3, 3))
        except ValueError:
            raise ReadError(f"{source}: {key} is not a 3x3 matrix [a b c; d e f; g h i]: {values[key]!r}") from None

    left, right = matrix("cam0"), matrix("cam1")
    _check_camera_matrix(left, source, "cam0")
    _check_camera_matrix(right, source, "cam1")
    _check_rectified_pair(left, right, source, "cam0/cam1")
    doffs, baseline = number("doffs"), number("baseline")
    if not math.isclose(doffs, right[0, 2] - left[0, 2], abs_tol=1e-3 * max(1.0, abs(doffs))):
        raise ReadError(f"{source}: doffs = {doffs:g} is not cam1's cx minus cam0's ({right[0, 2] - left[0, 2]:g})")
    if not baseline > 0:
        raise ReadError(f"{source}: baseline must be positive (millimetres), got {baseline:g}")
    size = (_integer(number("height"), source, "height"), _integer(number("width"), source, "width"))
    return StereoCalibration(
        left, None, right, None, np.eye(3), (-baseline / 1000.0, 0.0, 0.0),
        image_size=size, unit="m", rectified=True, source=source, size_key="width/height",
    )  # fmt: skip


# --------------------------------------------------------------------------------- writing
def write_calibration(path: PathLike, calibration: StereoCalibration, *, overwrite: bool = False) -> Path:
    """Write ``calibration`` as an OpenCV FileStorage file (``.yml``/``.yaml``, ``.xml`` or ``.json``,
    from the suffix), with the names :func:`read_opencv_calibration` reads; atomically."""

    path = Path(path)
    if path.suffix.lower() not in (".yml", ".yaml", ".xml", ".json"):
        raise InputError(f"cannot write a calibration to '{path}': use a .yml, .yaml, .xml or .json name")
    with AtomicFile(path, overwrite=overwrite) as output:
        storage = cv2.FileStorage(str(output.temporary_path), cv2.FILE_STORAGE_WRITE)
        try:
            for key, value in (
                ("M1", calibration.left_matrix), ("D1", calibration.left_distortion),
                ("M2", calibration.right_matrix), ("D2", calibration.right_distortion),
                ("R", calibration.rotation), ("T", calibration.translation.reshape(3, 1)),
            ):  # fmt: skip
                storage.write(key, np.ascontiguousarray(value, dtype=np.float64))
            if calibration.image_size is not None:
                storage.write("image_width", int(calibration.image_size[1]))
                storage.write("image_height", int(calibration.image_size[0]))
            storage.write("model", calibration.model)
            storage.write("rectified", int(calibration.rectified))
            if calibration.unit is not None:
                storage.write("unit", calibration.unit)
        finally:
            storage.release()
    return output.path
