"""Proxy labels: OpenCV's semi-global matching where it is confident (Tonioni et al., ICCV 2017).

A classical matcher is wrong in textureless regions and at occlusions but right, to a pixel,
almost everywhere else; kept where it passes a left-right check (the right view's own SGBM
disparity confirms it within 1 px) and SGBM's uniqueness test (the best cost beats the second
by 10%), its disparities supervise a network on footage that has no ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ProxyLabels", "disparity_range", "left_right_consistent", "proxy_labels", "sgbm_disparity"]


@dataclass(frozen=True)
class ProxyLabels:
    """SGBM's disparity ``[H, W]`` float32 (NaN where it gave none) and where it is confident."""

    disparity: np.ndarray
    confident: np.ndarray  # bool [H, W]

    @property
    def share(self) -> float:
        """The fraction of the frame's pixels with a confident label."""
        return float(self.confident.mean())


def disparity_range(largest: float, width: int) -> int:
    """SGBM's ``numDisparities`` for disparities up to ``largest`` px: a multiple of 16, with a
    quarter to spare, at most half the width (rounded down to 16), at least 16."""
    wanted = 16 * math.ceil(max(largest * 1.25, 1.0) / 16)
    return int(max(16, min(wanted, (width // 2) // 16 * 16)))


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> np.ndarray:
    """SGBM (3-way) on RGB ``uint8 [H, W, 3]`` views: the left view's disparity, NaN where none."""
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block, P1=8 * 3 * block**2, P2=32 * 3 * block**2,
        disp12MaxDiff=-1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    grey = [cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY) for image in (left, right)]
    disparity = matcher.compute(*grey).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan  # OpenCV marks pixels without a value with minDisparity - 1
    return disparity


def left_right_consistent(left_disparity: np.ndarray, right_disparity: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Where the right view's disparity confirms the left's: ``|d_L(x) - d_R(x - d_L(x))| <= tolerance``.

    False where either has no value or the match falls outside the frame: at occlusions the
    left value is a guess that the right view does not repeat.
    """
    width = left_disparity.shape[-1]
    target = np.rint(np.arange(width) - np.nan_to_num(left_disparity, nan=0.0)).astype(np.int64)
    inside = (target >= 0) & (target < width)
    matched = np.take_along_axis(right_disparity, np.clip(target, 0, width - 1), axis=-1)
    with np.errstate(invalid="ignore"):
        return np.isfinite(left_disparity) & inside & (np.abs(left_disparity - matched) <= tolerance)


def proxy_labels(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> ProxyLabels:
    """SGBM's disparity of the left view and where it passes the left-right check.

    The right view's disparity is SGBM's on the mirrored pair with the views swapped, mirrored
    back (OpenCV matches leftwards only).
    """
    left_disparity = sgbm_disparity(left, right, num_disparities, block)
    mirrored = sgbm_disparity(right[:, ::-1], left[:, ::-1], num_disparities, block)
    right_disparity = mirrored[:, ::-1]
    confident = left_right_consistent(left_disparity, right_disparity) & (left_disparity > 0)
    return ProxyLabels(left_disparity, confident)
