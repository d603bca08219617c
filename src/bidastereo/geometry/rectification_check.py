"""The check before predicting: is the stereo input rectified, and is the left view on the left?

The network assumes rectified pairs (a scene point on the same row in both views, ``x_right =
x_left - d`` with ``d >= 0``) and gives a confident wrong answer otherwise. On the first frames,
SIFT features are matched between the views (Lowe's ratio test, then RANSAC on the fundamental
matrix, which assumes nothing about rectification) and two numbers are measured on the inliers:
the median vertical offset ``|y_left - y_right|`` and the share of negative disparities
(``x_left - x_right < -0.5`` px). :func:`check_rectification` stops with one
:class:`~bidastereo.errors.InputError` when the median offset is above
:data:`MAX_MEDIAN_DY` pixels (not rectified) or most disparities are negative (swapped), and lets
the input through, with a warning, when too few features match to tell.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

__all__ = [
    "MATCHING_WIDTH",
    "MAX_MEDIAN_DY",
    "MIN_MATCHES",
    "RectificationMeasurement",
    "check_rectification",
    "gather_matches",
    "match_features",
    "measure_rectification",
]

logger = logging.getLogger(__name__)

#: The largest median |dy| (pixels) of a pair that passes as rectified.
MAX_MEDIAN_DY = 1.0

#: Fewer RANSAC inliers than this and the check cannot tell; it lets the input through.
MIN_MATCHES = 20

#: A disparity below this (pixels) counts as negative; matches of far points scatter around 0.
_NEGATIVE = -0.5

#: Frames wider than this are matched at this width (pixels).
MATCHING_WIDTH = 640

#: A left and a right frame, RGB ``uint8`` ``[H, W, 3]`` (as :mod:`bidastereo.io`'s readers yield them).
StereoPair = tuple[np.ndarray, np.ndarray]


def match_features(left: np.ndarray, right: np.ndarray, max_features: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Matched SIFT features of an RGB ``uint8`` pair: ``(left [N, 2], right [N, 2])`` float32 (x, y)
    in pixels of the pair, each match clearly better than the second best (Lowe's ratio test, 0.8).

    SIFT rather than ORB: its positions are sub-pixel, and its matches hold on the repetitive
    textures where ORB's were mostly wrong. The grey images are contrast-equalised (CLAHE), so
    that dim footage still gives features, and frames wider than :data:`MATCHING_WIDTH` are
    matched at that width (the cost stays a fraction of a second; positions are scaled back).
    """
    scale = min(1.0, MATCHING_WIDTH / left.shape[1])
    equalise = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))
    grey = []
    for view in (left, right):
        image = cv2.cvtColor(np.ascontiguousarray(view), cv2.COLOR_RGB2GRAY)
        if scale < 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        grey.append(equalise.apply(image))
    sift = cv2.SIFT_create(nfeatures=max_features)
    (left_keys, left_descriptors), (right_keys, right_descriptors) = (sift.detectAndCompute(g, None) for g in grey)
    empty = np.zeros((0, 2), np.float32)
    if left_descriptors is None or right_descriptors is None or len(right_keys) < 2:
        return empty, empty
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(left_descriptors, right_descriptors, k=2)
    matches = [pair[0] for pair in pairs if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance]
    if not matches:
        return empty, empty
    left_points = np.array([left_keys[m.queryIdx].pt for m in matches], np.float32) / scale
    right_points = np.array([right_keys[m.trainIdx].pt for m in matches], np.float32) / scale
    return left_points, right_points


def gather_matches(
    pairs: Iterable[StereoPair], frames: int = 3, enough: int = 200
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int]:
    """The matched features of the first ``frames`` pairs together (fewer once ``enough`` matched),
    the frames' ``(H, W)`` and how many pairs were read."""
    lefts, rights, size = [], [], None
    frames_iter = iter(pairs)
    try:
        for _, (left, right) in zip(range(frames), frames_iter):
            size = left.shape[:2]
            left_points, right_points = match_features(left, right)
            lefts.append(left_points)
            rights.append(right_points)
            if sum(map(len, lefts)) >= enough:
                break
    finally:
        getattr(frames_iter, "close", lambda: None)()  # a reader's generator releases its files
    if size is None:
        raise InputError("the stereo input has no frames")
    return np.concatenate(lefts), np.concatenate(rights), (int(size[0]), int(size[1])), len(lefts)


@dataclass(frozen=True)
class RectificationMeasurement:
    """How far a pair is from rectified, measured on ``matches`` RANSAC inliers of ``frames`` pairs.

    ``median_dy``: median ``|y_left - y_right|`` in pixels (``nan`` without matches);
    ``negative_share``: the share of matches with ``x_left - x_right < -0.5`` px; ``seconds``: the
    cost of the measurement.
    """

    matches: int
    median_dy: float
    negative_share: float
    frames: int
    seconds: float

    @property
    def conclusive(self) -> bool:
        """Enough matches to tell (:data:`MIN_MATCHES`)."""
        return self.matches >= MIN_MATCHES

    @property
    def rectified(self) -> bool:
        return self.median_dy <= MAX_MEDIAN_DY

    @property
    def swapped(self) -> bool:
        return self.negative_share > 0.5

    def summary(self) -> str:
        """``"median |dy| 0.21 px, 3% negative disparities, over 412 matches of 3 frames (18 ms)"``."""
        return (
            f"median |dy| {self.median_dy:.2f} px, {self.negative_share:.0%} negative disparities, over "
            f"{self.matches} matches of {self.frames} frame{'s' * (self.frames != 1)} ({self.seconds * 1000:.0f} ms)"
        )


def measure_rectification(pairs: Iterable[StereoPair], frames: int = 3) -> RectificationMeasurement:
    """Measure the first ``frames`` pairs of ``pairs`` (a reader, or any iterable of RGB pairs)."""
    start = time.perf_counter()
    left_points, right_points, _, used = gather_matches(pairs, frames)
    if len(left_points) >= 8:
        _, inliers = cv2.findFundamentalMat(left_points, right_points, cv2.FM_RANSAC, 2.0, 0.999)
        if inliers is not None:
            keep = inliers.ravel().astype(bool)
            left_points, right_points = left_points[keep], right_points[keep]
    count = len(left_points)
    if count == 0:
        return RectificationMeasurement(0, float("nan"), 0.0, used, time.perf_counter() - start)
    median_dy = float(np.median(np.abs(left_points[:, 1] - right_points[:, 1])))
    negative = float(np.mean(left_points[:, 0] - right_points[:, 0] < _NEGATIVE))
    return RectificationMeasurement(count, median_dy, negative, used, time.perf_counter() - start)


def check_rectification(pairs: Iterable[StereoPair], frames: int = 3) -> RectificationMeasurement:
    """Stop (:class:`~bidastereo.errors.InputError`) on a pair that is not rectified or looks swapped.

    Returns the measurement of a pair that passes; one with too few matches to tell passes with a
    warning.
    """
    measured = measure_rectification(pairs, frames)
    if not measured.conclusive:
        logger.warning(
            "the rectification check found only %d matching features in the first frames, too few to tell whether "
            "the input is rectified; going on",
            measured.matches,
        )
        return measured
    if not measured.rectified:
        raise InputError(
            f"the stereo input does not look rectified: the median vertical offset between {measured.matches} "
            f"matched features of the left and right views is {measured.median_dy:.1f} px (a rectified pair has "
            f"at most {MAX_MEDIAN_DY:g} px). Rectify it with the rig's calibration (open_stereo(..., "
            "calibration=...)) or with a rectification estimated from the frames (relative depth only), or skip "
            "this check if the pair is rectified",
            cli_hint="--calibration FILE, --rectify auto, or --no-rectification-check",
        )
    if measured.swapped:
        raise InputError(
            f"the stereo input looks swapped: {measured.negative_share:.0%} of {measured.matches} matched features "
            "have a negative disparity (the point lies further right in the right view than in the left one). "
            "Pass the left view first, or skip this check to predict anyway",
            cli_hint="swap LEFT and RIGHT, or --no-rectification-check",
        )
    logger.info("rectification check passed: %s", measured.summary())
    return measured
