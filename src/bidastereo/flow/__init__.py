"""Pluggable optical-flow backends: RAFT as in the paper, OpenCV's DIS, or your own.

Select one with ``flow="raft" | "dis" | <FlowBackend instance>``; register a name for your own
with :func:`register_flow_backend`. The contract and the flow convention: :mod:`.base`.
"""

from __future__ import annotations

from ..errors import FlowBackendError
from .base import (
    FlowBackend,
    check_flow_output,
    create_flow_backend,
    register_flow_backend,
    registered_flow_backends,
)
from .dis import DISFlow
from .raft import RAFTFlow


def _raft_factory(raft=None, **_) -> RAFTFlow:
    if raft is None:
        raise FlowBackendError("the 'raft' flow backend needs the RAFT weights of a checkpoint (raft.model.*)")
    return RAFTFlow(raft)


register_flow_backend("raft", _raft_factory)
register_flow_backend("dis", lambda **_: DISFlow())

__all__ = [
    "DISFlow",
    "FlowBackend",
    "RAFTFlow",
    "check_flow_output",
    "create_flow_backend",
    "register_flow_backend",
    "registered_flow_backends",
]
