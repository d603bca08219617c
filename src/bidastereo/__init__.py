"""bidastereo: temporally consistent disparity from stereo videos (BiDAStereo, ECCV 2024).

Start with :class:`StereoVideoModel`::

    model = bidastereo.StereoVideoModel.from_pretrained("bidastereo-sf-dr")
    disparity = model.predict(left_frames, right_frames).disparity   # [T, H, W] float32
"""

from .config import BiDAStereoConfig, EncoderConfig, RAFTConfig, StereoConfig
from .errors import (
    BiDAStereoError,
    CheckpointError,
    DownloadError,
    FlowBackendError,
    InputError,
    OutputExistsError,
    ReadError,
    ShapeError,
)
from .flow import DISFlow, FlowBackend, RAFTFlow, register_flow_backend, registered_flow_backends
from .hub import PRETRAINED, list_pretrained
from .model import DisparityResult, StereoVideoModel

__version__ = "0.2.0"

__all__ = [
    "PRETRAINED",
    "BiDAStereoConfig",
    "BiDAStereoError",
    "CheckpointError",
    "DISFlow",
    "DisparityResult",
    "DownloadError",
    "EncoderConfig",
    "FlowBackend",
    "FlowBackendError",
    "InputError",
    "OutputExistsError",
    "RAFTConfig",
    "RAFTFlow",
    "ReadError",
    "ShapeError",
    "StereoConfig",
    "StereoVideoModel",
    "list_pretrained",
    "register_flow_backend",
    "registered_flow_backends",
]
