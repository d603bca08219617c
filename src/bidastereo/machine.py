"""The machine a number came from: CPU model and flags, threads, torch version, GPU.

Every benchmark result and every trained checkpoint names the machine it came from, because
the numbers depend on it: bf16 ran at 2.1x fp32 on an AMD EPYC with AVX-512 BF16 and no AMX and
at 3.6x on an Intel Xeon with AMX. :func:`describe_machine` gathers those facts as plain,
JSON-serialisable data, to be written next to the figures.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

__all__ = ["CPU_FLAGS", "describe_machine", "format_machine"]

#: The CPU flags (``/proc/cpuinfo`` names) that decide how fast reduced precision runs on a CPU.
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")

_CPUINFO = Path("/proc/cpuinfo")


def _cpuinfo_fields(text: str) -> dict[str, str]:
    """The first processor's ``key: value`` lines of a ``/proc/cpuinfo`` text."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the end of the first processor's block
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def _cpu(cpuinfo: Path) -> tuple[str, list[str] | None]:
    """The CPU's model name and which of :data:`CPU_FLAGS` it has (``None``: flags unknown)."""
    try:
        fields = _cpuinfo_fields(cpuinfo.read_text(errors="replace"))
    except OSError:
        fields = {}
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    if "flags" not in fields:
        return name, None
    present = set(fields["flags"].split())
    return name, [flag for flag in CPU_FLAGS if flag in present]


def describe_machine(cpuinfo: Path = _CPUINFO) -> dict[str, object]:
    """Facts about this machine, as JSON-serialisable data.

    Keys: ``cpu`` (model name, from ``/proc/cpuinfo`` where there is one, else :mod:`platform`),
    ``cpu_flags`` (which of :data:`CPU_FLAGS` the CPU has; ``None`` where the system does not
    say), ``logical_cpus``, ``torch_threads`` (``torch.get_num_threads()`` now: call this after
    setting the threads), ``torch``, ``python``, ``platform``, ``cuda`` (the name of each CUDA
    device, empty without CUDA) and ``mps`` (whether Apple's MPS backend is available).
    """
    name, flags = _cpu(cpuinfo)
    cuda = []
    if torch.cuda.is_available():
        cuda = [torch.cuda.get_device_name(index) for index in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    return {
        "cpu": name,
        "cpu_flags": flags,
        "logical_cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cuda": cuda,
        "mps": bool(mps is not None and mps.is_available()),
    }


def format_machine(machine: dict[str, object]) -> str:
    """One line naming the machine of :func:`describe_machine`, to print with the figures."""
    flags = machine["cpu_flags"]
    flag_text = "flags unknown" if flags is None else ", ".join(flags) or "none of " + ", ".join(CPU_FLAGS)
    text = f"{machine['cpu']} ({flag_text}), {machine['torch_threads']} torch threads, torch {machine['torch']}"
    if machine["cuda"]:
        text += ", CUDA: " + ", ".join(machine["cuda"])
    if machine["mps"]:
        text += ", MPS"
    return text
