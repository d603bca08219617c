"""A stereo rig that is not rectified, ray-cast with exact geometry (the world of bidastereo.training.raycast).

Known intrinsics with a little radial distortion, and a right camera rotated by a few degrees and
offset: every pixel of each view is a ray through the distorted lens (``cv2.undistortPoints``
inverts the distortion), so the views, the left depth and the left 3D points are exact, and any
camera (the rectified one, say) can be rendered from the same world.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bidastereo.training import raycast
from bidastereo.geometry.calibration import StereoCalibration

HEIGHT, WIDTH = 240, 320
FOCAL = 300.0
BASELINE = 0.25  # metres
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def rotation(degrees_xyz: tuple[float, float, float]) -> np.ndarray:
    """The rotation of these angles (degrees) about x, then y, then z."""
    matrix, _ = cv2.Rodrigues(np.zeros(3))
    for axis, degrees in enumerate(degrees_xyz):
        vector = np.zeros(3)
        vector[axis] = np.radians(degrees)
        matrix = cv2.Rodrigues(vector)[0] @ matrix
    return matrix


def rig_calibration(
    degrees: tuple[float, float, float] = (2.0, -3.0, 1.5),
    offset: tuple[float, float] = (0.01, 0.015),
    model: str = "pinhole",
) -> StereoCalibration:
    """The rig: two slightly different cameras with radial distortion (``model``: OpenCV's pinhole
    or fisheye), the right one rotated by ``degrees`` and ``offset`` (y, z, metres) off the
    baseline; x_right = R x_left + T."""
    left = np.array([[FOCAL, 0.0, 161.3], [0.0, FOCAL * 1.002, 118.2], [0.0, 0.0, 1.0]])
    right = np.array([[FOCAL * 1.01, 0.0, 157.9], [0.0, FOCAL * 1.012, 121.6], [0.0, 0.0, 1.0]])
    if model == "fisheye":
        distortion = ([0.02, -0.01, 0.0, 0.0], [0.015, -0.005, 0.0, 0.0])
    else:
        distortion = ([-0.06, 0.02, 0.0, 0.0, 0.0], [-0.05, 0.015, 0.0, 0.0, 0.0])
    rot = rotation(degrees)
    centre = np.array([BASELINE, offset[0], offset[1]])  # the right camera's centre in the left frame
    return StereoCalibration(
        left, distortion[0], right, distortion[1], rot, -rot @ centre,
        image_size=(HEIGHT, WIDTH), model=model, unit="m", source="the rendered rig",
    )  # fmt: skip


@dataclass(frozen=True)
class RenderedView:
    image: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float64: z in this camera's frame
    points: np.ndarray  # [H, W, 3] float64: the hit points in the rig's (left camera's) frame
    ids: np.ndarray  # [H, W] int: which shape each pixel sees


class World:
    """The ray-cast world of ``seed``, seen from the left camera at the origin (looking along +z)."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng([seed, 3])
        options = raycast.RaycastOptions(height=HEIGHT, width=WIDTH, frames=1, objects=(5, 8))
        self.shapes = raycast._make_world(rng, options, rng.uniform(0.8, 1.6), 0.0)
        self.light = raycast._unit(np.array([0.4, -1.0, -0.3]))

    def _cast(self, rays: np.ndarray, centre: np.ndarray, to_world: np.ndarray):
        """Depth (camera z), shape ids and local hit points of rays ``[..., 2]`` (x/z, y/z)."""
        return raycast._cast(self.shapes, 0, centre, to_world, 1.0, (1, 1), rays[..., 0], rays[..., 1])

    def render(
        self,
        matrix: np.ndarray,
        distortion: np.ndarray | None,
        to_world: np.ndarray,
        centre: np.ndarray,
        model: str = "pinhole",
    ) -> RenderedView:
        """The view of a camera (``matrix``, OpenCV ``distortion`` of ``model``, rotation camera -> rig
        and centre)."""
        colour_rays = _rays(matrix, distortion, samples=2, model=model)
        _, ids, local = self._cast(colour_rays, centre, to_world)
        colour = np.zeros(local.shape)
        normals = raycast._normals(self.shapes, ids, local)
        for index, shape in enumerate(self.shapes):
            where = ids == index
            if where.any():
                colour[where] = raycast._solid_texture(shape.texture, local[where])
        colour *= (0.45 + 0.55 * np.clip(-(normals @ self.light), 0, 1))[..., None]
        image = colour.reshape(HEIGHT, 2, WIDTH, 2, 3).mean(axis=(1, 3))
        rays = _rays(matrix, distortion, samples=1, model=model)
        depth, ids, _ = self._cast(rays, centre, to_world)
        directions = np.concatenate([rays, np.ones(rays.shape[:-1] + (1,))], axis=-1) @ to_world.T
        points = centre + depth[..., None] * directions
        return RenderedView(np.clip(np.round(image), 0, 255).astype(np.uint8), depth, points, ids)

    def depth_along(self, points: np.ndarray, centre: np.ndarray, to_world: np.ndarray) -> np.ndarray:
        """The depth a camera sees in the direction of each rig-frame point: less than the point's
        own depth where something hides it."""
        camera = (points - centre) @ to_world  # rig -> camera frame
        rays = camera[..., :2] / camera[..., 2:3]
        depth, _, _ = self._cast(rays, centre, to_world)
        return depth


def _rays(matrix: np.ndarray, distortion: np.ndarray | None, samples: int, model: str) -> np.ndarray:
    """Normalized rays ``[H * samples, W * samples, 2]`` through ``samples x samples`` points per pixel."""
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    ys = (np.arange(HEIGHT)[:, None] + offsets).reshape(-1)
    xs = (np.arange(WIDTH)[:, None] + offsets).reshape(-1)
    grid_x, grid_y = np.meshgrid(xs, ys)
    pixels = np.stack([grid_x, grid_y], axis=-1).reshape(-1, 1, 2)
    if distortion is None:
        rays = cv2.undistortPoints(pixels, matrix, np.zeros(5))
    elif model == "fisheye":
        rays = cv2.fisheye.undistortPoints(pixels, matrix, np.asarray(distortion), criteria=_CRITERIA)
    else:
        rays = cv2.undistortPoints(pixels, matrix, np.asarray(distortion), criteria=_CRITERIA)
    return rays.reshape(grid_x.shape + (2,))


@dataclass(frozen=True)
class RenderedRig:
    calibration: StereoCalibration
    left: RenderedView
    right: RenderedView
    right_pixels: np.ndarray  # [H, W, 2]: where each left pixel's point is in the right image (exact)
    seen_by_both: np.ndarray  # [H, W] bool: the left pixel's point is inside the right image and not hidden


def render_rig(calibration: StereoCalibration | None = None, seed: int = 6) -> RenderedRig:
    """Both views of the rig, and the exact correspondence of every left pixel."""
    calibration = calibration or rig_calibration()
    world = World(seed)
    rot, translation = np.array(calibration.rotation), np.array(calibration.translation)
    right_to_world, right_centre = rot.T, -rot.T @ translation
    model = calibration.model
    left = world.render(np.array(calibration.left_matrix), calibration.left_distortion, np.eye(3), np.zeros(3), model)
    right = world.render(
        np.array(calibration.right_matrix), calibration.right_distortion, right_to_world, right_centre, model
    )
    project = cv2.fisheye.projectPoints if model == "fisheye" else cv2.projectPoints
    projected, _ = project(
        left.points.reshape(-1, 1, 3), cv2.Rodrigues(rot)[0], translation,
        np.array(calibration.right_matrix), np.array(calibration.right_distortion),
    )  # fmt: skip
    right_pixels = projected.reshape(HEIGHT, WIDTH, 2)
    inside = (
        (right_pixels[..., 0] >= 0) & (right_pixels[..., 0] <= WIDTH - 1)
        & (right_pixels[..., 1] >= 0) & (right_pixels[..., 1] <= HEIGHT - 1)
    )  # fmt: skip
    own_depth = (left.points @ rot.T + translation)[..., 2]
    seen = world.depth_along(left.points, right_centre, right_to_world) > own_depth * (1 - 1e-6) - 1e-6
    return RenderedRig(calibration, left, right, right_pixels, inside & seen)


def rectified_disparity(rig: RenderedRig, rectification, seed: int = 6) -> np.ndarray:
    """The exact disparity on the rectified left grid: the rectified left camera rendered."""
    geometry = rectification.geometry
    matrix = np.array([[geometry.focal_px, 0.0, geometry.cx], [0.0, geometry.focal_px, geometry.cy], [0.0, 0.0, 1.0]])
    to_world = rectification.rotations[0].T  # rectified left -> original left (the rig's frame)
    view = World(seed).render(matrix, None, to_world, np.zeros(3))
    return (geometry.focal_px * geometry.baseline / view.depth).astype(np.float32)


# --------------------------------------------------------------------------------- the files of each format
def write_kalibr(path, calibration: StereoCalibration) -> None:
    """A Kalibr camchain.yaml of ``calibration`` (radtan: the first 4 coefficients; equidistant)."""
    distortion_model = "equidistant" if calibration.model == "fisheye" else "radtan"
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = calibration.rotation, calibration.translation
    height, width = calibration.image_size
    lines = []
    for name, matrix, coefficients in (
        ("cam0", calibration.left_matrix, calibration.left_distortion),
        ("cam1", calibration.right_matrix, calibration.right_distortion),
    ):
        lines.append(f"{name}:")
        if name == "cam1":
            lines.append("  T_cn_cnm1:")
            lines += [f"  - [{', '.join(repr(float(v)) for v in row)}]" for row in pose]
            lines.append("  cam_overlaps: [0]")
        lines += [
            "  camera_model: pinhole",
            f"  distortion_coeffs: [{', '.join(repr(float(v)) for v in coefficients[:4])}]",
            f"  distortion_model: {distortion_model}",
            f"  intrinsics: [{', '.join(repr(float(matrix[i, j])) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))}]",
            f"  resolution: [{width}, {height}]",
            f"  rostopic: /{name}/image_raw",
        ]
    path.write_text("\n".join(lines) + "\n")


def write_ros(left_path, right_path, rectified: StereoCalibration) -> None:
    """ROS camera_info files of a rectified rig (as image_proc's stereo calibration writes them)."""
    height, width = rectified.image_size
    for path, matrix, tx, name in (
        (left_path, rectified.left_matrix, 0.0, "left"),
        (right_path, rectified.right_matrix, -rectified.left_matrix[0, 0] * rectified.baseline, "right"),
    ):
        projection = np.hstack([matrix, [[tx], [0.0], [0.0]]])
        numbers = lambda values: ", ".join(repr(float(v)) for v in np.ravel(values))  # noqa: E731
        path.write_text(
            f"image_width: {width}\nimage_height: {height}\ncamera_name: narrow_stereo/{name}\n"
            f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{numbers(matrix)}]\n"
            "distortion_model: plumb_bob\n"
            "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
            f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{numbers(np.eye(3))}]\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{numbers(projection)}]\n"
        )


def write_middlebury(path, rectified: StereoCalibration) -> None:
    """A Middlebury calib.txt of a rectified rig (baseline in millimetres)."""
    def matrix(m):
        return "[" + "; ".join(" ".join(repr(float(v)) for v in row) for row in m) + "]"

    height, width = rectified.image_size
    doffs = rectified.right_matrix[0, 2] - rectified.left_matrix[0, 2]
    path.write_text(
        f"cam0={matrix(rectified.left_matrix)}\ncam1={matrix(rectified.right_matrix)}\ndoffs={float(doffs)!r}\n"
        f"baseline={rectified.baseline * 1000.0!r}\nwidth={width}\nheight={height}\nndisp=64\nisint=0\n"
        "vmin=2\nvmax=60\ndyavg=0\ndymax=0\n"
    )
