"""Live end to end: a side-by-side video opened as a camera, pushed through ``bidastereo predict``'s live path.

Renders a ray-cast clip (:mod:`bidastereo.training.raycast`, seed ``UNSEEN_SEED`` of
``benchmarks/quality.py``) into a side-by-side video at ``--fps`` (default 30), then runs
:func:`bidastereo.apps.live.run_live` (what ``bidastereo predict --sbs-camera VIDEO`` runs: the
video is read at its frame rate, as a camera delivers it, and frames are dropped when the model
falls behind) for each ``--lookaheads`` x ``--warm-iters`` configuration, and reports:

* frames captured, dropped and written, and the frames/s sustained (written / wall time);
* latency from each written frame's capture to its disparity (median, p95), and the median push;
* the latency budget of the issue: ``lookahead + 1`` frame periods plus one push.

Run by hand on an idle machine, e.g.::

    python benchmarks/bench_live.py --checkpoint bidastereo-fast --json benchmarks/results/live-fast.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from quality import UNSEEN_SEED

from bidastereo.apps.jobs import NetworkSettings
from bidastereo.apps.live import LiveJob, run_live
from bidastereo.io import VideoWriter
from bidastereo.machine import describe_machine, format_machine
from bidastereo.training.raycast import RaycastOptions, generate_scene_clip


def side_by_side_video(path: Path, frames: int, size: tuple[int, int], fps: float) -> None:
    """The ray-cast clip as a side-by-side video (left | right in each frame)."""
    clip = generate_scene_clip(UNSEEN_SEED, RaycastOptions(height=size[0], width=size[1], frames=frames))
    with VideoWriter(path, fps) as video:
        for left, right in zip(clip.left, clip.right):
            video.write(np.concatenate([left, right], axis=1))  # [H, 2W, 3] uint8 RGB


def measure(video: Path, checkpoint: str, lookahead: int, warm_iters: int, threads: int, fps: float) -> dict:
    with tempfile.TemporaryDirectory() as out:
        network = NetworkSettings(lookahead=lookahead, warm_iters=warm_iters)
        report = run_live(LiveJob(str(video), None, Path(out) / "run", checkpoint, network=network, threads=threads))
    latencies = np.array(report.latencies) * 1000
    push = float(np.median(report.push_seconds)) * 1000
    return {
        "lookahead": lookahead, "warm_iters": warm_iters, "captured": report.frames_captured,
        "dropped": report.frames_dropped, "written": report.frames_written,
        "fps_sustained": report.frames_written / report.seconds, "latency_median_ms": float(np.median(latencies)),
        "latency_p95_ms": float(np.percentile(latencies, 95)), "push_median_ms": push,
        "latency_budget_ms": (lookahead + 1) * 1000 / fps + push,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="bidastereo-fast")
    parser.add_argument("--frames", type=int, default=150, help="frames of the video (default 150: 5 s at 30 fps)")
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW of a view")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--lookaheads", type=lambda s: [int(v) for v in s.split(",")], default=[0, 1])
    parser.add_argument("--warm-iters", type=lambda s: [int(v) for v in s.split(",")], default=[0, 2])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write every number here")
    args = parser.parse_args()
    machine = describe_machine()
    print(f"machine: {format_machine(machine)}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        video = Path(folder) / "sbs.mp4"
        side_by_side_video(video, args.frames, args.size, args.fps)
        for warm_iters in args.warm_iters:
            for lookahead in args.lookaheads:
                rows.append(measure(video, args.checkpoint, lookahead, warm_iters, args.threads, args.fps))
                print(f"  lookahead {lookahead}, warm_iters {warm_iters} done", flush=True)
    columns = list(rows[0])
    print("\n| " + " | ".join(columns) + " |\n|" + "---|" * len(columns))
    for row in rows:
        print("| " + " | ".join(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row.values()) + " |")
    if args.json:
        report = {"checkpoint": args.checkpoint, "machine": machine, "date": time.strftime("%Y-%m-%d"),
                  "command": "benchmarks/bench_live.py " + " ".join(sys.argv[1:]), "frames": args.frames,
                  "size": list(args.size), "fps": args.fps, "rows": rows}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
