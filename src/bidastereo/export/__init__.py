"""One window of a BiDAStereo network as an ONNX graph, and that graph run by onnxruntime (docs/export.md).

The graph is the stereo network over one window, at a fixed number of refinement iterations:

* inputs ``left``, ``right`` ``[T, 3, H, W]`` float32 RGB in [0, 255], padded as ``predict`` pads
  them (:meth:`bidastereo.ops.Padding.for_size`: replicated borders up to multiples of 32, at
  least the config's ``min_padded_size``); ``flow_forward``, ``flow_backward`` ``[T - 1, 2, H/4,
  W/4]``, the right view's optical flow between consecutive frames in quarter-resolution pixels
  (the flow-backend contract, :mod:`bidastereo.flow.base`); ``motion_state`` ``[T, S, H/c, W/c]``
  and ``carried`` ``[T]``: frame ``t`` starts from ``motion_state[t]`` where ``carried[t]`` is 1,
  from the network's learned initial state where it is 0 (all zeros: no carried state);
* outputs ``disparity`` ``[T, H, W]`` (positive pixels, padded: crop it as the input was padded)
  and ``motion_state_out`` ``[T, S, H/c, W/c]``, the state a next window may start from.

``c`` is the coarsest scale of the cascade (``config.stereo.scales[0]``: 16). The flow backend
stays outside the graph, so RAFT, DIS or a caller's own flow feeds it. The graph uses standard
ONNX operators only (``GridSample`` for warping and sampling, opset 16 or later). The file carries
its config, settings and the package version as metadata (:func:`read_onnx_metadata`).
Exporting needs the ``[onnx]`` extra: onnx, onnxruntime and onnxscript (PyTorch's exporter).

The folder holds the export layer: the graph (:mod:`.graph`, whose names this package exports)
and the engine that runs a model's windows on it (:mod:`.engine`, registered as
``engine="onnxruntime"`` in :mod:`bidastereo.inference.window_engine`, whose protocol it
implements). It may import the network, ``ops``, ``config``, ``hub`` (the cache of exported
graphs), ``weights`` and the inference layer (its settings and the engine registry); nothing but
the package's ``__init__`` (which registers the engine) and the applications imports it: the
model knows the engine by its name only.
"""

from .graph import (
    METADATA_KEY,
    ExportedWindow,
    OnnxWindow,
    WindowGraph,
    export_network,
    export_onnx,
    read_onnx_metadata,
)

__all__ = ["METADATA_KEY", "ExportedWindow", "OnnxWindow", "WindowGraph", "export_network", "export_onnx", "read_onnx_metadata"]
