"""What runs one window's stereo network in place of PyTorch: the protocol the streaming loop calls.

A :class:`WindowEngine` gives, for a number of refinement iterations, a :class:`WindowRun`: the
window's padded frames, the right view's flows between them and the motion states it starts from
(with which of them are carried in) in; the padded disparity and the motion states out. The
onnxruntime engine of :mod:`bidastereo.export.engine` is one; without an engine the network runs
in PyTorch, with the caches of :mod:`.streaming`. The inference layer knows engines by this
protocol only, so it never imports the export layer that implements one.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor


@runtime_checkable
class WindowRun(Protocol):
    """One window's network at fixed iterations, as :class:`bidastereo.export.WindowGraph` takes it."""

    def accepts(self, frames: int, height: int, width: int) -> bool:
        """Whether it runs a window of ``frames`` padded ``height x width`` frames (else PyTorch does)."""
        ...

    def __call__(
        self, left: Tensor, right: Tensor, flow_forward: Tensor, flow_backward: Tensor, motion_state: Tensor, carried: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``(disparity [T, H, W], motion_state_out)``, float32 on the CPU."""
        ...


@runtime_checkable
class WindowEngine(Protocol):
    """What runs the windows of a model's network: ``name`` (as ``StereoVideoModel.engine`` shows it)
    and the :class:`WindowRun` for a number of iterations."""

    name: str

    def window(self, iters: int) -> WindowRun: ...
