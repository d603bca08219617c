"""The BiDAStereo networks, one module per part of the paper's figure."""

from .cascade import BiDAStereoNet, CascadeOutput, RefinementState
from .raft import RAFT

__all__ = ["BiDAStereoNet", "CascadeOutput", "RAFT", "RefinementState"]
