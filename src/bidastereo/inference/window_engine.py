"""What runs one window's stereo network in place of PyTorch: the protocol the streaming loop calls,
and the registry of engines by name.

A :class:`WindowEngine` gives, for a number of refinement iterations, a :class:`WindowRun`: the
window's padded frames, the right view's flows between them and the motion states it starts from
(with which of them are carried in) in; the padded disparity and the motion states out. Without an
engine (``"pytorch"``) the network runs in PyTorch, with the caches of :mod:`.streaming`.

Engines are known here by this protocol and by name only: a layer above registers its own with
:func:`register_engine` (the export layer registers ``"onnxruntime"``, :mod:`bidastereo.export.engine`,
when the package is imported), and :func:`make_engine` builds the one a model asks for. So neither
this layer nor the model imports the layers that implement engines.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from ..errors import InputError
from ..network import BiDAStereoNet

__all__ = ["WindowEngine", "WindowRun", "make_engine", "register_engine", "registered_engines"]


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
    """What runs the windows of a model's network: ``name`` (as ``StereoVideoModel.engine`` shows it),
    ``network`` (the network it runs) and the :class:`WindowRun` for a number of iterations."""

    name: str
    network: BiDAStereoNet

    def window(self, iters: int) -> WindowRun: ...


@dataclass(frozen=True)
class _Registration:
    factory: Callable[[BiDAStereoNet], WindowEngine]
    devices: tuple[str, ...]


#: The engines by name, besides ``"pytorch"`` (no engine object): filled by :func:`register_engine`.
_REGISTRY: dict[str, _Registration] = {}


def register_engine(name: str, factory: Callable[[BiDAStereoNet], WindowEngine], *, devices: tuple[str, ...]) -> None:
    """Make ``engine=name`` run a model's windows on ``factory(network)``, on the device types
    ``devices`` (``("cpu",)``: ``torch.device.type`` names)."""
    if not name or not isinstance(name, str) or name == "pytorch":
        raise InputError(f"an engine name must be a non-empty string other than 'pytorch', got {name!r}")
    if not devices:
        raise InputError(f"engine {name!r} must name the device types it runs on")
    _REGISTRY[name] = _Registration(factory, tuple(devices))


def registered_engines() -> tuple[str, ...]:
    """The names ``engine=`` accepts: ``"pytorch"`` first, then the registered ones, sorted."""
    return ("pytorch", *sorted(_REGISTRY))


def make_engine(
    engine: str | WindowEngine | None, network: BiDAStereoNet, device: torch.device
) -> WindowEngine | None:
    """The engine object for a model (``None`` for PyTorch), after checking the name and the device.

    An engine object given (for its own cache folder or threads) must be a registered engine's and
    run the model's network."""
    if engine is None or engine == "pytorch":
        return None
    name = engine if isinstance(engine, str) else getattr(engine, "name", None)
    registration = _REGISTRY.get(name) if isinstance(name, str) else None
    if registration is None:
        raise InputError(f"engine must be one of {registered_engines()} or a registered engine's object, got {engine!r}")
    if device.type not in registration.devices:
        raise InputError(
            f"engine={name!r} runs on {' or '.join(registration.devices)}; use device={registration.devices[0]!r} (got {device})"
        )
    if isinstance(engine, str):
        return registration.factory(network)
    if engine.network is not network:
        raise InputError(f"this {type(engine).__name__} was built for another network than the model's")
    return engine
