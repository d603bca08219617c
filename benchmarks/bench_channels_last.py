"""fp32 ``predict`` with the networks' 2D convolution weights contiguous (NCHW) against channels-last (NHWC).

oneDNN propagates a channels-last weight to its convolution's output, so converting the 4D
weights moves every 2D convolution of the network (and the element-wise work between them) to
NHWC; the 5D weights of the 3D convolutions keep their layout. Both layouts take turns in one
process on the quick-start clip (``generate_clip(0, bidastereo.synthetic.QUICK_START)``), after
a warm-up in each, and the two disparities are compared (the same sums in another order). Run
by hand, on an otherwise idle machine::

    python benchmarks/bench_channels_last.py --checkpoints bidastereo-fast,bidastereo-compact \\
        --threads 2 --json benchmarks/results/channels-last.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bidastereo import StereoVideoModel
from bidastereo.machine import describe_machine, format_machine
from bidastereo.training.synthetic import QUICK_START, generate_clip

LAYOUTS = {"contiguous": torch.contiguous_format, "channels_last": torch.channels_last}


def set_layout(network: torch.nn.Module, layout: torch.memory_format) -> None:
    """Store every 4D parameter (the 2D convolutions' weights) of ``network`` in ``layout``."""
    with torch.no_grad():
        for parameter in network.parameters():
            if parameter.dim() == 4:
                parameter.data = parameter.data.contiguous(memory_format=layout)


def measure(checkpoint: str, left: np.ndarray, right: np.ndarray, repeat: int) -> dict:
    """Frames/s of each layout (the fastest of ``repeat`` passes) and the largest output difference."""
    model = StereoVideoModel.from_pretrained(checkpoint)
    seconds: dict[str, list[float]] = {name: [] for name in LAYOUTS}
    disparity = {}
    for layout in LAYOUTS.values():  # a warm-up in each layout
        set_layout(model.network, layout)
        model.predict(left[:3], right[:3])
    for _ in range(repeat):
        for name, layout in LAYOUTS.items():
            set_layout(model.network, layout)
            start = time.perf_counter()
            disparity[name] = model.predict(left, right).disparity
            seconds[name].append(time.perf_counter() - start)
    fps = {name: len(left) / min(times) for name, times in seconds.items()}
    difference = (disparity["contiguous"] - disparity["channels_last"]).abs().max().item()
    return {"checkpoint": checkpoint, "fps": fps, "channels_last_ratio": fps["channels_last"] / fps["contiguous"],
            "max_abs_difference": difference}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoints", default="bidastereo-fast,bidastereo-compact")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    clip = generate_clip(0, replace(QUICK_START, height=args.height, width=args.width, frames=args.frames))
    left, right = np.asarray(clip.left), np.asarray(clip.right)
    machine = describe_machine()
    print(format_machine(machine))
    rows = []
    for checkpoint in args.checkpoints.split(","):
        rows.append(measure(checkpoint, left, right, args.repeat))
        row = rows[-1]
        print(f"{checkpoint}: contiguous {row['fps']['contiguous']:.3f} frames/s, channels-last "
              f"{row['fps']['channels_last']:.3f} ({row['channels_last_ratio']:.2f}x), max |d| {row['max_abs_difference']:.2e} px")
    if args.json:
        args.json.write_text(json.dumps({"arguments": {k: str(v) for k, v in vars(args).items()}, "machine": machine,
                                         "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
