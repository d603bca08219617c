"""What runs a window's stereo network: PyTorch (the default), or onnxruntime on an exported graph.

:class:`OnnxRuntimeEngine` is a :class:`~bidastereo.inference.window_engine.WindowEngine`, the
protocol the streaming loop calls, registered there as ``"onnxruntime"`` when this module is
imported (the package's ``__init__`` does), so neither the inference layer nor the model imports it.

``StereoVideoModel(..., engine="onnxruntime")`` (or ``from_pretrained(..., engine=...)``) gives
the model an :class:`OnnxRuntimeEngine`: the schedules, the caches of features and flows, and
the flow backend stay as they are, and each window's network runs as the ONNX graph of
:mod:`bidastereo.export` in onnxruntime. The graph for a number of iterations is exported once
(it takes minutes) into the cache folder, under a key made of the weights' and the config's hash,
the iterations and the versions of bidastereo and PyTorch, then reused by every later model with
the same weights. Its axes are dynamic, so one graph serves every window length of at least its
``min_frames`` and every frame size; shorter windows (a video of fewer frames) run in PyTorch.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from pathlib import Path

import torch

from .._version import __version__
from ..errors import InputError
from ..hub import cache_dir
from ..inference.window_engine import make_engine, register_engine, registered_engines
from ..network import BiDAStereoNet
from ..weights import network_sha256
from .graph import OnnxWindow, export_network, require_onnx

__all__ = ["ENGINES", "OnnxRuntimeEngine", "make_engine"]

logger = logging.getLogger(__name__)
#: The window a cached graph is traced on (its axes are dynamic): 5 frames at the smallest padded size.
_TRACE_FRAMES = 5
_OPSET = 18


class OnnxRuntimeEngine:
    """A network's windows run by onnxruntime, one exported graph per number of iterations.

    ``cache``: the folder of exported graphs (default ``<bidastereo cache>/onnx``, see
    :func:`bidastereo.hub.cache_dir`). ``threads``: onnxruntime's intra-op threads (default
    PyTorch's, :func:`torch.get_num_threads`, read when a graph is first loaded).
    """

    name = "onnxruntime"

    def __init__(self, network: BiDAStereoNet, *, cache: str | Path | None = None, threads: int | None = None) -> None:
        require_onnx(exporting=True)  # it exports on first use
        self.network = network
        self.cache = Path(cache) if cache is not None else cache_dir() / "onnx"
        self.threads = threads
        self._windows: dict[int, object] = {}
        self._lock = threading.Lock()
        self._weights_hash: str | None = None

    def key(self, iters: int) -> str:
        """The cache key of the graph for ``iters``: what the graph computes, and who exported it."""
        if self._weights_hash is None:
            self._weights_hash = network_sha256(self.network)
        versions = hashlib.sha256(f"{__version__} {torch.__version__} opset {_OPSET}".encode()).hexdigest()
        return f"{self._weights_hash[:24]}-iters{iters}-{versions[:8]}"

    def path(self, iters: int) -> Path:
        """Where the graph for ``iters`` is cached."""
        return self.cache / f"{self.key(iters)}.onnx"

    def window(self, iters: int):
        """The :class:`~bidastereo.export.OnnxWindow` for ``iters``: loaded, exported first if not cached."""
        with self._lock:
            if iters not in self._windows:
                path = self.path(iters)
                if not path.is_file():
                    self.cache.mkdir(parents=True, exist_ok=True)
                    side = max(self.network.config.min_padded_size, 64)
                    logger.warning("exporting the network at %d iterations to %s (once; it takes minutes)", iters, path)
                    exported = export_network(
                        self.network, path, frames=_TRACE_FRAMES, padded_size=(side, side), iters=iters, opset=_OPSET,
                        overwrite=True,
                    )  # fmt: skip
                    logger.info("exported in %.0f s (%.1f MB)", exported.seconds, exported.bytes / 1e6)
                window = OnnxWindow(path, threads=self.threads)
                if not (window.metadata["dynamic_frames"] and window.metadata["dynamic_size"]):
                    raise InputError(
                        f"PyTorch's exporter fixed the window length or size of this network's graph ({path}); "
                        "the onnxruntime engine needs dynamic axes: use engine='pytorch'"
                    )
                self._windows[iters] = window
            return self._windows[iters]


register_engine("onnxruntime", OnnxRuntimeEngine, devices=("cpu",))  # onnxruntime's CPU provider, fp32

#: The engines a model can run its windows on, once this module has registered its own
#: (:func:`bidastereo.inference.window_engine.registered_engines` also lists engines registered later).
ENGINES = registered_engines()
