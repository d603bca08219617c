"""bidastereo: temporally consistent disparity from stereo videos (BiDAStereo, ECCV 2024).

Start with :class:`StereoVideoModel`::

    model = bidastereo.StereoVideoModel.from_pretrained("bidastereo-sf-dr")
    disparity = model.predict(left_frames, right_frames).disparity   # [T, H, W] float32

``BIDASTEREO_TYPECHECK=1`` in the environment checks every annotated function of the package at
run time, shapes and dtypes included (jaxtyping's import hook with beartype, installed here
before any module of the package is imported; ``pip install ".[typecheck]"`` in a checkout).
"""

import os as _os

if _os.environ.get("BIDASTEREO_TYPECHECK") == "1":
    try:
        import beartype as _beartype  # noqa: F401
    except ImportError:
        raise ImportError(
            "BIDASTEREO_TYPECHECK=1 checks the annotations of bidastereo with beartype, which is not installed: "
            'pip install ".[typecheck]" in a checkout (or unset BIDASTEREO_TYPECHECK)'
        ) from None
    from jaxtyping import install_import_hook as _install_import_hook

    # PEP 484's numeric tower: an int is a valid float (fps=30), a float a valid complex.
    _install_import_hook("bidastereo", "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))")

from ._deprecation import moved_modules as _moved_modules
from ._version import __version__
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
from .export import engine as _onnx_engine  # noqa: F401  (registers engine="onnxruntime": docs/export.md)

#: The modules that moved into the layer folders (docs/README.md, "Layout") in 0.3, at their old
#: paths: importable until 0.4, with a DeprecationWarning naming the new path.
_MOVED_MODULES = {
    "bidastereo.augmentation": "bidastereo.training.augmentation",
    "bidastereo.calibration": "bidastereo.geometry.calibration",
    "bidastereo.cli": "bidastereo.apps.cli",
    "bidastereo.distributed": "bidastereo.apps.distributed",
    "bidastereo.engines": "bidastereo.export.engine",
    "bidastereo.evaluation": "bidastereo.training.evaluation",
    "bidastereo.inputs": "bidastereo.inference.inputs",
    "bidastereo.jobs": "bidastereo.apps.jobs",
    "bidastereo.live": "bidastereo.apps.live",
    "bidastereo.online": "bidastereo.inference.online",
    "bidastereo.outputs": "bidastereo.apps.outputs",
    "bidastereo.photos": "bidastereo.training.photos",
    "bidastereo.raycast": "bidastereo.training.raycast",
    "bidastereo.rectification": "bidastereo.geometry.rectification",
    "bidastereo.rectification_check": "bidastereo.geometry.rectification_check",
    "bidastereo.schedule": "bidastereo.inference.schedule",
    "bidastereo.settings": "bidastereo.inference.settings",
    "bidastereo.streaming": "bidastereo.inference.streaming",
    "bidastereo.synthetic": "bidastereo.training.synthetic",
}
_moved_modules(_MOVED_MODULES, since="0.3", removed_in="0.4")
#: Two internal modules that left ``io`` for the package's root in 0.3, since every layer writes
#: files atomically and checks arrays, ``geometry`` included, on which ``io``'s readers build: their
#: names stay public where they were, in ``bidastereo.io``; the old module paths work until 0.4.
_moved_modules(
    {"bidastereo.io.arrays": "bidastereo.arrays", "bidastereo.io.atomic": "bidastereo.atomic"}, since="0.3", removed_in="0.4"
)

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
