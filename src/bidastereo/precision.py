"""Arithmetic precision of inference and training: ``"fp32"``, ``"bf16"`` or ``"fp16"`` (docs/precision.md).

``"fp32"`` is the exact function the golden tests pin. The reduced types run the convolutions
and the correlation products under autocast; what the network adds up across iterations
(disparity, RAFT's coordinates), every sampling coordinate and grid, and the convex-upsampling
softmax stay float32, because a pixel coordinate of 300 held in bfloat16 is good only to 2 px.

On CUDA, :func:`arithmetic` also sets the math libraries' own shortcuts for the duration of a
computation: no TF32 in fp32 (cuDNN uses it for convolutions by default), and float32
reductions in cuBLAS's fp16/bf16 matrix products (docs/gpu.md).

On a CPU without bf16 arithmetic (no AVX-512 BF16, no AMX) bf16 cannot beat fp32: oneDNN
emulates bf16 convolutions slowly, and the same bf16 function through float32 kernels
(:mod:`bidastereo.network.convolution`, where :func:`emulates_bf16` is true) does fp32's work plus
the rounding. So inference asked for bf16 there runs fp32 and says so once
(:func:`resolve_precision`), unless ``BIDASTEREO_CPU_BF16`` asks for bf16's function anyway.
``"auto"`` picks bf16 where the device has bf16 arithmetic, else fp32.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Iterator
from contextlib import AbstractContextManager, ExitStack, contextmanager, nullcontext

import torch

from .errors import InputError

PRECISIONS = ("fp32", "bf16", "fp16")
#: What inference accepts: a precision, or ``"auto"`` (:func:`resolve_precision`).
INFERENCE_PRECISIONS = (*PRECISIONS, "auto")

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}

#: Environment variable choosing how bf16 runs on a CPU: ``auto`` (the default: inference runs
#: fp32 instead where the CPU has no bf16 arithmetic, and training's bf16 convolutions take float32
#: kernels there), ``native`` (bf16, oneDNN's bf16 kernels always) or ``float32`` (bf16's function,
#: float32 kernels always).
CPU_BF16_ENV = "BIDASTEREO_CPU_BF16"
CPU_BF16_MODES = ("auto", "native", "float32")

#: The first CUDA compute capability with bf16 arithmetic (Ampere); older GPUs only emulate it.
BF16_CAPABILITY = (8, 0)


def check_precision(precision: str, device: torch.device) -> torch.dtype:
    """The dtype of ``precision``; one clear error if it is unknown or ``device`` cannot run it.

    bf16 runs on CPUs and on CUDA GPUs of compute capability 8.0 or more (the GPU ``device``
    names, not the current one; older GPUs only emulate bf16); fp16 on CUDA and MPS.
    """
    if precision not in _DTYPES:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "fp16" and device.type not in ("cuda", "mps"):
        raise InputError(f"precision 'fp16' needs a CUDA or MPS device (got {device.type}); use 'bf16' or 'fp32'")
    if precision == "bf16" and device.type == "cuda":
        capability = torch.cuda.get_device_capability(device)
        if tuple(capability) < BF16_CAPABILITY:
            raise InputError(
                f"precision 'bf16' needs a GPU of compute capability 8.0 or more (Ampere and later); {device} has "
                f"{capability[0]}.{capability[1]} and would only emulate it; use 'fp16' or 'fp32'"
            )
    if precision == "bf16" and device.type == "mps":
        raise InputError("precision 'bf16' is not supported on MPS; use 'fp16' or 'fp32'")
    return _DTYPES[precision]


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision inference runs at when asked for ``precision`` on ``device``.

    ``"auto"``: ``"bf16"`` on a CPU with bf16 arithmetic and on a CUDA GPU of compute capability
    8.0 or more, else ``"fp32"`` (fp16 is never chosen: its range can overflow). ``"bf16"`` on a
    CPU without bf16 arithmetic: ``"fp32"``, with a warning the first time, since bf16 is slower
    there (docs/precision.md); ``BIDASTEREO_CPU_BF16=native`` or ``float32`` keeps bf16. Any other
    value is returned as it is (:func:`check_precision` judges it).
    """
    if precision == "auto":
        if device.type == "cpu":
            return "bf16" if cpu_has_bf16_arithmetic() else "fp32"
        if device.type == "cuda":
            return "bf16" if tuple(torch.cuda.get_device_capability(device)) >= BF16_CAPABILITY else "fp32"
        return "fp32"
    if precision == "bf16" and device.type == "cpu" and _cpu_bf16_mode() == "auto" and not cpu_has_bf16_arithmetic():
        _warn_bf16_runs_fp32()
        return "fp32"
    return precision


@functools.cache
def _warn_bf16_runs_fp32() -> None:
    warnings.warn(
        "precision 'bf16' runs as 'fp32' on this CPU: it has no bf16 arithmetic (AVX-512 BF16 or AMX), "
        f"where bf16 is slower than fp32 (docs/precision.md); set {CPU_BF16_ENV}=float32 to compute bf16's "
        "function anyway",
        RuntimeWarning,
        stacklevel=4,
    )


def _cpu_bf16_mode() -> str:
    mode = os.environ.get(CPU_BF16_ENV, "auto")
    if mode not in CPU_BF16_MODES:
        raise InputError(f"{CPU_BF16_ENV} must be one of {', '.join(CPU_BF16_MODES)}, got {mode!r}")
    return mode


def autocast(precision: str, device: torch.device) -> AbstractContextManager[object]:
    """The autocast context of ``precision`` on ``device`` (nothing for fp32), checked first."""
    dtype = check_precision(precision, device)
    if dtype == torch.float32:
        return nullcontext()
    return torch.autocast(device.type, dtype=dtype)


@contextmanager
def arithmetic(precision: str, device: torch.device, *, allow_tf32: bool = False) -> Iterator[None]:
    """:func:`autocast`, plus on CUDA the math flags that make ``precision`` what it says.

    fp32: TF32 off for cuDNN convolutions and cuBLAS matrix products, unless ``allow_tf32``
    (then PyTorch's settings stay as they are). fp16 and bf16: cuBLAS's reduced-precision
    reductions off, so products add up in float32. The global flags are restored on exit.
    """
    with ExitStack() as stack:
        if device.type == "cuda":
            dtype = check_precision(precision, device)
            if dtype == torch.float32 and not allow_tf32:
                stack.enter_context(_tf32_off())
            elif dtype == torch.float16:
                stack.enter_context(_flag(torch.backends.cuda.matmul, "allow_fp16_reduced_precision_reduction", False))
            elif dtype == torch.bfloat16:
                stack.enter_context(_flag(torch.backends.cuda.matmul, "allow_bf16_reduced_precision_reduction", False))
        stack.enter_context(autocast(precision, device))
        yield


@contextmanager
def _tf32_off() -> Iterator[None]:
    """TF32 off for cuDNN convolutions and cuBLAS matrix products: per operator through
    ``fp32_precision`` where PyTorch has it (2.9 and later, where reading a legacy flag after
    the new API was used raises), else through the legacy ``allow_tf32`` flags."""
    convolutions = getattr(torch.backends.cudnn, "conv", None)
    if convolutions is not None and hasattr(torch.backends.cuda.matmul, "fp32_precision"):
        with _flag(convolutions, "fp32_precision", "ieee"), _flag(torch.backends.cuda.matmul, "fp32_precision", "ieee"):
            yield
    else:
        with _flag(torch.backends.cudnn, "allow_tf32", False), _flag(torch.backends.cuda.matmul, "allow_tf32", False):
            yield


@contextmanager
def _flag(owner: object, name: str, value: object) -> Iterator[None]:
    """``owner.name = value`` inside the block, its previous value restored after."""
    previous = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, previous)


@functools.cache
def cpu_has_bf16_arithmetic() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AVX-512 BF16 or AMX), as PyTorch detects it."""
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def emulates_bf16(x: torch.Tensor) -> bool:
    """True when a convolution of ``x`` runs under CPU bf16 autocast and should use float32 kernels.

    That is, by default, on a CPU without bf16 arithmetic, where oneDNN's emulated bf16
    convolutions are about 2.7x slower than its float32 ones; ``BIDASTEREO_CPU_BF16`` overrides it.
    """
    if x.device.type != "cpu" or not torch.is_autocast_enabled("cpu") or torch.get_autocast_dtype("cpu") != torch.bfloat16:
        return False
    mode = _cpu_bf16_mode()
    return mode == "float32" or (mode == "auto" and not cpu_has_bf16_arithmetic())
