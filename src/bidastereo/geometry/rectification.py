"""Rectification as a reader stage: a rig's frames remapped so that matching points share a row.

:class:`Rectification` holds the maps of a rig, computed once: from a
:class:`~bidastereo.calibration.StereoCalibration` (OpenCV's ``stereoRectify`` or
``fisheye.stereoRectify``, ``initUndistortRectifyMap``) or, without one, from matched features
(:func:`estimate_rectification`: the fundamental matrix and ``stereoRectifyUncalibrated``).
:class:`bidastereo.io.RectifiedStereo` wraps any stereo reader and yields its pairs rectified
(``cv2.remap``); ``open_stereo(..., calibration=...)`` builds one.

Grids (``docs/calibration.md``): the network's disparity lives on the **rectified** grid, the
only one where a disparity means a depth; :class:`RectifiedGeometry` turns it into depth there.
:meth:`Rectification.depth_on_left` and :meth:`Rectification.points_on_left` bring a rectified
disparity back to the **original left image's** pixels and camera frame, so depth can be laid
over the user's own frames.

Convention: pixel ``(u, v)`` is column, row, with integer coordinates at pixel centres (OpenCV's);
``alpha`` is OpenCV's free scaling: 0 keeps only valid pixels (no black border, some of the
original image cut off), 1 keeps every original pixel (black borders), -1 OpenCV's default; the
fisheye model takes it as ``balance`` (0 to 1).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from ..arrays import ArrayLike, as_disparity_map, as_rgb_image
from ..errors import InputError, ShapeError
from .calibration import StereoCalibration
from .point_cloud import PointCloud
from .rectification_check import gather_matches

__all__ = [
    "RectifiedGeometry",
    "Rectification",
    "estimate_rectification",
]

logger = logging.getLogger(__name__)

#: Undistorting points iterates to convergence (OpenCV's default stops after 5 iterations, which
#: leaves visible errors towards the corners of distorted images).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)


@dataclass(frozen=True)
class RectifiedGeometry:
    """The rectified pair's camera: ``depth = focal_px * baseline / (disparity + doffs)``.

    ``focal_px``, ``cx``, ``cy``: the rectified left camera, in pixels of the rectified grid;
    ``baseline`` in ``unit`` (``None``: the unit of the calibration's T, unstated); ``doffs``: the
    right principal point's x minus the left's (0 after OpenCV's rectification; Middlebury's
    ``doffs``).
    """

    focal_px: float
    baseline: float
    cx: float
    cy: float
    doffs: float = 0.0
    unit: str | None = "m"

    def depth(self, disparity: ArrayLike) -> np.ndarray:
        """Depth ``[H, W]`` (float32, in :attr:`unit`) of a rectified-grid disparity; 0 where it is
        not positive or not finite (no measurement), as :func:`bidastereo.io.disparity_to_depth`."""
        values = as_disparity_map(disparity)
        shifted = values + np.float32(self.doffs)
        valid = np.isfinite(values) & (values > 0) & (shifted > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(self.focal_px * self.baseline) / shifted
        return np.where(valid, depth, np.float32(0))


class Rectification:
    """The rectifying maps of a rig for frames of ``size`` ``(height, width)``, computed once.

    Build it with :meth:`from_calibration` (a calibrated rig, or frames rectified already),
    :meth:`from_homographies` (an uncalibrated rig), or :func:`estimate_rectification` (the
    homographies estimated from the frames). :attr:`geometry` is the rectified camera (``None``
    for an uncalibrated rectification, whose depth is relative only); :attr:`calibration` the
    rectified rig's calibration (``None`` likewise); :attr:`rotations` the rectifying rotations
    R1, R2 (original to rectified camera frame) of a calibrated one.
    """

    def __init__(
        self,
        size: tuple[int, int],
        left_maps: tuple[np.ndarray, np.ndarray] | None,
        right_maps: tuple[np.ndarray, np.ndarray] | None,
        *,
        geometry: RectifiedGeometry | None,
        calibration: StereoCalibration | None,
        source: str,
        original: StereoCalibration | None = None,
        rotations: tuple[np.ndarray, np.ndarray] | None = None,
        homographies: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.size = tuple(size)
        self.geometry = geometry
        self.calibration = calibration
        self.source = source
        self._left_maps, self._right_maps = left_maps, right_maps  # None: the frames are rectified already
        self._original = original  # the calibration the maps come from
        self.rotations = rotations  # R1, R2 (original -> rectified camera frame) of a calibrated rectification
        self._homographies = homographies  # H1, H2 of an uncalibrated one

    # ----------------------------------------------------------------------------- building
    @classmethod
    def from_calibration(
        cls, calibration: StereoCalibration, size: tuple[int, int] | None = None, *, alpha: float = 0.0
    ) -> Rectification:
        """The maps of ``calibration`` for frames of ``size`` (default: the calibration's).

        A size other than the calibration's is refused (a calibration is for one resolution).
        """
        if calibration.image_size is not None and size is not None and tuple(size) != calibration.image_size:
            raise ShapeError(
                f"{calibration.source} is for frames of {calibration.image_size[0]}x{calibration.image_size[1]} "
                f"(HxW; {calibration.size_key}), but the frames are {size[0]}x{size[1]}; calibrate at the "
                "frames' resolution, or scale the calibration"
            )
        size = tuple(size or calibration.image_size or ())
        if len(size) != 2:
            raise InputError(f"{calibration.source} gives no image size: pass the frames' size")
        if not (alpha == -1 or 0 <= alpha <= 1):
            raise InputError(f"alpha must be -1 (OpenCV's default scaling) or between 0 and 1, got {alpha!r}")
        height, width = size
        if calibration.rectified:
            return cls._identity(calibration, (height, width))
        k1, d1, k2, d2 = (np.array(a) for a in (
            calibration.left_matrix, calibration.left_distortion, calibration.right_matrix, calibration.right_distortion
        ))  # fmt: skip
        rotation, translation = np.array(calibration.rotation), np.array(calibration.translation).reshape(3, 1)
        if abs(translation[1, 0]) > abs(translation[0, 0]) or abs(translation[2, 0]) > abs(translation[0, 0]):
            raise InputError(
                f"{calibration.source}: the baseline T = {translation.ravel().round(4).tolist()} is not mostly "
                "horizontal; this library predicts disparity along rows (rotate the frames of a vertical rig)"
            )
        if calibration.model == "fisheye":
            r1, r2, p1, p2, _ = cv2.fisheye.stereoRectify(
                k1, d1, k2, d2, (width, height), rotation, translation, cv2.fisheye.CALIB_ZERO_DISPARITY,
                balance=max(alpha, 0.0), fov_scale=1.0,
            )  # fmt: skip
            init = cv2.fisheye.initUndistortRectifyMap
        else:
            r1, r2, p1, p2, *_ = cv2.stereoRectify(
                k1, d1, k2, d2, (width, height), rotation, translation, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
            )
            init = cv2.initUndistortRectifyMap
        baseline = -p2[0, 3] / p2[0, 0]
        if not baseline > 0:
            raise InputError(
                f"{calibration.source}: the right camera sits to the left of the left one (T = "
                f"{translation.ravel().round(4).tolist()}, x_right = R x_left + T); the cameras look swapped"
            )
        # Fixed-point maps (CV_16SC2): remap runs several times faster, to 1/32 px.
        left_maps = init(k1, d1, r1, p1, (width, height), cv2.CV_16SC2)
        right_maps = init(k2, d2, r2, p2, (width, height), cv2.CV_16SC2)
        geometry = RectifiedGeometry(
            float(p1[0, 0]), float(baseline), float(p1[0, 2]), float(p1[1, 2]), float(p2[0, 2] - p1[0, 2]),
            calibration.unit,
        )  # fmt: skip
        rectified = StereoCalibration(
            p1[:, :3], None, p2[:, :3], None, np.eye(3), (-baseline, 0.0, 0.0), image_size=(height, width),
            unit=calibration.unit, rectified=True, source=f"the rectification of {calibration.source}",
        )  # fmt: skip
        return cls(
            (height, width), left_maps, right_maps, geometry=geometry, calibration=rectified,
            source=calibration.source, original=calibration, rotations=(r1, r2),
        )  # fmt: skip

    @classmethod
    def from_homographies(
        cls, size: tuple[int, int], left_homography: np.ndarray, right_homography: np.ndarray, *, source: str
    ) -> Rectification:
        """An uncalibrated rectification of frames of ``size``: each view warped by its 3x3 homography
        (as ``cv2.warpPerspective``); no geometry, so its depth is relative only."""
        homographies = tuple(np.asarray(h, dtype=np.float64) for h in (left_homography, right_homography))
        if any(h.shape != (3, 3) or not np.isfinite(h).all() for h in homographies):
            raise InputError("the homographies of a rectification must be finite 3x3 matrices")
        maps = [_homography_maps(homography, tuple(size)) for homography in homographies]
        return cls(size, maps[0], maps[1], geometry=None, calibration=None, source=source, homographies=homographies)

    @classmethod
    def _identity(cls, calibration: StereoCalibration, size: tuple[int, int]) -> Rectification:
        """Frames rectified already: no maps, the geometry read off the calibration's matrices."""
        left, right = calibration.left_matrix, calibration.right_matrix
        geometry = RectifiedGeometry(
            float(left[0, 0]), calibration.baseline, float(left[0, 2]), float(left[1, 2]),
            float(right[0, 2] - left[0, 2]), calibration.unit,
        )  # fmt: skip
        return cls(size, None, None, geometry=geometry, calibration=calibration, source=calibration.source,
                   original=calibration)

    # ----------------------------------------------------------------------------- frames
    def check_size(self, frame: np.ndarray) -> None:
        """Raise :class:`ShapeError` unless ``frame`` has the size the maps are for."""
        if frame.shape[:2] != tuple(self.size):
            raise ShapeError(
                f"the frames are {frame.shape[0]}x{frame.shape[1]} (HxW), but {self.source} is for "
                f"{self.size[0]}x{self.size[1]}"
                + (f" ({self._original.size_key})" if self._original is not None else "")
            )

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rectified ``(left, right)`` of an original pair (RGB ``uint8`` ``[H, W, 3]``)."""
        self.check_size(left)
        self.check_size(right)
        if self._left_maps is None:
            return left, right
        return (
            cv2.remap(left, *self._left_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, *self._right_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def rectify_points(self, points: np.ndarray, view: str) -> np.ndarray:
        """Where the original pixels ``points`` ``[N, 2]`` (u, v) of ``view`` (``"left"`` or
        ``"right"``) land in that view's rectified image, ``[N, 2]`` float64."""
        if view not in ("left", "right"):
            raise InputError(f"view must be 'left' or 'right', got {view!r}")
        points = np.asarray(points, np.float64).reshape(-1, 1, 2)
        if self._homographies is not None:
            homography = self._homographies[0 if view == "left" else 1]
            return cv2.perspectiveTransform(points, homography).reshape(-1, 2)
        calibration = self._original
        if calibration is None or calibration.rectified:
            return points.reshape(-1, 2).copy()
        camera, distortion = (
            (calibration.left_matrix, calibration.left_distortion)
            if view == "left"
            else (calibration.right_matrix, calibration.right_distortion)
        )
        rectified = self.calibration
        rotation = self.rotations[0 if view == "left" else 1]
        projection = np.hstack([
            rectified.left_matrix if view == "left" else rectified.right_matrix, np.zeros((3, 1))
        ])  # fmt: skip
        undistort = cv2.fisheye.undistortPoints if calibration.model == "fisheye" else cv2.undistortPoints
        result = undistort(
            points, np.array(camera), np.array(distortion), R=rotation, P=projection, criteria=_UNDISTORT_CRITERIA
        )
        return result.reshape(-1, 2)

    # ----------------------------------------------------------------------------- back to the left image
    @cached_property
    def _left_grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For every original left pixel: its rectified position (x, y maps, float32), the ratio of
        its depth in the original camera to the rectified one's, and its ray ``(x/z, y/z)``."""
        if self.geometry is None:
            raise InputError(
                "this rectification was estimated from the frames (uncalibrated): its depth is relative only, "
                "with an unknown scale and baseline; pass a calibration for depth and points in metres"
            )
        height, width = self.size
        rows, columns = np.mgrid[0:height, 0:width]
        pixels = np.stack([columns.ravel(), rows.ravel()], axis=1).astype(np.float64)
        calibration = self._original
        if calibration.rectified:
            rays = np.stack(
                [(pixels[:, 0] - self.geometry.cx) / self.geometry.focal_px,
                 (pixels[:, 1] - self.geometry.cy) / self.geometry.focal_px], axis=1,
            )  # fmt: skip
            positions, ratio = pixels, np.ones(len(pixels))
        else:
            undistort = cv2.fisheye.undistortPoints if calibration.model == "fisheye" else cv2.undistortPoints
            rays = undistort(
                pixels.reshape(-1, 1, 2), np.array(calibration.left_matrix), np.array(calibration.left_distortion),
                criteria=_UNDISTORT_CRITERIA,
            ).reshape(-1, 2)  # fmt: skip
            rotated = np.hstack([rays, np.ones((len(rays), 1))]) @ self.rotations[0].T
            geometry = self.geometry
            positions = np.stack(
                [geometry.focal_px * rotated[:, 0] / rotated[:, 2] + geometry.cx,
                 geometry.focal_px * rotated[:, 1] / rotated[:, 2] + geometry.cy], axis=1,
            )  # fmt: skip
            ratio = 1.0 / rotated[:, 2]  # the original camera's z of a point at rectified z = 1
        shape = (height, width)
        return (
            positions[:, 0].reshape(shape).astype(np.float32),
            positions[:, 1].reshape(shape).astype(np.float32),
            ratio.reshape(shape).astype(np.float32),
            rays.reshape(height, width, 2).astype(np.float32),
        )

    def _on_left(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        """``image`` (rectified grid) sampled at every original left pixel; the border pixels of the
        rectified grid reach half a pixel beyond it (where :meth:`_outside` is ``False``)."""
        map_x, map_y, _, _ = self._left_grid
        return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_REPLICATE)

    @cached_property
    def _outside(self) -> np.ndarray:
        """The original left pixels that fall outside the rectified frame (cut off by ``alpha``)."""
        map_x, map_y, _, _ = self._left_grid
        height, width = self.size
        return (map_x < -0.5) | (map_x > width - 0.5) | (map_y < -0.5) | (map_y > height - 0.5)

    def _disparity_on_left(self, disparity: ArrayLike) -> np.ndarray:
        """A rectified-grid disparity sampled at every original left pixel, 0 where unknown.

        Bilinear inside a surface; where the four neighbours differ by more than a pixel (a depth
        edge) or one of them is unknown, the nearest one, so that no point floats between a
        foreground and a background."""
        values = as_disparity_map(disparity)
        if values.shape != tuple(self.size):
            raise ShapeError(
                f"the disparity is {values.shape[0]}x{values.shape[1]} (HxW), but the rectified frames are "
                f"{self.size[0]}x{self.size[1]}"
            )
        values = np.where(np.isfinite(values) & (values > 0), values, 0).astype(np.float32)
        bilinear = self._on_left(values, cv2.INTER_LINEAR)
        nearest = self._on_left(values, cv2.INTER_NEAREST)
        known = self._on_left((values > 0).astype(np.float32), cv2.INTER_LINEAR)
        smooth = (np.abs(bilinear - nearest) <= 1.0) & (known > 1 - 1e-6)
        return np.where(self._outside, 0.0, np.where(smooth, bilinear, nearest)).astype(np.float32)

    def depth_on_left(self, disparity: ArrayLike) -> np.ndarray:
        """Depth ``[H, W]`` float32 on the original left image's pixels, from a rectified-grid
        disparity: the z of each pixel's point in the original left camera, in the calibration's
        unit; 0 where unknown (no disparity there, or cut off by the rectification)."""
        sampled = self._disparity_on_left(disparity)
        _, _, ratio, _ = self._left_grid
        return self.geometry.depth(sampled) * ratio

    def points_on_left(self, disparity: ArrayLike) -> np.ndarray:
        """Points ``[H, W, 3]`` float32 in the original left camera's frame (x right, y down, z
        forward), one per original left pixel; ``(0, 0, 0)`` where the depth is unknown."""
        depth = self.depth_on_left(disparity)
        _, _, _, rays = self._left_grid
        return np.stack([rays[..., 0] * depth, rays[..., 1] * depth, depth], axis=-1)

    def point_cloud(
        self, disparity: ArrayLike, rectified_left: ArrayLike, max_depth: float | None = None
    ) -> PointCloud:
        """The points of :meth:`points_on_left` with a depth (``<= max_depth`` if given), in
        row-major order of the original left pixels, coloured from the rectified left image."""
        if max_depth is not None and not max_depth > 0:
            raise InputError(f"max_depth must be positive or None, got {max_depth!r}")
        image = as_rgb_image(rectified_left, name="rectified_left")
        points = self.points_on_left(disparity)
        keep = points[..., 2] > 0
        if max_depth is not None:
            keep &= points[..., 2] <= max_depth
        colours = self._on_left(np.ascontiguousarray(image), cv2.INTER_LINEAR)
        return PointCloud(points=points[keep], colours=colours[keep].copy())


# --------------------------------------------------------------------------------- uncalibrated
def estimate_rectification(
    pairs: Iterable[tuple[np.ndarray, np.ndarray]], frames: int = 3
) -> tuple[Rectification, float]:
    """A rectification estimated from the first ``frames`` of ``pairs`` (a reader), no calibration.

    Matches features (:func:`bidastereo.rectification_check.match_features`), fits the
    fundamental matrix with RANSAC and turns it into two homographies
    (``cv2.stereoRectifyUncalibrated``). Returns it with the median |dy| (pixels) its inlier
    matches keep after rectification. Its depth is relative only: :attr:`Rectification.geometry`
    is ``None``.
    """
    left_points, right_points, size, _ = gather_matches(pairs, frames)
    if len(left_points) < 16:
        raise InputError(
            f"cannot estimate a rectification from the frames: only {len(left_points)} features match between "
            "the views in the first frames (too little texture); pass a calibration instead"
        )
    fundamental, inliers = cv2.findFundamentalMat(left_points, right_points, cv2.FM_RANSAC, 1.0, 0.999)
    if fundamental is None or fundamental.shape != (3, 3) or int(inliers.sum()) < 16:
        raise InputError(
            f"cannot estimate a rectification from the frames: no epipolar geometry fits the {len(left_points)} "
            "matched features; pass a calibration instead"
        )
    keep = inliers.ravel().astype(bool)
    left_points, right_points = left_points[keep], right_points[keep]
    height, width = size
    success, left_homography, right_homography = cv2.stereoRectifyUncalibrated(
        left_points, right_points, fundamental, (width, height)
    )
    if not success:
        raise InputError("cv2.stereoRectifyUncalibrated found no rectification for these frames; pass a calibration")

    def rectified(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
        return cv2.perspectiveTransform(points.reshape(-1, 1, 2), homography).reshape(-1, 2)

    disparities = rectified(left_homography, left_points)[:, 0] - rectified(right_homography, right_points)[:, 0]
    if np.median(disparities) < 0:  # mirrored: keep the left view on the left
        flip = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        left_homography, right_homography = flip @ left_homography, flip @ right_homography
    # The homographies fix disparity only up to an offset, and a projective warp lets it drift across
    # the image: shift the right view so that the smallest disparity among the (RANSAC inlier)
    # matches is 2% of the width, which keeps unmatched regions (a far wall) above 0 too.
    disparities = rectified(left_homography, left_points)[:, 0] - rectified(right_homography, right_points)[:, 0]
    offset = float(disparities.min()) - 0.02 * width
    shift = np.array([[1.0, 0.0, offset], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    right_homography = shift @ right_homography
    left_rectified, right_rectified = rectified(left_homography, left_points), rectified(right_homography, right_points)
    rectification = Rectification.from_homographies(
        size, left_homography, right_homography, source="the rectification estimated from the frames"
    )
    residual = float(np.median(np.abs(left_rectified[:, 1] - right_rectified[:, 1])))
    logger.info("estimated a rectification from %d matches: residual median |dy| %.2f px", len(left_points), residual)
    return rectification, residual


def _homography_maps(homography: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Remap maps of ``warpPerspective(image, homography)``: each output pixel's source position."""
    height, width = size
    rows, columns = np.mgrid[0:height, 0:width].astype(np.float32)
    source = cv2.perspectiveTransform(
        np.stack([columns.ravel(), rows.ravel()], axis=1).reshape(-1, 1, 2), np.linalg.inv(homography)
    ).reshape(height, width, 2)
    return cv2.convertMaps(source[..., 0], source[..., 1], cv2.CV_16SC2)
