"""Frames per second of ``predict_many`` on a local Ray cluster against one sequential process.

Four short synthetic stereo clips (``bidastereo.training.synthetic``, frame folders) are predicted with the
shipped ``bidastereo-compact`` model and its recommended settings, writing ``.npy`` disparity:

* ``sequential``: one process, ``--workers`` torch threads, the model loaded once, the clips one
  after the other through the command line's own functions (what ``bidastereo predict`` runs);
  also with one thread, the work of one worker;
* ``ray``: ``predict_many`` on a local cluster of ``--workers`` CPUs (loopback only), one worker
  per CPU with one torch thread each, the clips spread over the workers.

The first and the last use the same cores. Each measurement runs in a fresh process and includes loading the model
(and, for Ray, starting the workers; starting the cluster itself is reported apart);
repetitions alternate and the fastest counts. The outputs of Ray and of the first are compared
at the end (thread counts differ, so they agree up to float rounding, not bit for bit). Run by hand::

    python benchmarks/bench_ray.py --videos 4 --frames 20 --height 128 --width 160 --workers 2 --repeat 2

``--json`` writes the rows with the arguments and the machine (``bidastereo.machine``; its
``torch_threads`` is torch's default here, the threads of each configuration are in its row).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def clips(root: Path, args: argparse.Namespace) -> list[Path]:
    """Write (once) the clips as ``root/clip<i>/left`` and ``right``."""
    from bidastereo.training.synthetic import SceneOptions, generate_clip, save_clip

    folders = [root / f"clip{index}" for index in range(args.videos)]
    for seed, folder in enumerate(folders):
        if not folder.exists():
            save_clip(generate_clip(seed, SceneOptions(height=args.height, width=args.width, frames=args.frames)), folder)
    return folders


def run_sequential(folders: list[Path], out: Path, threads: int) -> dict[str, float]:
    import torch

    from bidastereo.apps.jobs import PredictionJob, load_model, prepare_prediction, run_prediction

    torch.set_num_threads(threads)
    start = time.perf_counter()
    model, frames = None, 0
    for folder in folders:
        prepared = prepare_prediction(
            PredictionJob(folder / "left", folder / "right", out / folder.name, "bidastereo-compact")
        )
        model = model or load_model(prepared)
        frames += run_prediction(prepared, model).frames_written
    return {"frames": frames, "seconds": time.perf_counter() - start}


def run_ray(folders: list[Path], out: Path, workers: int) -> dict[str, float]:
    from bidastereo.apps.distributed import Job, local_cluster, predict_many

    started = time.perf_counter()
    with local_cluster(num_cpus=workers, object_store_memory=200 * 2**20):
        cluster_seconds = time.perf_counter() - started
        jobs = [Job(folder / "left", folder / "right", out / folder.name) for folder in folders]
        start = time.perf_counter()
        results = predict_many(jobs, "bidastereo-compact", workers=workers, cpus_per_task=1)
        seconds = time.perf_counter() - start
    failed = [result.error for result in results if not result.ok]
    if failed:
        raise SystemExit(f"a job failed: {failed[0]}")
    return {"frames": sum(result.frames for result in results), "seconds": seconds, "cluster_seconds": cluster_seconds,
            "model_loads": sum(result.model_loads for result in results)}


def largest_difference(first: Path, second: Path) -> tuple[int, float]:
    """How many disparity files the two output trees share, and their largest |difference| in px."""
    import numpy as np

    files = sorted(path.relative_to(first) for path in first.rglob("*.npy"))
    largest = max(float(np.abs(np.load(first / path) - np.load(second / path)).max()) for path in files)
    return len(files), largest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--videos", type=int, default=4)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--workers", type=int, default=2, help="Ray workers, and the sequential process's threads")
    parser.add_argument("--repeat", type=int, default=2, help="runs per configuration, alternating; the fastest counts")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--child", choices=("sequential", "ray"), help=argparse.SUPPRESS)
    parser.add_argument("--threads", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        folders = sorted(path for path in args.root.iterdir() if path.name.startswith("clip"))
        if args.child == "sequential":
            print(json.dumps(run_sequential(folders, args.out, args.threads)))
        else:
            print(json.dumps(run_ray(folders, args.out, args.workers)))
        return

    with tempfile.TemporaryDirectory(prefix="bench_ray_") as temporary:
        root = Path(temporary)
        clips(root / "clips", args)
        best: dict[str, dict[str, float]] = {}
        outputs: dict[str, Path] = {}
        configurations = {
            "sequential": ("sequential", args.workers, f"1 process, {args.workers} threads"),
            "one thread": ("sequential", 1, "1 process, 1 thread"),
            "ray": ("ray", 1, f"Ray, {args.workers} workers x 1 thread"),
        }
        for repetition in range(args.repeat):
            for name, (child, threads, _) in configurations.items():
                outputs[name] = root / f"{name.replace(' ', '_')}{repetition}"
                command = [sys.executable, __file__, "--child", child, "--root", str(root / "clips"),
                           "--out", str(outputs[name]), "--workers", str(args.workers), "--threads", str(threads)]
                result = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
                if name not in best or result["seconds"] < best[name]["seconds"]:
                    best[name] = result
        compared, difference = largest_difference(outputs["sequential"], outputs["ray"])

    from bidastereo.machine import describe_machine, format_machine

    machine = describe_machine()
    print(f"{args.videos} clips of {args.frames} frames, {args.height}x{args.width}, bidastereo-compact "
          f"(its recommended settings), {args.workers} CPUs, best of {args.repeat}")
    print(f"measured on {format_machine(machine)}")
    print(f"{'configuration':<28}{'frames':>8}{'seconds':>10}{'fps':>9}{'ratio':>8}{'ratio to 1 thread':>19}")
    fps = {name: result["frames"] / result["seconds"] for name, result in best.items()}
    for name, (_, _, label) in configurations.items():
        print(f"{label:<28}{best[name]['frames']:>8}{best[name]['seconds']:>10.1f}{fps[name]:>9.2f}"
              f"{fps[name] / fps['sequential']:>8.2f}{fps[name] / fps['one thread']:>19.2f}")
    print(f"Ray: cluster start {best['ray']['cluster_seconds']:.1f} s (not counted), model loaded "
          f"{best['ray']['model_loads']} times; outputs against the first configuration: {compared} files, "
          f"largest |difference| {difference:.2e} px (1 against {args.workers} threads: float rounding)")
    if args.json:
        rows = [{"configuration": label, "threads": threads, **best[name], "fps": fps[name],
                 "ratio": fps[name] / fps["sequential"], "ratio_to_one_thread": fps[name] / fps["one thread"]}
                for name, (_, threads, label) in configurations.items()]
        names = ("videos", "frames", "height", "width", "workers", "repeat")
        report = {"arguments": {name: getattr(args, name) for name in names}, "machine": machine, "rows": rows,
                  "compared_files": compared, "largest_difference_px": difference}
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
