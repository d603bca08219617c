"""The peak bytes of the tensors PyTorch operations allocate, on any device (a test helper).

What ``torch.cuda.max_memory_allocated`` reports on a GPU, measured on the CPU too: every
operation's outputs are counted from when they are made until their storage is freed (working
memory inside a kernel, such as a convolution's, is not seen). Tensors made before the block
count once an operation returns a view of them.
"""

from __future__ import annotations

import weakref

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten


class LiveBytes(TorchDispatchMode):
    """``with LiveBytes() as live: ...`` then ``live.peak``: the most bytes alive at once."""

    def __init__(self) -> None:
        super().__init__()
        self.alive: dict[int, int] = {}  # storage address -> bytes
        self.now = 0
        self.peak = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for tensor in tree_flatten(out)[0]:
            if not isinstance(tensor, torch.Tensor):
                continue
            storage = tensor.untyped_storage()
            address = storage.data_ptr()
            if address in self.alive or storage.nbytes() == 0:
                continue
            self.alive[address] = storage.nbytes()
            self.now += storage.nbytes()
            self.peak = max(self.peak, self.now)
            weakref.finalize(storage, self._freed, address)
        return out

    def _freed(self, address: int) -> None:
        self.now -= self.alive.pop(address, 0)
