"""Arithmetic precision of inference and training: ``"fp32"``, ``"bf16"`` or ``"fp16"`` (docs/precision.md).

``"fp32"`` is the exact function the golden tests pin. The reduced types run the convolutions
and the correlation products under autocast; what the network adds up across iterations
(disparity, RAFT's coordinates), every sampling coordinate and grid, and the convex-upsampling
softmax stay float32, because a pixel coordinate of 300 held in bfloat16 is good only to 2 px.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch

from .errors import InputError

PRECISIONS = ("fp32", "bf16", "fp16")

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def check_precision(precision: str, device: torch.device) -> torch.dtype:
    """The dtype of ``precision``; one clear error if it is unknown or ``device`` cannot run it.

    bf16 runs on CPUs and on GPUs that support it, fp16 on CUDA and MPS.
    """
    if precision not in _DTYPES:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "fp16" and device.type not in ("cuda", "mps"):
        raise InputError(f"precision 'fp16' needs a CUDA or MPS device (got {device.type}); use 'bf16' or 'fp32'")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise InputError("precision 'bf16' is not supported by this GPU; use 'fp16' or 'fp32'")
    if precision == "bf16" and device.type == "mps":
        raise InputError("precision 'bf16' is not supported on MPS; use 'fp16' or 'fp32'")
    return _DTYPES[precision]


def autocast(precision: str, device: torch.device) -> AbstractContextManager[object]:
    """The autocast context of ``precision`` on ``device`` (nothing for fp32), checked first."""
    dtype = check_precision(precision, device)
    if dtype == torch.float32:
        return nullcontext()
    return torch.autocast(device.type, dtype=dtype)
