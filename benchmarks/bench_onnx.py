"""PyTorch fp32 against onnxruntime (``engine="onnxruntime"``) on the same windows, in one run.

For each network (``bidastereo-compact`` at its recommended settings, and the full network of
the authors' configuration with random weights, seeded), the graph is exported once (timed, and
its size read; for the compact network that is the graph the engine caches), then the two engines take turns (``--repeat`` rounds, the fastest of each kept):

* one window of the network alone (the graph's inputs, no flow): seconds per window, PyTorch's
  :class:`~bidastereo.export.WindowGraph` against the exported graph in onnxruntime, and the
  largest difference of their outputs;
* for the compact model, ``predict`` of ``--frames`` frames of the README's quick-start clip at
  ``--size`` at its recommended settings (DIS flow for both engines, so the flow costs the same
  on both sides), frames/s.

Both engines get the same thread count (``--threads``: ``torch.set_num_threads`` and
onnxruntime's intra-op threads). The full network runs one window of ``--full-window`` frames at
``--full-iters`` iterations (its export unrolls them all; at 20 it takes far longer). Run by hand
on an idle machine::

    python benchmarks/bench_onnx.py --json benchmarks/results/onnx.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from bidastereo import BiDAStereoConfig, StereoVideoModel
from bidastereo.export.engine import OnnxRuntimeEngine
from bidastereo.export import WindowGraph, example_inputs
from bidastereo.machine import describe_machine, format_machine
from bidastereo.network import BiDAStereoNet
from bidastereo.ops import Padding
from bidastereo.training.synthetic import QUICK_START, generate_clip


def networks(args: argparse.Namespace) -> list[tuple[str, StereoVideoModel, dict, bool]]:
    """``(label, model, predict settings, whether to time predict)`` of the networks compared."""
    compact = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    torch.manual_seed(0)
    full = StereoVideoModel(BiDAStereoNet(BiDAStereoConfig()), None, flow="dis", device="cpu")
    settings = {"iters": args.full_iters, "window": args.full_window}
    return [
        ("bidastereo-compact", compact, {}, True),
        (f"full network (random weights), iters {args.full_iters}", full, settings, False),
    ]


def seconds(function) -> float:
    """Wall-clock seconds of one call."""
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW")
    parser.add_argument("--frames", type=int, default=20, help="frames of the predict run")
    parser.add_argument("--window-frames", type=int, default=10, help="frames of the single-window timing")
    parser.add_argument("--full-iters", type=int, default=4, help="the full network's iterations (unrolled in its graph)")
    parser.add_argument("--full-window", type=int, default=5, help="the full network's window (its single-window timing)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--only", help="run only the networks whose label starts with this")
    parser.add_argument("--cache", type=Path, help="reuse the graphs exported into this folder (default: export anew)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    height, width = args.size
    clip = generate_clip(0, replace(QUICK_START, frames=args.frames, height=height, width=width))
    left, right = torch.from_numpy(clip.left), torch.from_numpy(clip.right)
    machine = describe_machine()
    print(f"machine: {format_machine(machine)}; {args.threads} threads for both engines\n", flush=True)
    rows = []
    for label, model, settings, time_predict in networks(args):
        if args.only and not label.startswith(args.only):
            continue
        iters = settings.get("iters", model.recommended.get("iters", 20))
        config = model.config
        padded = Padding.for_size(height, width, config.pad_multiple, config.min_padded_size).padded_size(height, width)
        with tempfile.TemporaryDirectory() as folder:
            engine = OnnxRuntimeEngine(model.network, cache=args.cache or folder, threads=args.threads)
            exported = not engine.path(iters).is_file()
            started = time.perf_counter()
            graph = engine.window(iters)  # exported (traced on 5 frames at the smallest size; dynamic axes) and loaded
            export_seconds = time.perf_counter() - started
            megabytes = engine.path(iters).stat().st_size / 1e6
            done = "exported and loaded" if exported else "loaded (exported before, --cache)"
            print(f"{label}: {done} in {export_seconds:.0f} s, {megabytes:.1f} MB", flush=True)
            window_frames = settings.get("window", args.window_frames)
            inputs = example_inputs(config, window_frames, *padded)
            pytorch_window = WindowGraph(model.network, iters).eval()
            with torch.no_grad():
                reference = pytorch_window(*inputs)[0]
            difference = (graph(*inputs)[0] - reference).abs()
            onnx_model = StereoVideoModel(
                model.network, None, flow="dis", device="cpu", recommended=model.recommended, engine=engine
            )
            times = {"pytorch_window": [], "onnxruntime_window": [], "pytorch_predict": [], "onnxruntime_predict": []}
            for _ in range(args.repeat):  # taking turns
                with torch.no_grad():
                    times["pytorch_window"].append(seconds(lambda: pytorch_window(*inputs)))
                times["onnxruntime_window"].append(seconds(lambda: graph(*inputs)))
                if time_predict:
                    times["pytorch_predict"].append(seconds(lambda: model.predict(left, right, flow="dis", **settings)))
                    times["onnxruntime_predict"].append(seconds(lambda: onnx_model.predict(left, right, **settings)))
            best = {key: min(values) if values else None for key, values in times.items()}
            row = {
                "network": label, "iters": iters, "exported": exported, "export_seconds": export_seconds, "onnx_megabytes": megabytes,
                "window_frames": window_frames, "padded_size": list(padded),
                "window_max_difference_px": float(difference.max()), "window_mean_difference_px": float(difference.mean()),
                "pytorch_window_s": best["pytorch_window"], "onnxruntime_window_s": best["onnxruntime_window"],
                "pytorch_window_fps": window_frames / best["pytorch_window"],
                "onnxruntime_window_fps": window_frames / best["onnxruntime_window"],
                "all_seconds": times,
            }  # fmt: skip
            print(
                f"  window of {window_frames}: PyTorch {row['pytorch_window_s']:.2f} s, onnxruntime "
                f"{row['onnxruntime_window_s']:.2f} s ({row['pytorch_window_s'] / row['onnxruntime_window_s']:.2f}x); "
                f"difference max {row['window_max_difference_px']:.1e} px, mean {row['window_mean_difference_px']:.1e}",
                flush=True,
            )
            if time_predict:
                row |= {"pytorch_fps": args.frames / best["pytorch_predict"],
                        "onnxruntime_fps": args.frames / best["onnxruntime_predict"],
                        "settings": dict(onnx_model.predict(left[:3], right[:3], **settings).settings)}  # fmt: skip
                print(
                    f"  predict of {args.frames} frames: PyTorch {row['pytorch_fps']:.3f} frames/s, onnxruntime "
                    f"{row['onnxruntime_fps']:.3f} ({row['onnxruntime_fps'] / row['pytorch_fps']:.2f}x)",
                    flush=True,
                )
            rows.append(row)
    report = {"machine": machine, "date": time.strftime("%Y-%m-%d"), "size": [height, width], "frames": args.frames,
              "threads": args.threads, "command": "benchmarks/bench_onnx.py " + " ".join(sys.argv[1:]), "rows": rows}  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
