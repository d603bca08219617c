"""What ``bidastereo predict --resume`` recomputes after a run is killed with SIGKILL.

For each ``carry_state`` value: an uninterrupted run of a synthetic clip, a second run killed
with ``kill -9`` once ``--kill-at`` of its frames are written, and ``--resume`` on that folder.
Reports the frames the resume refined and warmed up (its summary line), its seconds against
the uninterrupted run's (measured in the same run), and whether every ``.npy`` file equals the
uninterrupted run's byte for byte. Run by hand, on an otherwise idle machine::

    python benchmarks/resume.py --frames 200 --height 128 --width 160 --json benchmarks/results/resume.json
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def predict(clip: Path, out: Path, args: argparse.Namespace, carry_state: bool, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "bidastereo", "predict", str(clip / "left"), str(clip / "right"),
        "--checkpoint", args.checkpoint, "--out", str(out), "--device", "cpu", "--threads", str(args.threads),
        "--carry-state" if carry_state else "--no-carry-state", *extra,
    ]  # fmt: skip


def written(out: Path) -> list[Path]:
    return sorted(path for path in (out / "disparity").glob("frame_*.npy"))


def timed(command: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    return time.perf_counter() - start, result.stdout


def measure(clip: Path, folder: Path, args: argparse.Namespace, carry_state: bool) -> dict[str, object]:
    full, killed = folder / f"full-{carry_state}", folder / f"killed-{carry_state}"
    full_seconds, _ = timed(predict(clip, full, args, carry_state))
    process = subprocess.Popen(predict(clip, killed, args, carry_state), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = round(args.kill_at * args.frames)
    while len(written(killed)) < target:
        if process.poll() is not None:
            raise SystemExit(f"the run ended before {target} frames were written")
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    kept = len(written(killed))
    resume_seconds, summary = timed(predict(clip, killed, args, carry_state, "--resume"))
    ran = re.search(r"the network ran on (\d+) frames from frame (\d+)(?:, after (\d+) frames of warm-up)?", summary)
    if ran is None:
        raise SystemExit(f"no summary line in: {summary!r}")
    names = [path.name for path in written(full)]
    equal = [path.name for path in written(killed)] == names and all(
        (killed / "disparity" / name).read_bytes() == (full / "disparity" / name).read_bytes() for name in names
    )
    refined, warmed_up = int(ran[1]), int(ran[3] or 0)
    return {
        "carry_state": carry_state,
        "frames_written_before_kill": kept,
        "frames_refined_by_resume": refined,
        "refined_fraction": refined / args.frames,
        "frames_warmed_up": warmed_up,
        "resume_seconds": resume_seconds,
        "uninterrupted_seconds": full_seconds,
        "resume_time_fraction": resume_seconds / full_seconds,
        "files_equal_to_uninterrupted": equal,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--kill-at", type=float, default=0.9, help="fraction of the frames written before the kill")
    parser.add_argument("--checkpoint", default="bidastereo-compact")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, help="write the rows, the arguments and the machine here")
    args = parser.parse_args()

    from bidastereo.machine import describe_machine, format_machine
    from bidastereo.training.synthetic import SceneOptions, generate_clip, save_clip

    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        save_clip(generate_clip(7, SceneOptions(height=args.height, width=args.width, frames=args.frames)), folder / "clip")
        rows = [measure(folder / "clip", folder, args, carry_state) for carry_state in (False, True)]
    import torch

    torch.set_num_threads(args.threads)  # the runs' thread count, so that the machine line names it
    machine = describe_machine()
    print(format_machine(machine))
    print("carry_state  killed at  refined (share)  warmed up  resume s / full s  files equal")
    for row in rows:
        print(
            f"{row['carry_state']!s:11}  {row['frames_written_before_kill']:9}  "
            f"{row['frames_refined_by_resume']:7} ({row['refined_fraction']:5.1%})  {row['frames_warmed_up']:9}  "
            f"{row['resume_seconds']:6.1f} / {row['uninterrupted_seconds']:6.1f} ({row['resume_time_fraction']:5.1%})  "
            f"{row['files_equal_to_uninterrupted']}"
        )
    if args.json:
        args.json.write_text(json.dumps({"arguments": {k: str(v) for k, v in vars(args).items()}, "machine": machine,
                                         "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
