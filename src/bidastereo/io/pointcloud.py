"""Coloured point clouds from disparity, saved as PLY (readable by MeshLab, Open3D, CloudCompare).

Back-projection of pixel ``(u, v)`` (column, row) with disparity ``d`` > 0, for a rectified
camera with square pixels (``fx = fy = focal_px``) and principal point ``(cx, cy)``::

    Z = focal_px * baseline / d
    X = (u - cx) * Z / focal_px
    Y = (v - cy) * Z / focal_px

in the OpenCV camera frame (x right, y down, z forward), in the unit of ``baseline``. Pixels with
no valid depth (disparity <= 0 or not finite) and, with ``max_depth``, those farther than it are
left out. Each vertex is ``x, y, z`` float32 and ``red, green, blue`` uchar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..arrays import ArrayLike, as_disparity_map, as_rgb_image
from ..atomic import AtomicFile, PathLike
from ..errors import InputError, ReadError, ShapeError
from ..geometry.point_cloud import PointCloud
from .depth import disparity_to_depth

#: The vertex layout :func:`write_ply` writes: position float32, colour uint8.
_VERTEX_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)

#: PLY scalar type names and their numpy codes (byte order added per file).
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip

_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def disparity_to_point_cloud(
    disparity: ArrayLike,
    image: ArrayLike,
    focal_px: float,
    baseline: float,
    cx: float | None = None,
    cy: float | None = None,
    max_depth: float | None = None,
) -> PointCloud:
    """Back-project the valid pixels of a ``[H, W]`` disparity, coloured by the RGB ``image``.

    ``cx`` and ``cy`` default to the image centre, ``(W - 1) / 2`` and ``(H - 1) / 2``. Points
    come in row-major pixel order.
    """
    values = as_disparity_map(disparity)
    colours = as_rgb_image(image)
    if colours.shape[:2] != values.shape:
        raise ShapeError(
            f"image is {colours.shape[0]}x{colours.shape[1]} (HxW) but disparity is "
            f"{values.shape[0]}x{values.shape[1]}"
        )
    if max_depth is not None and not max_depth > 0:
        raise InputError(f"max_depth must be positive or None, got {max_depth!r}")
    height, width = values.shape
    cx = (width - 1) / 2 if cx is None else cx
    cy = (height - 1) / 2 if cy is None else cy
    depth = disparity_to_depth(values, focal_px, baseline)
    keep = depth > 0
    if max_depth is not None:
        keep &= depth <= max_depth
    rows, columns = np.nonzero(keep)
    z = depth[rows, columns].astype(np.float64)
    x = (columns - cx) * z / focal_px
    y = (rows - cy) * z / focal_px
    points = np.stack([x, y, z], axis=1).astype(np.float32)
    return PointCloud(points=points, colours=colours[rows, columns].copy())


def write_ply(
    path: PathLike,
    disparity: ArrayLike,
    image: ArrayLike,
    focal_px: float,
    baseline: float,
    cx: float | None = None,
    cy: float | None = None,
    max_depth: float | None = None,
    *,
    binary: bool = True,
    overwrite: bool = False,
) -> Path:
    """Back-project ``disparity`` (see :func:`disparity_to_point_cloud`) and write it as PLY.

    ``binary=True`` writes ``binary_little_endian`` (compact), ``False`` writes ASCII.
    """
    cloud = disparity_to_point_cloud(disparity, image, focal_px, baseline, cx, cy, max_depth)
    return write_point_cloud(path, cloud, binary=binary, overwrite=overwrite)


def write_point_cloud(path: PathLike, cloud: PointCloud, *, binary: bool = True, overwrite: bool = False) -> Path:
    """Write the points and colours of ``cloud`` as PLY (``binary_little_endian``, or ASCII)."""
    vertex_format = "binary_little_endian" if binary else "ascii"
    property_lines = [
        f"property {'float' if _VERTEX_DTYPE[name].kind == 'f' else 'uchar'} {name}"
        for name in _VERTEX_DTYPE.names
    ]
    header_lines = [
        "ply",
        f"format {vertex_format} 1.0",
        "comment written by bidastereo",
        f"element vertex {len(cloud.points)}",
        *property_lines,
        "end_header",
    ]
    header = ("\n".join(header_lines) + "\n").encode("ascii")
    vertices = np.empty(len(cloud.points), dtype=_VERTEX_DTYPE)
    for index, name in enumerate(("x", "y", "z")):
        vertices[name] = cloud.points[:, index]
    for index, name in enumerate(("red", "green", "blue")):
        vertices[name] = cloud.colours[:, index]
    if binary:
        body = vertices.tobytes()
    else:
        # "%.9g" prints every float32 exactly enough to read back the same value.
        lines = [
            f"{x:.9g} {y:.9g} {z:.9g} {red} {green} {blue}\n"
            for x, y, z, red, green, blue in vertices.tolist()
        ]
        body = "".join(lines).encode("ascii")
    with AtomicFile(path, overwrite=overwrite) as output:
        output.temporary_path.write_bytes(header + body)
    return output.path


def _parse_header(path: Path, content: bytes) -> tuple[str, int, list[tuple[str, str]], int]:
    """Return ``(format, vertex count, [(property, numpy code)], data offset)`` of a PLY file."""
    end = content.find(b"end_header")
    if not content.startswith(b"ply") or end < 0:
        raise ReadError(f"'{path}' is not a PLY file (no 'ply' ... 'end_header' header)")
    newline = content.find(b"\n", end)
    data_offset = len(content) if newline < 0 else newline + 1
    file_format, vertex_count = None, None
    properties: list[tuple[str, str]] = []
    for line in content[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            file_format = words[1]
        elif words[0] == "element" and len(words) == 3:
            if words[1] != "vertex":
                raise ReadError(f"'{path}' has a {words[1]!r} element; only vertices are read")
            if not words[2].isdigit():
                raise ReadError(f"'{path}' has a bad vertex count: {line!r}")
            vertex_count = int(words[2])
        elif words[0] == "property" and len(words) == 3 and words[1] in _PLY_TYPES:
            properties.append((words[2], _PLY_TYPES[words[1]]))
        else:
            raise ReadError(f"'{path}' has an unsupported PLY header line: {line!r}")
    if file_format not in _FORMATS or vertex_count is None:
        raise ReadError(f"'{path}' has no supported 'format' line or no vertex element")
    return file_format, vertex_count, properties, data_offset


def read_ply(path: PathLike) -> PointCloud:
    """Read the vertices of a PLY file with ``x, y, z`` and ``red, green, blue`` properties.

    A minimal reader for files like :func:`write_ply`'s: ASCII or binary of either byte order,
    a single ``vertex`` element of scalar properties.
    """
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"PLY file '{path}' does not exist")
    content = path.read_bytes()
    file_format, count, properties, offset = _parse_header(path, content)
    names = [name for name, _ in properties]
    missing = [name for name in _VERTEX_DTYPE.names if name not in names]
    if missing:
        raise ReadError(f"'{path}' vertices lack the properties {missing}")
    byte_order = _FORMATS[file_format]
    if byte_order is None:
        needed = count * len(properties)
        words = content[offset:].split()
        if len(words) < needed:
            raise ReadError(
                f"'{path}' declares {count} vertices of {len(properties)} properties, but its "
                f"data holds only {len(words)} numbers"
            )
        try:
            table = np.array(words[:needed], dtype=np.float64).reshape(count, len(properties))
        except ValueError as error:
            raise ReadError(f"'{path}' has malformed ASCII vertex data: {error}") from error
        columns = {name: table[:, index] for index, name in enumerate(names)}
    else:
        dtype = np.dtype([(name, byte_order + code) for name, code in properties])
        size = count * dtype.itemsize
        if len(content) - offset < size:
            raise ReadError(
                f"'{path}' declares {count} vertices ({size} bytes) but holds "
                f"{len(content) - offset} bytes of data"
            )
        vertices = np.frombuffer(content, dtype=dtype, count=count, offset=offset)
        columns = {name: vertices[name] for name in names}
    points = np.stack([columns[name] for name in ("x", "y", "z")], axis=1).astype(np.float32)
    colours = np.stack([columns[name] for name in ("red", "green", "blue")], axis=1)
    return PointCloud(points=points, colours=colours.astype(np.uint8))
