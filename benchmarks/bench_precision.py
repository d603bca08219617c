"""Frames per second and peak memory of ``precision="bf16"`` (or ``"fp16"``) against ``"fp32"``.

Each run is a fresh process (peak resident memory is per process) streaming a synthetic stereo
video from a generator through the full-size network with randomly initialised weights (the
cost does not depend on the weights) and RAFT flows. Repetitions alternate between the
precisions, the fastest counts, and ratios are against fp32 of the same schedule measured in
the same run, so they hold on a noisy machine. Run by hand::

    python benchmarks/bench_precision.py --frames 20 --height 256 --width 320 --iters 20 --window 10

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
    """One run in this process: throughput, this process's peak RSS (and CUDA peak, on a GPU)."""
    import torch

    from bidastereo import StereoVideoModel
    from bidastereo.network import RAFT, BiDAStereoNet

    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel(BiDAStereoNet(), RAFT(), device=args.device)
    options = dict(iters=args.iters, window=args.window, schedule=args.schedule, precision=args.precision)
    if args.schedule == "stream":
        options.update(overlap=args.overlap)
    start = time.perf_counter()
    count = sum(1 for _ in model.stream(panning_frames(args.frames, args.height, args.width, 1),
                                        panning_frames(args.frames, args.height, args.width, 2), **options))
    elapsed = time.perf_counter() - start
    row = {"frames": count, "seconds": elapsed, "fps": count / elapsed,
           "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if model.device.type == "cuda":
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return row


def machine(threads: int) -> dict[str, object]:
    """The machine the rows come from, with the torch threads the runs used (bidastereo.machine)."""
    import torch

    from bidastereo.machine import describe_machine

    if threads:
        torch.set_num_threads(threads)
    return describe_machine()


def run_child(args: argparse.Namespace, schedule: str, precision: str) -> dict[str, float]:
    command = [sys.executable, __file__, "--child", "--schedule", schedule, "--precision", precision]
    for name in ("frames", "height", "width", "window", "overlap", "iters", "threads", "device"):
        command += [f"--{name}", str(getattr(args, name))]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--overlap", type=int, default=2)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--schedules", nargs="+", default=["stream"], choices=["stream", "official"])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16", "fp16"],
                        help="the first is the baseline of the ratios")
    parser.add_argument("--repeat", type=int, default=2, help="runs per configuration, alternating; the fastest counts")
    parser.add_argument("--json", help="also write the rows here")
    parser.add_argument("--schedule", default="stream", help=argparse.SUPPRESS)
    parser.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args)))
        return

    from bidastereo.machine import format_machine

    facts = machine(args.threads)
    print(f"{args.frames} frames of {args.height}x{args.width}, window {args.window}, overlap {args.overlap} "
          f"(stream), iters {args.iters}, RAFT flow, full-size network, device {args.device}", flush=True)
    print(f"measured on {format_machine(facts)}", flush=True)
    configurations = [(s, p) for s in args.schedules for p in args.precisions]
    runs: dict[tuple[str, str], list[dict[str, float]]] = {c: [] for c in configurations}
    for repetition in range(args.repeat):  # alternate, so that load on the machine hits all alike
        for schedule, precision in configurations:
            row = run_child(args, schedule, precision)
            runs[schedule, precision].append(row)
            print(f"  run {repetition + 1}: {schedule} {precision} {row['seconds']:.1f} s", flush=True)
    best = {c: min(rows, key=lambda row: row["seconds"]) for c, rows in runs.items()}
    memory = "peak_cuda_mib" if "peak_cuda_mib" in next(iter(best.values())) else "peak_rss_mib"
    print(f"{'schedule':<10}{'precision':<11}{'seconds':>9}{'fps':>9}{memory:>15}{'fps ratio':>11}{'memory ratio':>14}")
    table = []
    for schedule, precision in configurations:
        row, base = best[schedule, precision], best[schedule, args.precisions[0]]
        fps_ratio, memory_ratio = row["fps"] / base["fps"], row[memory] / base[memory]
        print(f"{schedule:<10}{precision:<11}{row['seconds']:>9.1f}{row['fps']:>9.3f}{row[memory]:>15.0f}"
              f"{fps_ratio:>11.2f}{memory_ratio:>14.2f}")
        table.append({"schedule": schedule, "precision": precision, **row,
                      "fps_ratio": fps_ratio, "memory_ratio": memory_ratio})
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"arguments": {k: v for k, v in vars(args).items() if k not in ("child", "json")},
                       "machine": facts, "rows": table}, file, indent=2)


if __name__ == "__main__":
    main()
