"""PyTorch's float32 CPU ``conv3d`` against the same sums as 2D convolutions, per kernel shape.

``bidastereo.network.convolution.faster_as_2d`` picks, for each 3D kernel of the networks, the
formulation that measured faster here: ``F.conv3d`` or ``conv3d_as_2d``. This script times both
for the kernels and widths of the released network, ``BiDAStereoConfig.compact()`` and
``BiDAStereoConfig.fast()`` at their working resolution for a 256x320 frame (a 10-frame window;
1/4 resolution for the first two, 1/8 for the fast one), the fastest of ``--repeat`` calls each,
and prints the ratio and what ``faster_as_2d`` chooses. Run by hand on an otherwise idle machine::

    python benchmarks/bench_conv3d.py --threads 2 --json benchmarks/results/conv3d.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from bidastereo.machine import describe_machine
from bidastereo.network.convolution import conv3d_as_2d, faster_as_2d

#: (network, layer, input channels, output channels, kernel, frames, height, width)
CASES = [
    ("released", "gru wide 1x1x15", 384, 128, (1, 1, 15), 10, 64, 80),
    ("released", "gru 1x1x5", 384, 128, (1, 1, 5), 10, 64, 80),
    ("released", "gru vertical 1x5x1", 384, 128, (1, 5, 1), 10, 64, 80),
    ("released", "gru temporal 5x1x1", 384, 128, (5, 1, 1), 10, 64, 80),
    ("released", "head 3x3x3", 128, 256, (3, 3, 3), 10, 64, 80),
    ("compact", "gru wide 1x1x15", 192, 64, (1, 1, 15), 10, 64, 80),
    ("compact", "gru 1x1x5", 192, 64, (1, 1, 5), 10, 64, 80),
    ("compact", "gru narrow 1x1x5", 64, 64, (1, 1, 5), 10, 64, 80),
    ("compact", "gru vertical 1x5x1", 192, 64, (1, 5, 1), 10, 64, 80),
    ("compact", "gru temporal 5x1x1", 192, 64, (5, 1, 1), 10, 64, 80),
    ("compact", "head 3x3x3", 64, 128, (3, 3, 3), 10, 64, 80),
    ("compact", "head out 3x3x3", 128, 2, (3, 3, 3), 10, 64, 80),
    ("fast", "gru wide 1x1x7", 112, 32, (1, 1, 7), 10, 32, 40),
    ("fast", "gru 1x1x5", 112, 32, (1, 1, 5), 10, 32, 40),
    ("fast", "gru vertical 1x5x1", 112, 32, (1, 5, 1), 10, 32, 40),
    ("fast", "gru temporal 5x1x1", 112, 32, (5, 1, 1), 10, 32, 40),
    ("fast", "head space 1x3x3", 32, 64, (1, 3, 3), 10, 32, 40),
    ("fast", "head time 3x1x1", 64, 64, (3, 1, 1), 10, 32, 40),
    ("fast", "head out 3x3x3", 64, 2, (3, 3, 3), 10, 32, 40),
    # Either side of PyTorch's switch from its slow path to oneDNN (SLOW_CONV3D_ELEMENTS):
    ("boundary", "3x3x3 at B*C*T*H = 20480", 64, 2, (3, 3, 3), 10, 32, 40),
    ("boundary", "3x3x3 at B*C*T*H = 21120", 64, 2, (3, 3, 3), 10, 33, 40),
    ("boundary", "1x3x3 at B*C*T*H = 20480", 32, 64, (1, 3, 3), 10, 64, 40),
    ("boundary", "1x3x3 at B*C*T*H = 20800", 32, 64, (1, 3, 3), 10, 65, 40),
]


def fastest(function, repeat: int) -> float:
    function()
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    with torch.no_grad():
        for network, layer, cin, cout, kernel, frames, height, width in CASES:
            padding = tuple(k // 2 for k in kernel)
            x = torch.randn(1, cin, frames, height, width)
            weight, bias = torch.randn(cout, cin, *kernel) * 0.01, torch.randn(cout)
            plain = fastest(lambda: F.conv3d(x, weight, bias, padding=padding), args.repeat)
            as_2d = fastest(lambda: conv3d_as_2d(x, weight, bias, padding), args.repeat)
            rows.append({"network": network, "layer": layer, "kernel": kernel, "conv3d_ms": 1e3 * plain,
                         "as_2d_ms": 1e3 * as_2d, "speedup": plain / as_2d, "chosen": "2d" if faster_as_2d(kernel, tuple(x.shape)) else "conv3d"})
    machine = describe_machine()
    print(f"machine: {machine['cpu']}, {args.threads} torch threads, torch {machine['torch']}; flags {machine['cpu_flags']}")
    print("| network | layer | conv3d (ms) | as 2D (ms) | conv3d / 2D | chosen |\n|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['network']} | {row['layer']} | {row['conv3d_ms']:.1f} | {row['as_2d_ms']:.1f} | {row['speedup']:.2f} | {row['chosen']} |")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "threads": args.threads, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
