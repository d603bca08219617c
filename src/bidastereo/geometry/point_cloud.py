"""A coloured point cloud: what back-projecting a disparity gives
(:meth:`~bidastereo.geometry.rectification.Rectification.point_cloud`,
:func:`bidastereo.io.disparity_to_point_cloud`) and what a PLY file holds (:mod:`bidastereo.io.pointcloud`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PointCloud:
    """Points ``[N, 3]`` float32 (x, y, z) and their colours ``[N, 3]`` uint8 (RGB)."""

    points: np.ndarray
    colours: np.ndarray
