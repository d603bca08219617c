"""Memory: the estimates against the tensors really allocated (on the CPU), docs/gpu.md's table,
the free memory of each device, and caches that hold only what they need."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from live_bytes import LiveBytes
from model_helpers import random_clip, tiny_config, tiny_model

from bidastereo.config import BiDAStereoConfig
from bidastereo.flow import RAFTFlow
from bidastereo.memory import available_memory, raft_batch_bytes, raft_pairs_that_fit, stereo_window_bytes
from bidastereo.network import RAFT

GPU_DOC = Path(__file__).resolve().parents[1] / "docs" / "gpu.md"
RESOLUTIONS = [("540p", 544, 960), ("720p", 736, 1280), ("1080p", 1088, 1920), ("1440p", 1440, 2560), ("2160p (4K)", 2176, 3840)]


def gib(count: int) -> str:
    value = count / 2**30
    return f"{value:.1f}" if value >= 1 else f"{value:.2f}"


def memory_table() -> list[str]:
    """The rows of docs/gpu.md's table, from the functions."""
    rows = []
    for name, height, width in RESOLUTIONS:
        cells = [
            f"{name}: {height}x{width}",
            gib(raft_batch_bytes(height, width, 1)),
            gib(raft_batch_bytes(height, width, 4)),
            gib(raft_batch_bytes(height // 2, width // 2, 1)),
            *(gib(stereo_window_bytes(height, width, frames, precision)) for frames in (10, 20) for precision in ("fp32", "bf16")),
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def test_the_documented_table_is_what_the_functions_give():
    text = GPU_DOC.read_text()
    missing = [row for row in memory_table() if row not in text]
    assert not missing, "docs/gpu.md's memory table is out of date; its rows are:\n" + "\n".join(memory_table())


def test_a_raft_batch_needs_what_the_estimate_says():
    """Measured on the CPU, every tensor counted: 0.999 of the estimate (tiny RAFT, 256x320, 2 pairs)."""
    torch.manual_seed(0)
    raft = RAFT(tiny_config().raft).eval()
    frames = torch.rand(3, 3, 256, 320) * 255
    with LiveBytes() as live:
        RAFTFlow(raft, pairs_per_batch=2, max_memory=2**62).compute(frames, [0, 1])
    estimate = raft_batch_bytes(256, 320, 2, raft.config)
    assert 0.9 < live.peak / estimate < 1.15, (live.peak, estimate)


_STEREO_WINDOW_PEAK = """
import sys, torch
sys.path.insert(0, {tests!r})
from live_bytes import LiveBytes
from bidastereo.config import BiDAStereoConfig
from bidastereo.network import BiDAStereoNet
from bidastereo.precision import autocast
torch.manual_seed(0)
network = BiDAStereoNet(BiDAStereoConfig.compact()).eval()
frames, height, width = 5, 128, 160
with torch.inference_mode(), autocast({precision!r}, torch.device("cpu")):
    features = network.encode(torch.rand(2 * frames, 3, height, width) * 255)
    flows = torch.randn(frames - 1, 2, height // 4, width // 4)
    with LiveBytes() as live:
        network.refine(features[:frames], features[frames:], flows, flows, frames, 2)
print(live.peak)
"""


@pytest.mark.parametrize("precision, route, bounds", [
    ("fp32", "native", (0.9, 1.2)), ("bf16", "native", (0.9, 1.2)), ("bf16", "float32", (1.2, 1.7)),
])
def test_a_stereo_window_needs_what_the_estimate_says(precision, route, bounds):
    """Measured on the CPU, every tensor counted (not a convolution's working memory): 1.00 of the
    estimate in fp32 and 1.07 in bf16 (the compact network, 128x160, 5 frames); 0.99 and 1.06 with
    the full network at 128x160 and 4 frames. In a fresh process without the run-time type
    checker, whose wrappers keep tensors alive longer (1.32 in bf16 with it). bf16's float32 route
    (a CPU without bf16 arithmetic) also holds each convolution's float32 operands: 1.44 of the
    estimate (Intel Xeon Skylake, torch 2.13.0), as stereo_window_bytes says."""
    environment = {key: value for key, value in os.environ.items() if key != "BIDASTEREO_TYPECHECK"}
    environment["BIDASTEREO_CPU_BF16"] = route
    script = _STEREO_WINDOW_PEAK.format(tests=str(Path(__file__).parent), precision=precision)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environment, timeout=600)
    assert result.returncode == 0, result.stderr
    peak = int(result.stdout.split()[-1])
    estimate = stereo_window_bytes(128, 160, 5, precision, BiDAStereoConfig.compact())
    assert bounds[0] < peak / estimate < bounds[1], (peak, estimate)


def test_the_estimates_grow_as_the_shapes_say():
    one = raft_batch_bytes(1088, 1920, 1)
    assert raft_batch_bytes(1088, 1920, 4) == 4 * one
    assert 8 * (136 * 240) ** 2 < one < 1.04 * 8 * (136 * 240) ** 2  # the volume and its transposed copy dominate
    assert stereo_window_bytes(736, 1280, 20) == pytest.approx(2 * stereo_window_bytes(736, 1280, 10), rel=1e-6)
    assert stereo_window_bytes(736, 1280, 10, "bf16") < stereo_window_bytes(736, 1280, 10, "fp32")


def test_pairs_per_batch_is_what_the_budget_holds():
    pair = raft_batch_bytes(736, 1280, 1)
    assert raft_pairs_that_fit(736, 1280, None) == 4
    assert raft_pairs_that_fit(736, 1280, int(2.5 * pair)) == 2
    assert raft_pairs_that_fit(736, 1280, 100 * pair, most=6) == 6
    assert raft_pairs_that_fit(736, 1280, pair // 2) == 1  # one pair is tried even where it may not fit


def test_free_memory_of_a_gpu_counts_what_the_caching_allocator_holds_unused(monkeypatch: pytest.MonkeyPatch):
    asked = []
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device: (asked.append(device) or (5 * 2**30, 80 * 2**30)))
    monkeypatch.setattr(torch.cuda, "memory_reserved", lambda device: 3 * 2**30)
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda device: 2 * 2**30)
    assert available_memory(torch.device("cuda:1")) == 6 * 2**30
    assert asked == [torch.device("cuda:1")]


def test_free_memory_of_the_cpu_is_what_linux_says():
    free = available_memory(torch.device("cpu"))
    if not Path("/proc/meminfo").is_file():
        assert free is None
        return
    line = next(line for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemAvailable:"))
    assert abs(free - int(line.split()[1]) * 1024) < 2**30  # the same figure, read a moment apart


def test_the_streaming_caches_hold_only_the_frames_they_keep():
    """Features, flows and motion states kept for the next window are copied out of the batches
    they were computed in, which would otherwise stay alive with them."""
    from bidastereo.ops import Padding
    from bidastereo.inference.schedule import make_schedule
    from bidastereo.inference.streaming import WindowOptions, WindowRunner

    model = tiny_model()
    left, right = random_clip(frames=6, height=64, width=64)
    runner = WindowRunner(
        model.network, model.flow, torch.device("cpu"), Padding.for_size(64, 64),
        WindowOptions(2, share_between_windows=True, carry_state=True),
    )  # fmt: skip
    for index in range(6):
        runner.add_frame(index, left[index].float(), right[index].float())
    schedule = make_schedule("stream", 4, 2)
    first, second = schedule.window(0, 6), schedule.window(1, 6)
    runner.run(first)
    runner.forget_before(second.start)
    kept = [*runner.features.values(), *runner.flows.values(), *((state,) for state in runner.states.values())]
    assert kept
    for tensors in kept:
        for tensor in tensors:
            assert tensor.untyped_storage().nbytes() == tensor.numel() * tensor.element_size()
