"""Reading stereo frames and videos, writing disparity, depth and visualisations.

Conventions shared by the whole subpackage (see ``docs/io.md``):

* images are RGB ``uint8`` ``[H, W, 3]`` numpy arrays; the BGR order of OpenCV never leaks out;
* disparity maps are float32 ``[H, W]`` in pixels; writers also accept torch tensors;
* every writer is atomic (temporary file + rename, :mod:`bidastereo.atomic`) and refuses to
  replace an existing file unless ``overwrite=True``.

It may import the package's root utilities (``atomic``, ``arrays``, ``errors``) and ``geometry``
(a calibrated reader rectifies with it); never the network, the inference engine, training or the
applications.
"""

from ..atomic import AtomicFile, remove_stale_temporaries
from .colour import DisparityColorizer, colorize_disparity
from .depth import disparity_to_depth
from .frames import (
    RectifiedStereo,
    SideBySideVideo,
    StereoFrameFolders,
    StereoReader,
    StereoVideoFiles,
    natural_sort_key,
    open_stereo,
)
from .ground_truth import read_disparity, read_sintel_disparity, read_sintel_occlusion
from .images import read_rgb_image, write_rgb_png
from .npy import read_npy_disparity, write_npy_disparity
from .pfm import read_pfm, write_pfm
from .png16 import PNG16_MAX_DISPARITY, read_png16_disparity, write_png16_disparity
from .pointcloud import PointCloud, disparity_to_point_cloud, read_ply, write_ply, write_point_cloud
from .video_writer import VideoWriter

__all__ = [
    "PNG16_MAX_DISPARITY",
    "AtomicFile",
    "remove_stale_temporaries",
    "DisparityColorizer",
    "PointCloud",
    "RectifiedStereo",
    "SideBySideVideo",
    "StereoFrameFolders",
    "StereoReader",
    "StereoVideoFiles",
    "VideoWriter",
    "colorize_disparity",
    "disparity_to_depth",
    "disparity_to_point_cloud",
    "natural_sort_key",
    "open_stereo",
    "read_disparity",
    "read_npy_disparity",
    "read_pfm",
    "read_ply",
    "read_png16_disparity",
    "read_rgb_image",
    "read_sintel_disparity",
    "read_sintel_occlusion",
    "write_npy_disparity",
    "write_pfm",
    "write_ply",
    "write_point_cloud",
    "write_png16_disparity",
    "write_rgb_png",
]
