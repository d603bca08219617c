"""Frames per second and peak memory of ``stream`` against ``schedule="official"``.

Each configuration runs in its own fresh process (peak resident memory is per process), on a
synthetic stereo video streamed from a generator, with the full-size network and randomly
initialised weights (the cost does not depend on the weights). Ratios are against the official
schedule measured in the same run, so they hold on a noisy machine. ``stream`` runs with the
library's defaults (``carry_state=False`` since 0.2.0) unless ``--carry-state`` is given. Run by
hand::

    python benchmarks/bench_streaming.py --frames 60 --height 128 --width 160 --window 20 --overlap 4

``--json`` writes the rows with the arguments and the machine (``bidastereo.machine``).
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
        options.update(overlap=args.overlap, carry_state=args.carry_state)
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
    if args.carry_state:
        command.append("--carry-state")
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
    parser.add_argument("--carry-state", action="store_true",
                        help="stream with carry_state=True (the default of 0.1.0; off since 0.2.0)")
    parser.add_argument("--json", help="also write the rows here")
    parser.add_argument("--schedule", default="stream", help=argparse.SUPPRESS)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args)))
        return

    import torch

    from bidastereo.machine import describe_machine, format_machine

    if args.threads:
        torch.set_num_threads(args.threads)  # as in the runs, so that the machine's threads are theirs
    machine = describe_machine()
    print(f"{args.frames} frames of {args.height}x{args.width}, window {args.window}, "
          f"overlap {args.overlap}, carry_state {args.carry_state}, iters {args.iters}, device {args.device}")
    print(f"measured on {format_machine(machine)}", flush=True)
    runs: dict[str, list[dict[str, float]]] = {"official": [], "stream": []}
    for _ in range(args.repeat):  # alternate, so that load on the machine hits both alike
        for schedule in runs:
            runs[schedule].append(run_child(args, schedule, args.frames))
    official, stream = (min(runs[s], key=lambda row: row["seconds"]) for s in ("official", "stream"))
    rows = [("official", args.frames, official), ("stream", args.frames, stream)]
    if args.memory_frames:
        rows.append(("stream", args.memory_frames, run_child(args, "stream", args.memory_frames)))
    print(f"{'schedule':<10}{'frames':>8}{'seconds':>10}{'fps':>9}{'peak RSS MiB':>14}{'fps ratio':>11}{'RSS ratio':>11}")
    table = []
    for name, count, row in rows:
        fps_ratio, rss_ratio = row["fps"] / official["fps"], row["peak_rss_mib"] / official["peak_rss_mib"]
        print(f"{name:<10}{count:>8}{row['seconds']:>10.1f}{row['fps']:>9.3f}{row['peak_rss_mib']:>14.0f}"
              f"{fps_ratio:>11.2f}{rss_ratio:>11.2f}")
        table.append({"schedule": name, **row, "fps_ratio": fps_ratio, "rss_ratio": rss_ratio})
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"arguments": {k: v for k, v in vars(args).items() if k not in ("child", "json")},
                       "machine": machine, "rows": table}, file, indent=2)


if __name__ == "__main__":
    main()
