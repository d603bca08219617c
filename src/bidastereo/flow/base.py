"""The optical-flow backend contract, the registry of backend names, and the output check.

Convention (spec section 1): for consecutive right-view frames ``i`` and ``i + 1``,

* ``backward[i]`` is the flow ``f`` of the pair (frame i -> frame i+1): ``R[i](x) ~ R[i+1](x + f)``;
  warping frame ``i + 1`` (or its features) by it pulls frame ``i + 1`` onto frame ``i``;
* ``forward[i]`` is the flow of the pair (frame i+1 -> frame i): warping frame ``i`` by it pulls
  frame ``i`` onto frame ``i + 1``.

Flows are in pixels of the 1/4-resolution grid, ``(x, y)`` channel order, float32, on the
device of the frames they were computed from.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ..errors import FlowBackendError
from ..typing import Images, PairFlows, QuarterFlows


class FlowBackend(abc.ABC):
    """Computes the forward and backward flows of consecutive frame pairs of a chunk.

    Subclass it and implement :meth:`compute`. ``frames`` is ``[T, 3, H, W]`` float RGB in
    ``[0, 255]`` on the model's device, already padded (``H`` and ``W`` multiples of 32);
    ``pairs`` lists the indices ``i`` (``0 <= i < T - 1``) of the pairs ``(i, i + 1)`` wanted.
    Return ``(forward, backward)``, each ``[len(pairs), 2, H // 4, W // 4]`` float32 on the
    frames' device, in the order of ``pairs``, following the module's convention.

    ``frame_ids``, when given, are the frames' indices in their video. A backend may cache
    per-frame work under them until :meth:`reset`, but one backend can serve several videos
    streamed at the same time, so a cached entry must be checked against the frame itself
    (:class:`~bidastereo.flow.RAFTFlow` compares pixels).
    """

    #: Name used in error messages (and in the registry, for built-in backends).
    name: str = "flow backend"

    @abc.abstractmethod
    def compute(
        self, frames: Images, pairs: Sequence[int], *, frame_ids: Sequence[int] | None = None
    ) -> tuple[QuarterFlows, QuarterFlows]:
        """Return ``(forward, backward)`` flows of the requested consecutive pairs."""

    def reset(self) -> None:
        """Forget every cached result (a new video starts). The default caches nothing."""

    def to(self, device: torch.device | str) -> FlowBackend:
        """Move the backend's weights, if it has any, to ``device``; returns ``self``."""
        return self


_REGISTRY: dict[str, Callable[..., FlowBackend]] = {}


def register_flow_backend(name: str, factory: Callable[..., FlowBackend]) -> None:
    """Make ``flow=name`` select the backend that ``factory(**options)`` builds.

    The factory receives keyword arguments from the model: ``raft`` (the checkpoint's RAFT
    network, already on the model's device) and ``device``; it may ignore those it does not need.
    """
    if not name or not isinstance(name, str):
        raise FlowBackendError(f"a flow backend name must be a non-empty string, got {name!r}")
    _REGISTRY[name] = factory


def registered_flow_backends() -> list[str]:
    """The names that ``flow=`` accepts, sorted."""
    return sorted(_REGISTRY)


def create_flow_backend(name: str, **options) -> FlowBackend:
    """Build the registered backend ``name``; an unknown name lists the registered ones."""
    factory = _REGISTRY.get(name)
    if factory is None:
        raise FlowBackendError(
            f"unknown flow backend {name!r}; registered backends: "
            + ", ".join(repr(n) for n in registered_flow_backends())
        )
    return factory(**options)


def check_flow_output(
    backend: FlowBackend, result: object, num_pairs: int, height: int, width: int, device: torch.device
) -> tuple[PairFlows, PairFlows]:
    """Verify what ``backend.compute`` returned against the contract; name the backend if not.

    ``height`` and ``width`` are the padded frame size; the flows must be at a quarter of it.
    """
    label = f"flow backend {getattr(backend, 'name', type(backend).__name__)!r}"
    if not (isinstance(result, tuple | list) and len(result) == 2):
        raise FlowBackendError(f"{label} must return a (forward, backward) pair, got {type(result).__name__}")
    expected = (num_pairs, 2, height // 4, width // 4)
    for direction, flow in zip(("forward", "backward"), result):
        if not isinstance(flow, Tensor):
            raise FlowBackendError(f"{label} returned a {type(flow).__name__} as {direction} flow, not a tensor")
        if tuple(flow.shape) != expected:
            raise FlowBackendError(
                f"{label} returned {direction} flow of shape {tuple(flow.shape)}, expected {expected}"
            )
        if flow.dtype != torch.float32:
            raise FlowBackendError(f"{label} returned {direction} flow of dtype {flow.dtype}, expected torch.float32")
        if not _same_device(flow.device, device):
            raise FlowBackendError(f"{label} returned {direction} flow on {flow.device}, expected {device}")
        if not bool(torch.isfinite(flow).all()):
            raise FlowBackendError(f"{label} returned {direction} flow with NaN or infinite values")
    return result[0], result[1]


def _same_device(actual: torch.device, expected: torch.device) -> bool:
    """``cuda`` and ``cuda:0`` name the same device when 0 is the current one."""
    if actual.type != expected.type:
        return False
    if actual.index is None or expected.index is None:
        current = torch.cuda.current_device() if actual.type == "cuda" else 0
        return (actual.index or current) == (expected.index or current)
    return actual.index == expected.index
