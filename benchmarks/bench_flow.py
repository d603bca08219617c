"""Flow time per frame pair: the RAFT backend against OpenCV DIS, measured in the same run.

Every backend computes the forward and backward flow of every consecutive pair of a synthetic
panning video (RAFT with randomly initialised weights: its cost does not depend on them):
RAFT in fp32 and bf16, each at full and at half resolution (``RAFTFlow(scale=0.5)``), and DIS.
Repetitions alternate between backends and the fastest counts. Run by hand::

    python benchmarks/bench_flow.py --frames 9 --height 360 --width 640

``--json`` writes the rows with the arguments and the machine (``bidastereo.machine``).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from bidastereo.flow import DISFlow, RAFTFlow
from bidastereo.machine import describe_machine, format_machine
from bidastereo.network import RAFT
from bidastereo.ops import Padding
from bidastereo.precision import autocast


def video(count: int, height: int, width: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(0)
    base = torch.rand(3, height, width + 2 * count, generator=generator) * 255
    frames = torch.stack([base[:, :, 2 * t : 2 * t + width] for t in range(count)])
    return Padding.for_size(height, width, 32, 128).pad(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=9)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    frames = video(args.frames, args.height, args.width)
    pairs = list(range(args.frames - 1))
    raft = RAFT().eval()
    backends = {  # name -> (backend, precision)
        "raft": (RAFTFlow(raft), "fp32"),
        "raft bf16": (RAFTFlow(raft), "bf16"),
        "raft 0.5": (RAFTFlow(raft, scale=0.5), "fp32"),
        "raft 0.5 bf16": (RAFTFlow(raft, scale=0.5), "bf16"),
        "dis": (DISFlow(), "fp32"),
    }
    best = {name: float("inf") for name in backends}
    for _ in range(args.repeat):
        for name, (backend, precision) in backends.items():
            backend.reset()
            start = time.perf_counter()
            with autocast(precision, torch.device("cpu")):
                backend.compute(frames, pairs)
            best[name] = min(best[name], time.perf_counter() - start)
    machine = describe_machine()
    print(f"{len(pairs)} pairs of {args.height}x{args.width} (padded {tuple(frames.shape[-2:])}), "
          f"{torch.get_num_threads()} threads, best of {args.repeat}")
    print(f"measured on {format_machine(machine)}")
    print(f"{'backend':<15}{'ms per pair':>12}{'ratio to raft':>15}")
    rows = []
    for name, seconds in best.items():
        print(f"{name:<15}{1000 * seconds / len(pairs):>12.1f}{seconds / best['raft']:>15.3f}")
        rows.append({"backend": name, "ms_per_pair": 1000 * seconds / len(pairs),
                     "ratio_to_raft": seconds / best["raft"]})
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"arguments": {k: v for k, v in vars(args).items() if k != "json"},
                       "padded": list(frames.shape[-2:]), "machine": machine, "rows": rows}, file, indent=2)


if __name__ == "__main__":
    main()
