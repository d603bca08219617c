"""Frames per second and peak memory of ``stream`` against ``schedule="official"``.

Each configuration runs in its own fresh process (peak resident memory is per process), on a
synthetic stereo video streamed from a generator, with the full-size network and randomly
initialised weights (the cost does not depend on the weights). Ratios are against the official
schedule measured in the same run, so they hold on a noisy machine. Run by hand::

    python benchmarks/bench_streaming.py --frames 60 --height 128 --width 160 --window 20 --overlap 4
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from synthetic_video import panning_frames


def measure(args: argparse.Namespace) -> dict[str, float]:
    """One run in this process: the engine's throughput and this process's peak RSS."""
    import torch

    from bidastereo import StereoVideoModel
    from bidastereo.network import RAFT, BiDAStereoNet

    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel(BiDAStereoNet(), RAFT(), device=args.device)
    options = dict(iters=args.iters, window=args.window, schedule=args.schedule)
    if args.schedule == "stream":
        options.update(overlap=args.overlap, carry_state=True)
    start = time.perf_counter()
    count = sum(1 for _ in model.stream(panning_frames(args.frames, args.height, args.width, 1),
                                        panning_frames(args.frames, args.height, args.width, 2), **options))
    elapsed = time.perf_counter() - start
    return {"frames": count, "seconds": elapsed, "fps": count / elapsed,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_child(args: argparse.Namespace, schedule: str, frames_count: int) -> dict[str, float]:
    command = [sys.executable, __file__, "--child", "--schedule", schedule, "--frames", str(frames_count)]
    for name in ("height", "width", "window", "overlap", "iters", "threads", "device"):
        command += [f"--{name}", str(getattr(args, name))]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--window", type=int, default=20)
    parser.add_argument("--overlap", type=int, default=4)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=2, help="runs per schedule, alternating; the fastest counts")
    parser.add_argument("--memory-frames", type=int, default=0,
                        help="also run stream on this many frames to show memory stays flat")
    parser.add_argument("--schedule", default="stream", help=argparse.SUPPRESS)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args)))
        return

    print(f"{args.frames} frames of {args.height}x{args.width}, window {args.window}, "
          f"overlap {args.overlap}, iters {args.iters}, device {args.device}")
    runs: dict[str, list[dict[str, float]]] = {"official": [], "stream": []}
    for _ in range(args.repeat):  # alternate, so that load on the machine hits both alike
        for schedule in runs:
            runs[schedule].append(run_child(args, schedule, args.frames))
    official, stream = (min(runs[s], key=lambda row: row["seconds"]) for s in ("official", "stream"))
    rows = [("official", args.frames, official), ("stream", args.frames, stream)]
    if args.memory_frames:
        rows.append(("stream", args.memory_frames, run_child(args, "stream", args.memory_frames)))
    print(f"{'schedule':<10}{'frames':>8}{'seconds':>10}{'fps':>9}{'peak RSS MiB':>14}{'fps ratio':>11}{'RSS ratio':>11}")
    for name, count, row in rows:
        print(f"{name:<10}{count:>8}{row['seconds']:>10.1f}{row['fps']:>9.3f}{row['peak_rss_mib']:>14.0f}"
              f"{row['fps'] / official['fps']:>11.2f}{row['peak_rss_mib'] / official['peak_rss_mib']:>11.2f}")


if __name__ == "__main__":
    main()
