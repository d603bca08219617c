"""Shape and dtype annotations of the tensors that cross the library's boundaries (jaxtyping).

Annotations document, the boundary checks: :mod:`bidastereo.inputs` validates what users pass
and :func:`bidastereo.flow.base.check_flow_output` what flow backends return, each with a clear
error. The test suite also checks every annotation at run time (``BIDASTEREO_TYPECHECK=1``).
Dimension names: ``frames`` (T), ``pairs`` (consecutive pairs, usually T - 1),
``height``/``width`` (of the grid the tensor lives on; ``height//4`` is a quarter of the
``height`` of another argument), ``batch_frames`` (b * T, video-major).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Union

import numpy as np
from jaxtyping import Float, Float32, Shaped
from torch import Tensor

#: One RGB frame, uint8 or float in [0, 255], channels first or last.
Frame = Union[
    Shaped[Tensor, "3 height width"],
    Shaped[Tensor, "height width 3"],
    Shaped[np.ndarray, "3 height width"],
    Shaped[np.ndarray, "height width 3"],
]
#: A whole view of a video, or any iterable of its frames.
Video = Union[
    Shaped[Tensor, "frames 3 height width"],
    Shaped[Tensor, "frames height width 3"],
    Shaped[np.ndarray, "frames 3 height width"],
    Shaped[np.ndarray, "frames height width 3"],
    Iterable[Frame],
]
#: An iterable of (left, right) frame pairs, e.g. a ``bidastereo.io`` reader.
FramePairs = Iterable[tuple[Frame, Frame]]

#: Checked frames inside the library: float32 RGB in [0, 255].
Images = Float32[Tensor, "frames 3 height width"]
Image = Float32[Tensor, "3 height width"]
#: Disparity in pixels (positive), one frame or a video.
Disparity = Float32[Tensor, "height width"]
DisparityVideo = Float32[Tensor, "frames height width"]
#: Flows of consecutive pairs at 1/4 resolution, (x, y) pixels of that grid.
PairFlows = Float32[Tensor, "pairs 2 quarter_height quarter_width"]
#: The same, next to the ``Images`` they were computed from (what a flow backend returns).
QuarterFlows = Float32[Tensor, "pairs 2 height//4 width//4"]
#: Sequence tensors of the network, ``[b * T, C, h, w]``.
Features = Float[Tensor, "batch_frames channels height width"]
Field = Float[Tensor, "batch 2 height width"]

__all__ = [
    "Disparity", "DisparityVideo", "Features", "Field", "Frame", "FramePairs", "Image", "Images", "PairFlows",
    "QuarterFlows", "Video",
]
