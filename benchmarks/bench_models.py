"""Checkpoints side by side: GFLOP per frame, frames/s, peak memory and per-frame latency.

For each checkpoint, size and precision, a fresh process loads the model, counts the
arithmetic of one ``predict`` with ``torch.utils.flop_counter.FlopCounterMode`` (its total over
the frames: the FLOPs of the convolutions and matrix products; sampling and element-wise work
are not counted), then times ``predict`` (after a warm-up, the fastest of ``--repeat`` passes),
and ``stream``'s latency (for each frame, from the engine reading it to its disparity being
yielded: median and 95th percentile). Peak memory is the process's maximum resident set.
Runs take turns (checkpoint after checkpoint, then the next repeat), so the ratios hold on a
noisy machine; ratios are frames/s against the first checkpoint's fp32 run of the same size.

On a CPU without bf16 arithmetic, bf16 runs as fp32 (the table says ``bf16 (ran fp32)``);
``BIDASTEREO_CPU_BF16=float32`` times bf16's function through float32 kernels instead.
Every checkpoint runs at its recommended settings (``predict``'s defaults); the frames are the
README's quick-start clip (``generate_clip(0, bidastereo.synthetic.QUICK_START)``) at 256x320
and the same scene rendered at each other ``--sizes`` entry. Run by hand, on an otherwise idle
machine::

    git show 7a67d25:src/bidastereo/pretrained/bidastereo-compact.safetensors > runs/compact-0.2.0.safetensors
    python benchmarks/bench_models.py --checkpoints runs/compact-0.2.0.safetensors,bidastereo-compact,bidastereo-fast \\
        --sizes 256x320,360x640 --precisions fp32,bf16 --frames 10 --json benchmarks/results/models.json
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def worker(job: dict) -> dict:
    """One (checkpoint, size, precision) in this process: FLOPs, frames/s, latency, peak memory."""
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(job["threads"])
    from bidastereo import StereoVideoModel

    left, right = np.load(job["left"]), np.load(job["right"])
    model = StereoVideoModel.from_pretrained(job["checkpoint"])
    precision = job["precision"]
    warm_up = min(len(left), 3)
    model.predict(left[:warm_up], right[:warm_up], precision=precision)
    with FlopCounterMode(display=False) as counter:
        result = model.predict(left, right, precision=precision)
    gflop = counter.get_total_flops() / len(left) / 1e9
    seconds = []
    for _ in range(job["passes"]):
        start = time.perf_counter()
        model.predict(left, right, precision=precision)
        seconds.append(time.perf_counter() - start)
    read_at: dict[int, float] = {}

    def frames():
        for index, pair in enumerate(zip(left, right)):
            read_at[index] = time.perf_counter()
            yield pair

    latencies = [time.perf_counter() - read_at[index] for index, _ in model.stream(frames(), precision=precision)]
    latencies.sort()
    return {
        "gflop_per_frame": gflop,
        "fps": len(left) / min(seconds),
        "latency_median_s": statistics.median(latencies),
        "latency_p95_s": latencies[min(len(latencies) - 1, round(0.95 * (len(latencies) - 1)))],
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "settings": {k: v for k, v in result.settings.items() if k != "flow"},
    }


def run_worker(job: dict) -> dict:
    done = subprocess.run([sys.executable, __file__, "--worker", json.dumps(job)], capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"run {job['checkpoint']} {job['size']} {job['precision']} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def write_frames(height: int, width: int, frames: int, folder: Path) -> tuple[str, str]:
    """The quick-start scene at ``height x width`` (its first ``frames`` frames), as uint8 ``.npy``."""
    import numpy as np

    from bidastereo.training.synthetic import QUICK_START, generate_clip

    clip = generate_clip(0, replace(QUICK_START, height=height, width=width, frames=frames))
    paths = []
    for name, views in (("left", clip.left), ("right", clip.right)):
        paths.append(str(folder / f"{name}-{height}x{width}.npy"))
        np.save(paths[-1], np.asarray(views))
    return paths[0], paths[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--checkpoints", default="bidastereo-compact,bidastereo-fast", help="comma-separated names or paths")
    parser.add_argument("--sizes", default="256x320,360x640")
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1, help="rounds of fresh processes; the fastest counts")
    parser.add_argument("--passes", type=int, default=1, help="timed predict passes in each process")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return

    import torch

    torch.set_num_threads(args.threads)
    from bidastereo.machine import describe_machine

    checkpoints = args.checkpoints.split(",")
    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    precisions = args.precisions.split(",")
    rows: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory() as folder:
        frames = {size: write_frames(*size, args.frames, Path(folder)) for size in sizes}
        for _ in range(args.repeat):
            for size in sizes:
                for precision in precisions:
                    for checkpoint in checkpoints:
                        left, right = frames[size]
                        job = {"checkpoint": checkpoint, "size": f"{size[0]}x{size[1]}", "precision": precision,
                               "left": left, "right": right, "threads": args.threads, "passes": args.passes}
                        result = run_worker(job)
                        key = (checkpoint, size, precision)
                        if key not in rows or result["fps"] > rows[key]["fps"]:
                            rows[key] = {**job, **result}
    machine = describe_machine()
    print(f"machine: {machine['cpu']}, {machine['logical_cpus']} logical CPUs, {args.threads} torch threads, "
          f"torch {machine['torch']}; flags {machine['cpu_flags']}")
    print("| checkpoint | size | precision | GFLOP/frame | frames/s | x first fp32 | latency median / p95 (s) | peak RSS (MiB) |")
    print("|---|---|---|---|---|---|---|---|")
    for (checkpoint, size, precision), row in rows.items():
        baseline = rows.get((checkpoints[0], size, "fp32"))
        ratio = row["fps"] / baseline["fps"] if baseline else float("nan")
        ran = row["settings"]["precision"]
        shown = precision if ran == precision else f"{precision} (ran {ran})"
        print(f"| {checkpoint} | {size[0]}x{size[1]} | {shown} | {row['gflop_per_frame']:.1f} | {row['fps']:.2f} | "
              f"{ratio:.2f}x | {row['latency_median_s']:.2f} / {row['latency_p95_s']:.2f} | {row['peak_rss_mib']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "arguments": vars(args) | {"json": str(args.json)},
                                         "rows": list(rows.values())}, indent=2) + "\n")


if __name__ == "__main__":
    main()
