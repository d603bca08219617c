"""describe_machine: the facts every benchmark result and trained checkpoint records."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from bidastereo.machine import CPU_FLAGS, describe_machine, format_machine

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9B14 96-Core Processor
flags\t\t: fpu sse avx2 avx512f avx512_bf16 avx512vl

processor\t: 1
model name\t: another CPU
flags\t\t: amx_bf16 amx_tile
"""


def test_describes_this_machine_as_json():
    machine = describe_machine()
    assert json.loads(json.dumps(machine)) == machine
    assert machine["torch"] == torch.__version__
    assert machine["torch_threads"] == torch.get_num_threads()
    assert isinstance(machine["cpu"], str) and machine["cpu"]
    assert machine["cpu_flags"] is None or set(machine["cpu_flags"]) <= set(CPU_FLAGS)
    assert isinstance(machine["cuda"], list) and isinstance(machine["mps"], bool)


def test_reads_the_first_processors_model_and_flags(tmp_path: Path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(CPUINFO)
    machine = describe_machine(cpuinfo)
    assert machine["cpu"] == "AMD EPYC 9B14 96-Core Processor"
    assert machine["cpu_flags"] == ["avx2", "avx512f", "avx512_bf16"]  # no AMX: the flags of processor 1 are not read


def test_flags_unknown_without_cpuinfo(tmp_path: Path):
    machine = describe_machine(tmp_path / "missing")
    assert machine["cpu_flags"] is None
    assert machine["cpu"]


def test_threads_are_read_when_called():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert describe_machine()["torch_threads"] == 1
    finally:
        torch.set_num_threads(threads)


def test_format_names_cpu_flags_threads_and_torch(tmp_path: Path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(CPUINFO)
    machine = describe_machine(cpuinfo)
    line = format_machine(machine)
    assert line.startswith("AMD EPYC 9B14 96-Core Processor (avx2, avx512f, avx512_bf16), ")
    assert f"{machine['torch_threads']} torch threads, torch {torch.__version__}" in line
    assert "flags unknown" in format_machine(describe_machine(tmp_path / "missing"))
