"""This checkout against another one (0.2.0 in a git worktree, say): same weights, same frames.

Each (checkout, configuration) runs in a fresh process that imports that checkout's ``src/``;
runs alternate between the checkouts and the fastest of ``--repeat`` counts, so the ratios hold
on a noisy machine. The frames are the README's quick-start clip
(``generate_clip(0, bidastereo.synthetic.QUICK_START)``), rendered once by this checkout and read by both; every
run saves its disparity, and each is compared with the baseline's of the same configuration
(``|d|``: max and mean absolute difference, px) and, for a reduced type, with the baseline's fp32
of the same schedule (``|d32|``). Run by hand, on an otherwise idle machine::

    git worktree add /tmp/bidastereo-0.2.0 7a67d25
    python benchmarks/bench_against.py --baseline /tmp/bidastereo-0.2.0 \\
        --checkpoint runs/compact-0.2.0.safetensors --precisions fp32,bf16 --frames 20
    python benchmarks/bench_against.py --baseline /tmp/bidastereo-0.2.0 \\
        --checkpoint ../shared/reference/weights.safetensors --schedules official,stream \\
        --precisions fp32,bf16 --frames 24 --height 192 --width 256 --iters 12 --window 8

The first form runs a checkpoint at its recommended settings (only the precision and the
schedule are set); with ``--iters`` / ``--window`` / ``--overlap`` those are set too. Ratios are
frames/s against the baseline's run of the first schedule and precision listed. ``--json``
writes the rows, the arguments and the machine (``bidastereo.machine``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
THIS_CHECKOUT = HERE.parent


def worker(job: dict) -> dict:
    """One run in this process, importing ``job["src"]``'s bidastereo: time ``predict``, save its disparity."""
    sys.path.insert(0, job["src"])
    import torch

    torch.set_num_threads(job["threads"])
    import bidastereo
    from bidastereo import StereoVideoModel

    if not Path(bidastereo.__file__).resolve().is_relative_to(Path(job["src"]).resolve()):
        raise RuntimeError(f"imported {bidastereo.__file__}, not the checkout {job['src']}")
    left, right = np.load(job["left"]), np.load(job["right"])
    model = StereoVideoModel.from_pretrained(job["checkpoint"])
    options = {"precision": job["precision"], "schedule": job["schedule"], **job["settings"]}
    warm_up = min(len(left), options.get("window", 5))
    model.predict(left[:warm_up], right[:warm_up], **options)
    start = time.perf_counter()
    disparity = model.predict(left, right, **options).disparity
    seconds = time.perf_counter() - start
    np.save(job["output"], disparity.cpu().numpy())
    return {"version": bidastereo.__version__, "seconds": seconds, "fps": len(left) / seconds,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_worker(job: dict) -> dict:
    environment = {**os.environ, "PYTHONPATH": job["src"]}
    done = subprocess.run([sys.executable, __file__, "--worker", json.dumps(job)], capture_output=True, text=True, env=environment)
    if done.returncode:
        raise SystemExit(f"run {job['name']} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def write_frames(args: argparse.Namespace, folder: Path) -> tuple[Path, Path]:
    """The quick-start clip's first ``--frames`` frames (resized if asked), as uint8 ``[T, H, W, 3]`` .npy."""
    import cv2

    from bidastereo.training.synthetic import QUICK_START, generate_clip

    clip = generate_clip(0, QUICK_START)
    if args.frames > len(clip.left):
        raise SystemExit(f"the quick-start clip has {len(clip.left)} frames, asked for {args.frames}")
    paths = []
    for name, frames in (("left", clip.left), ("right", clip.right)):
        frames = np.asarray(frames[: args.frames])
        if args.height and args.width:
            frames = np.stack([cv2.resize(f, (args.width, args.height), interpolation=cv2.INTER_AREA) for f in frames])
        paths.append(folder / f"{name}.npy")
        np.save(paths[-1], frames)
    return paths[0], paths[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--baseline", type=Path, help="the other checkout (a folder with src/bidastereo)")
    parser.add_argument("--checkpoint", required=False, help="a .safetensors/.pth file both checkouts load")
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--schedules", default="stream")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--height", type=int, help="resize the frames (with --width)")
    parser.add_argument("--width", type=int)
    parser.add_argument("--iters", type=int)
    parser.add_argument("--window", type=int)
    parser.add_argument("--overlap", type=int)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    if args.baseline is None or args.checkpoint is None:
        parser.error("--baseline and --checkpoint are required")
    checkouts = {"baseline": args.baseline.resolve() / "src", "this": THIS_CHECKOUT / "src"}
    for name, src in checkouts.items():
        if not (src / "bidastereo" / "__init__.py").is_file():
            parser.error(f"{name} checkout has no {src / 'bidastereo'}")
    settings = {k: v for k in ("iters", "window", "overlap") if (v := getattr(args, k)) is not None}
    configurations = list(itertools.product(args.schedules.split(","), args.precisions.split(",")))
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        left, right = write_frames(args, scratch)
        best: dict[tuple, dict] = {}
        for repeat, (schedule, precision), checkout in itertools.product(range(args.repeat), configurations, checkouts):
            name = f"{checkout}-{schedule}-{precision}"
            job = {"name": name, "src": str(checkouts[checkout]), "threads": args.threads, "left": str(left), "right": str(right),
                   "checkpoint": str(Path(args.checkpoint).resolve()), "precision": precision, "schedule": schedule,
                   "settings": settings, "output": str(scratch / f"{name}.npy")}
            row = run_worker(job)
            print(f"{name} run {repeat + 1}: {row['fps']:.3f} frames/s", file=sys.stderr)
            key = (checkout, schedule, precision)
            if key not in best or row["fps"] > best[key]["fps"]:
                best[key] = row
        reference = best[("baseline", *configurations[0])]["fps"]
        rows = []
        for schedule, precision in configurations:
            baseline = np.load(scratch / f"baseline-{schedule}-{precision}.npy")
            for checkout in checkouts:
                row = {"checkout": checkout, "schedule": schedule, "precision": precision, **best[(checkout, schedule, precision)]}
                row["ratio"] = row["fps"] / reference
                row["ratio_same_config"] = row["fps"] / best[("baseline", schedule, precision)]["fps"]
                output = np.load(scratch / f"{checkout}-{schedule}-{precision}.npy")
                difference = np.abs(output - baseline)
                row["max_abs_vs_baseline"], row["mean_abs_vs_baseline"] = float(difference.max()), float(difference.mean())
                if "fp32" in args.precisions.split(","):  # how far a reduced type moves from the baseline's fp32
                    difference = np.abs(output - np.load(scratch / f"baseline-{schedule}-fp32.npy"))
                    row["max_abs_vs_baseline_fp32"], row["mean_abs_vs_baseline_fp32"] = float(difference.max()), float(difference.mean())
                rows.append(row)
    from bidastereo.machine import describe_machine, format_machine

    import torch

    torch.set_num_threads(args.threads)
    machine = describe_machine()
    print(format_machine(machine))
    print(f"{args.frames} frames, {args.checkpoint}, settings {settings or 'recommended'}, {args.threads} threads")
    print(f"{'checkout':9} {'version':8} {'schedule':9} {'precision':9} {'frames/s':>9} {'ratio':>6} {'vs same':>7} "
          f"{'max |d|':>9} {'mean |d|':>9} {'max |d32|':>9} {'mean |d32|':>10} {'RSS MiB':>8}")
    for r in rows:
        print(f"{r['checkout']:9} {r['version']:8} {r['schedule']:9} {r['precision']:9} {r['fps']:9.3f} {r['ratio']:6.2f} "
              f"{r['ratio_same_config']:7.2f} {r['max_abs_vs_baseline']:9.2e} {r['mean_abs_vs_baseline']:9.2e} "
              f"{r.get('max_abs_vs_baseline_fp32', float('nan')):9.2e} {r.get('mean_abs_vs_baseline_fp32', float('nan')):10.2e} "
              f"{r['peak_rss_mib']:8.0f}")
    if args.json:
        arguments = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "worker"}
        args.json.write_text(json.dumps({"arguments": arguments, "machine": machine, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
