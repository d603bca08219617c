"""What adapting a checkpoint to footage without ground truth is worth (docs/adaptation.md).

For each clip with ground truth that the model never saw (ray-cast scenes with photo textures,
:mod:`bidastereo.training.raycast`, and held-out clips of the training generator), the model is adapted
on the clip's own frames, its ground truth never read, and scored against the unadapted model
and OpenCV SGBM (dense, no value = 0): EPE, EPE near depth edges and TEPE, after each of
``--steps`` (one run resumed to more steps, so the curve costs one run). ``--half-clips N`` also
adapts on the first half of the first N clips' frames and scores the second half: how much of the gain is
fitting the frames and how much carries over to frames it did not see. ``--real`` adapts on
real frames without ground truth and reports photometric error and flicker before and after,
against SGBM's (benchmarks/quality.py's real set, whose pictures go to ``--out``).

Costs: seconds per step (training time only), the process's peak memory (ru_maxrss), the CPU;
``--cost-only`` measures only those, on the first clip. A clip that ``adapt`` refuses (its checks
before the first step, such as the disagreement guard) is reported as refused, with the message;
``--set max_disagreement=1`` adapts on it anyway. Run by hand, e.g.::

    python benchmarks/adaptation.py --checkpoint bidastereo-fast --unseen-clips 2 --held-out-clips 1 \\
        --steps 50,100,200 --half-clips 1 --real ../shared/real-demo --threads 2 --json benchmarks/results/adaptation-fast.json
    python benchmarks/adaptation.py --checkpoint bidastereo-compact --unseen-clips 1 --held-out-clips 0 --cost-only \\
        --steps 5 --crop 256x320 --threads 2 --json benchmarks/results/adaptation-compact-cost-256x320.json
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from quality import UNSEEN_PHOTO_TEXTURES, UNSEEN_SEED, picture, real_set, scores, sgbm_video  # noqa: E402

from bidastereo import StereoVideoModel  # noqa: E402
from bidastereo.adaptation import AdaptOptions  # noqa: E402
from bidastereo.errors import InputError  # noqa: E402
from bidastereo.machine import describe_machine  # noqa: E402
from bidastereo.training.raycast import RaycastOptions, generate_scene_clip  # noqa: E402
from bidastereo.training.synthetic import SceneOptions, generate_clip  # noqa: E402
from bidastereo.training import TEST_SEED  # noqa: E402

COLUMNS = ("epe", "edge_epe", "tepe")


def clip_sets(args: argparse.Namespace) -> list[tuple[str, object]]:
    height, width = args.size
    photo = RaycastOptions(height=height, width=width, frames=args.frames, photo_textures=UNSEEN_PHOTO_TEXTURES)
    layered = SceneOptions(height=height, width=width, frames=args.frames)
    seeds = [UNSEEN_SEED + args.first_unseen + k for k in range(args.unseen_clips)]
    clips = [(f"ray-cast {seed}", generate_scene_clip(seed, photo)) for seed in seeds]
    clips += [(f"held-out {TEST_SEED + k}", generate_clip(TEST_SEED + k, layered)) for k in range(args.held_out_clips)]
    return clips


def scored(disparity: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    values = scores(disparity.astype(np.float32), truth)
    return {key: values[key] for key in COLUMNS}


def sgbm_scores(clip, frames: slice) -> dict[str, float]:
    largest = float(clip.disparity.max())
    dense = np.nan_to_num(sgbm_video(clip.left, clip.right, int(16 * np.ceil((largest + 1) / 16))), nan=0.0)
    return scored(dense[frames], clip.disparity[frames])


def adapt_curve(model: StereoVideoModel, left, right, steps: list[int], options: AdaptOptions, folder: Path, score) -> list[dict]:
    """Adapt, resuming the same run to each number of ``steps``; ``score(adapted)`` after each."""
    rows = []
    for count in steps:
        adapted = model.adapt(left, right, steps=count, options=options, folder=folder)
        seconds = _training_seconds(folder)
        rows.append({"steps": count, "training_seconds": round(seconds, 1), **score(adapted)})
        print(f"    {count} steps ({seconds:.0f} s): " + ", ".join(f"{k} {v:.3f}" for k, v in rows[-1].items() if k in COLUMNS), flush=True)
    return rows


def _training_seconds(folder: Path) -> float:
    lines = (folder / "train.log").read_text().splitlines()
    return float(json.loads(lines[-1])["seconds"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="bidastereo-fast")
    parser.add_argument("--unseen-clips", type=int, default=2, help="ray-cast clips with photo textures")
    parser.add_argument("--first-unseen", type=int, default=0, help="skip this many ray-cast clips (seeds) first")
    parser.add_argument("--held-out-clips", type=int, default=1, help="clips of the training generator's test seeds")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW")
    parser.add_argument("--steps", type=lambda s: [int(v) for v in s.split(",")], default=[50, 100, 200],
                        help="scores after each of these step counts (one run, resumed)")
    parser.add_argument("--half-clips", type=int, default=0,
                        help="for the first N clips, also adapt on the first half of the frames and score the second")
    parser.add_argument("--crop", type=lambda s: tuple(int(v) for v in s.split("x")),
                        help="training crop HxW (default: the checkpoint's training size, as adapt's)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="an AdaptOptions field other than the default (repeatable), e.g. --set proxy=0")
    parser.add_argument("--cost-only", action="store_true",
                        help="only time the last --steps on the first clip (seconds a step, peak memory): no scores")
    parser.add_argument("--real", type=Path, help="folder with left/ and right/ real frames (no ground truth)")
    parser.add_argument("--real-frames", type=int, help="only the first N real frames (default: all)")
    parser.add_argument("--real-disparities", type=int, default=64, help="SGBM's numDisparities on the real frames")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/output/adaptation"), help="folder for the pictures")
    parser.add_argument("--json", type=Path, help="write every number here")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel.from_pretrained(args.checkpoint, device="cpu")
    overrides = {name: float(value) if "." in value or "e" in value else int(value)
                 for name, value in (item.split("=", 1) for item in args.set)}
    options = AdaptOptions(crop=args.crop, **overrides)
    report = {"checkpoint": args.checkpoint, "options": options.__dict__, "machine": describe_machine(),
              "date": time.strftime("%Y-%m-%d"), "command": "benchmarks/adaptation.py " + " ".join(sys.argv[1:]), "clips": []}
    scratch = Path(tempfile.mkdtemp(prefix="bidastereo-adapt-bench-"))
    everything, second_half = slice(None), slice(args.frames // 2, None)
    clips = clip_sets(args)
    if args.cost_only:
        name, clip = clips[0]
        started = time.perf_counter()
        model.adapt(clip.left, clip.right, steps=args.steps[-1], options=options, folder=scratch / "cost")
        report["cost"] = {"clip": name, "steps": args.steps[-1], "training_seconds": _training_seconds(scratch / "cost"),
                          "wall_seconds": round(time.perf_counter() - started, 1)}
        clips = []
    for index, (name, clip) in enumerate(clips):
        print(f"{name}: {args.frames} frames of {args.size[1]}x{args.size[0]}", flush=True)
        before = model.predict(clip.left, clip.right).disparity.numpy()
        entry = {"clip": name, "unadapted": scored(before, clip.disparity), "sgbm": sgbm_scores(clip, everything)}
        print(f"    unadapted: {entry['unadapted']}\n    SGBM dense: {entry['sgbm']}", flush=True)
        try:
            entry["adapted"] = adapt_curve(
                model, clip.left, clip.right, args.steps, options, scratch / f"all-{index}",
                lambda adapted: scored(adapted.predict(clip.left, clip.right).disparity.numpy(), clip.disparity),
            )  # fmt: skip
        except InputError as error:  # the footage checks (the disagreement guard): what a user would be told
            entry["refused"] = str(error)
            print(f"    refused: {error}", flush=True)
            report["clips"].append(entry)
            continue
        if index < args.half_clips:
            half = args.frames // 2
            entry["unadapted_second_half"] = scored(before[second_half], clip.disparity[second_half])
            entry["sgbm_second_half"] = sgbm_scores(clip, second_half)
            print(f"    second half, unadapted: {entry['unadapted_second_half']}", flush=True)
            entry["adapted_on_first_half"] = adapt_curve(
                model, clip.left[:half], clip.right[:half], args.steps[-1:], options, scratch / f"half-{index}",
                lambda adapted: scored(adapted.predict(clip.left, clip.right).disparity.numpy()[second_half], clip.disparity[second_half]),
            )  # fmt: skip
        report["clips"].append(entry)
    if args.real:
        from bidastereo.io import open_stereo

        pairs = list(open_stereo(args.real / "left", args.real / "right"))[: args.real_frames]
        left, right = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        started = time.perf_counter()
        adapted = model.adapt(left, right, steps=args.steps[-1], options=options, folder=scratch / "real")
        print(f"real: adapted for {args.steps[-1]} steps in {time.perf_counter() - started:.0f} s", flush=True)
        models = {"unadapted": model, "adapted": adapted}
        report["real"], maps = real_set(args.real, models, {label: dict(m.recommended) for label, m in models.items()}, args)
        report["real"]["training_seconds"] = _training_seconds(scratch / "real")
        picture(maps, args.out / "real.png")
    report["peak_memory_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    seconds = [row["training_seconds"] / row["steps"] for entry in report["clips"] for row in entry.get("adapted", [])[-1:]]
    if "cost" in report:
        seconds = [report["cost"]["training_seconds"] / report["cost"]["steps"]]
    report["seconds_per_step"] = float(np.mean(seconds)) if seconds else None
    print(f"peak memory {report['peak_memory_mib']} MiB; {report['seconds_per_step'] or float('nan'):.2f} s a step "
          f"on {report['machine']['cpu']}, {torch.get_num_threads()} threads")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
