"""Where a checkpoint's time goes: seconds per stage, per operator class, and the latency of ``stream``.

Runs ``model.stream`` over the README's quick-start clip (``bidastereo.synthetic.QUICK_START``,
its first ``--frames`` frames, resized to ``--height x --width`` if given) at the checkpoint's
recommended settings unless overridden, and times each stage by wrapping the functions that
implement it, for this run only:

* ``flow``: the flow backend's ``compute`` (DIS runs outside torch);
* ``encoder``: ``BiDAStereoNet.encode``;
* ``scales``: ``build_scales`` (the flow alignment of the right features, pooling);
* ``sampling`` and ``correlation``: the bank's bilinear sampling along the disparity and the
  local correlation (``TripleFrameCorrelation``);
* ``update``: the recurrent update block;
* ``upsampling``: ``convex_upsample``;
* ``other``: the rest of ``stream`` (padding, concatenations, the engine);
* ``decode`` and ``write``: PNG reading and ``.npy`` writing of the same frames, timed apart.

Stages are timed with a wall clock around each call (CUDA is synchronised around them), so
their sum is the run's time; ``--profile`` adds torch's profiler table of operator classes
(self CPU time, its own overhead included). Latency: for each frame, the time from the engine
reading it to its disparity being yielded. Run by hand, on an otherwise idle machine::

    python benchmarks/bench_stages.py --checkpoint bidastereo-compact --precision bf16 --frames 20
    python benchmarks/bench_stages.py --checkpoint old.safetensors --repeat 3 --json stages.json

The first pass is a warm-up (not counted); with ``--repeat N`` the fastest of N passes counts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

STAGES = ("flow", "encoder", "scales", "sampling", "correlation", "update", "upsampling", "other")


class StageClock:
    """Seconds per stage; a call inside a timed call counts only for the innermost stage."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds: dict[str, float] = defaultdict(float)
        self._stack: list[list[float]] = []  # per open call: [start, time of the calls nested in it]

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def wrap(self, stage: str, function: Callable) -> Callable:
        def timed(*args, **kwargs):
            self._sync()
            self._stack.append([time.perf_counter(), 0.0])
            try:
                return function(*args, **kwargs)
            finally:
                self._sync()
                start, nested = self._stack.pop()
                elapsed = time.perf_counter() - start
                self.seconds[stage] += elapsed - nested
                if self._stack:
                    self._stack[-1][1] += elapsed

        return timed


@contextlib.contextmanager
def timed_stages(model, clock: StageClock) -> Iterator[None]:
    """Wrap the functions of each stage for the block (restored after it)."""
    from bidastereo.network import alignment, cascade

    patches = [
        (model.flow, "compute", "flow"),
        (model.network, "encode", "encoder"),
        (model.network, "build_scales", "scales"),
        (alignment, "bilinear_sample", "sampling"),
        (alignment, "local_correlation", "correlation"),
        (model.network.update_block, "forward", "update"),
        (cascade, "convex_upsample", "upsampling"),
    ]
    saved = []
    for owner, name, stage in patches:
        saved.append((owner, name, owner.__dict__.get(name)))
        setattr(owner, name, clock.wrap(stage, getattr(owner, name)))
    try:
        yield
    finally:
        for owner, name, previous in saved:
            if previous is None:
                delattr(owner, name)  # an instance attribute over the class's method
            else:
                setattr(owner, name, previous)


def one_pass(model, left: np.ndarray, right: np.ndarray, settings: dict) -> dict[str, object]:
    """Stream the clip once: stage seconds, total seconds, per-frame latency."""
    clock = StageClock(model.device)
    read_at: dict[int, float] = {}
    latency: list[float] = []

    def pairs() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for index in range(len(left)):
            read_at[index] = time.perf_counter()
            yield left[index], right[index]

    start = time.perf_counter()
    with timed_stages(model, clock):
        for index, _ in model.stream(pairs(), **settings):
            latency.append(time.perf_counter() - read_at[index])
    total = time.perf_counter() - start
    stages = {stage: clock.seconds.get(stage, 0.0) for stage in STAGES[:-1]}
    stages["other"] = total - sum(stages.values())
    return {"seconds": total, "stages": stages, "latency": latency}


def io_seconds(left: np.ndarray, disparity_like: np.ndarray) -> dict[str, float]:
    """Seconds to decode the clip's left and right PNGs and to write its disparities as .npy
    (atomically, as ``bidastereo predict`` does)."""
    from bidastereo.io import read_rgb_image, write_npy_disparity, write_rgb_png

    with tempfile.TemporaryDirectory() as folder:
        paths = [Path(folder) / f"{index:04d}.png" for index in range(len(left))]
        for path, image in zip(paths, left):
            write_rgb_png(path, image)
        start = time.perf_counter()
        for path in paths:
            read_rgb_image(path)
        decode = 2 * (time.perf_counter() - start)  # a left and a right image per frame
        start = time.perf_counter()
        for index in range(len(left)):
            write_npy_disparity(Path(folder) / f"{index:04d}.npy", disparity_like)
        write = time.perf_counter() - start
    return {"decode": decode, "write": write}


def operator_table(model, left: np.ndarray, right: np.ndarray, settings: dict, rows: int) -> list[dict[str, object]]:
    """torch's profiler over one pass: the operator classes with the most self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        for _ in model.stream(left, right, **settings):
            pass
    events = sorted(profiler.key_averages(), key=lambda event: event.self_cpu_time_total, reverse=True)
    total = sum(event.self_cpu_time_total for event in events) or 1
    return [
        {"operator": event.key, "calls": event.count, "self_cpu_s": event.self_cpu_time_total / 1e6,
         "share": event.self_cpu_time_total / total}
        for event in events[:rows]
    ]  # fmt: skip


def clip_frames(frames: int, height: int | None, width: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The quick-start clip's first ``frames`` frames, resized if asked."""
    import cv2

    from bidastereo.training.synthetic import QUICK_START, generate_clip

    clip = generate_clip(0, QUICK_START)
    left, right = clip.left[:frames], clip.right[:frames]
    if height or width:
        size = (width or left.shape[2], height or left.shape[1])
        left = np.stack([cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in left])
        right = np.stack([cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in right])
    return left, right


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="bidastereo-compact", help="a released name or a .safetensors file")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"])
    parser.add_argument("--frames", type=int, default=20, help="frames of the quick-start clip (at most 20)")
    parser.add_argument("--height", type=int, help="resize the frames (default: the clip's 256)")
    parser.add_argument("--width", type=int, help="resize the frames (default: the clip's 320)")
    parser.add_argument("--iters", type=int, help="default: the checkpoint's recommendation")
    parser.add_argument("--window", type=int, help="default: the checkpoint's recommendation")
    parser.add_argument("--overlap", type=int, help="default: the checkpoint's recommendation")
    parser.add_argument("--schedule", choices=["stream", "official"], help="default: the checkpoint's recommendation")
    parser.add_argument("--flow", help="flow backend (default: the checkpoint's)")
    parser.add_argument("--repeat", type=int, default=1, help="timed passes after the warm-up; the fastest counts")
    parser.add_argument("--profile", type=int, default=0, metavar="ROWS", help="also print torch's top ROWS operators")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()

    from bidastereo import StereoVideoModel
    from bidastereo.machine import describe_machine, format_machine

    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel.from_pretrained(args.checkpoint, device=args.device, **({"flow": args.flow} if args.flow else {}))
    settings = {name: getattr(args, name) for name in ("iters", "window", "overlap", "schedule") if getattr(args, name) is not None}
    settings["precision"] = args.precision
    left, right = clip_frames(args.frames, args.height, args.width)
    machine = describe_machine()
    print(format_machine(machine))

    one_pass(model, left, right, settings)  # warm-up: oneDNN kernels, allocations
    passes = [one_pass(model, left, right, settings) for _ in range(max(1, args.repeat))]
    best = min(passes, key=lambda run: run["seconds"])
    io = io_seconds(left, np.zeros(left.shape[1:3], np.float32))
    frames = len(left)

    print(f"{frames} frames of {left.shape[1]}x{left.shape[2]} (HxW), {args.checkpoint}, {args.precision}, "
          f"{model.flow.name} flow, settings {settings}, {torch.get_num_threads()} threads, device {model.device}")
    print(f"{'stage':<12} {'seconds':>8} {'share':>7} {'ms/frame':>9}")
    for stage, seconds in best["stages"].items():
        print(f"{stage:<12} {seconds:>8.2f} {seconds / best['seconds']:>7.1%} {1000 * seconds / frames:>9.1f}")
    print(f"{'total':<12} {best['seconds']:>8.2f} {1:>7.0%} {1000 * best['seconds'] / frames:>9.1f}   "
          f"({frames / best['seconds']:.2f} frames/s)")
    for stage, seconds in io.items():
        print(f"{stage:<12} {seconds:>8.2f}  (apart: {1000 * seconds / frames:.1f} ms/frame)")
    latency = best["latency"]
    print(f"latency: median {statistics.median(latency):.2f} s, max {max(latency):.2f} s "
          f"(from a frame being read to its disparity)")
    operators = operator_table(model, left, right, settings, args.profile) if args.profile else []
    for row in operators:
        print(f"  {row['operator']:<40} {row['calls']:>7} calls {row['self_cpu_s']:>8.2f} s {row['share']:>7.1%}")
    if args.json:
        result = {"arguments": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                  "machine": machine, "frames": frames, "settings": settings, "best": best,
                  "passes_seconds": [run["seconds"] for run in passes], "io": io, "operators": operators}  # fmt: skip
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
