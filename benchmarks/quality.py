"""What a trained checkpoint is worth: accuracy and temporal consistency against OpenCV's SGBM.

One run measures, on held-out synthetic clips (seeds from ``bidastereo.training.TEST_SEED``,
never drawn for training or validation):

1. the inference settings, on ``--sweep-clips`` validation clips (seeds from ``SWEEP_SEED``, a
   set apart from both the training validation clips and the test clips):
   ``schedule="official"``, ``"stream"`` with ``carry_state`` off and on, each at windows 5, 10
   and 20; the best (lowest EPE + TEPE) is used below and is what the checkpoint recommends;
2. the model with those settings (in each of ``--precisions``) next to ``cv2.StereoSGBM`` run frame by frame on the test
   clips: EPE, bad-1px and TEPE over every pixel (SGBM's invalid pixels count as disparity 0,
   i.e. as errors of their full disparity), and SGBM's figures on its own valid pixels only;
3. on real frames without ground truth (``--real``, e.g. ``../shared/real-demo``): the
   flow-consistency score and the left-right photometric error of the model, SGBM and a zero
   disparity, over the pixels where SGBM gives a value; and a picture of both disparities.

Metrics use the usual denominators (``strict=True``: every valid pixel), not the authors'
non-zero-error quirk. Run by hand (minutes to an hour on 2 CPU cores)::

    python benchmarks/quality.py --checkpoint bidastereo-compact --real ../shared/real-demo \
        --json benchmarks/results/quality.json --picture docs/images/real_demo.png
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from bidastereo import StereoVideoModel
from bidastereo.metrics import flow_consistency_from_frames, photometric_error, sequence_metrics
from bidastereo.synthetic import SceneOptions, generate_clip
from bidastereo.training import TEST_SEED, VALIDATION_SEED

#: The settings sweep runs on validation clips at the test size (not the training validation set).
SWEEP_SEED = VALIDATION_SEED + 1000

SUMMARY = {"epe": "epe_mean", "bad1": "epe_bad_1px", "tepe": "temp_epe_mean", "tbad1": "temp_epe_bad_1px"}


def sgbm(left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
    """OpenCV's semi-global block matching on one RGB pair; NaN where it gives no value."""
    block = 5
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    grey = [cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) for image in (left, right)]
    disparity = matcher.compute(*grey).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan  # OpenCV marks invalid pixels with minDisparity - 1
    return disparity


def sgbm_video(left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
    return np.stack([sgbm(l, r, num_disparities) for l, r in zip(left, right)])


def scores(prediction: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    metrics = sequence_metrics(torch.from_numpy(prediction), torch.from_numpy(truth), None if valid is None else torch.from_numpy(valid), strict=True)
    return {short: metrics[key] for short, key in SUMMARY.items()}


def mean_scores(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(np.mean([row[key] for row in rows])) for key in rows[0]}


def table(rows: list[tuple[str, dict[str, float]]], columns: list[str]) -> str:
    header = "| method | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns)
    lines = [f"| {name} | " + " | ".join(_format(values.get(c)) for c in columns) + " |" for name, values in rows]
    return "\n".join([header, *lines])


def _format(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def held_out_clips(first_seed: int, count: int, args: argparse.Namespace) -> list:
    options = SceneOptions(height=args.size[0], width=args.size[1], frames=args.frames)
    return [generate_clip(first_seed + k, options) for k in range(count)]


def settings_sweep(model: StereoVideoModel, args: argparse.Namespace, report: dict) -> dict:
    """Every schedule / carry_state / window on validation clips; returns the best (lowest EPE + TEPE)."""
    clips = held_out_clips(SWEEP_SEED, args.sweep_clips, args)
    rows = []
    for schedule, carry in (("official", None), ("stream", False), ("stream", True)):
        for window in args.windows:
            # The official schedule needs an even window (the authors' kernel_size): 5 runs as 6.
            settings = {"schedule": schedule, "window": window + window % 2 if schedule == "official" else window}
            if schedule == "stream":
                settings.update(overlap=max(1, window // 5), carry_state=carry)
            started = time.perf_counter()
            results = [scores(model.predict(c.left, c.right, **settings).disparity.numpy(), c.disparity) for c in clips]
            elapsed = time.perf_counter() - started
            rows.append((settings, {**mean_scores(results), "fps": len(clips) * args.frames / elapsed}))
            print(f"  {_settings_text(settings)}: " + ", ".join(f"{k} {v:.3f}" for k, v in rows[-1][1].items()), flush=True)
    best = min(rows, key=lambda row: row[1]["epe"] + row[1]["tepe"])[0]
    report["settings"] = {
        "clips": len(clips), "seeds_from": SWEEP_SEED, "chosen_by": "lowest EPE + TEPE", "best": best,
        "rows": [{"setting": _settings_text(n), **n, **v} for n, v in rows],
    }
    print(f"\nsettings on {len(clips)} validation clips (seeds {SWEEP_SEED}..), best by EPE + TEPE: {_settings_text(best)}")
    print(table([(_settings_text(n), v) for n, v in rows], ["epe", "bad1", "tepe", "tbad1", "fps"]) + "\n", flush=True)
    return best


def synthetic_part(model: StereoVideoModel, settings: dict, args: argparse.Namespace, report: dict) -> None:
    started = time.perf_counter()
    clips = held_out_clips(TEST_SEED, args.clips, args)
    print(f"test set: {args.clips} clips of {args.frames} frames at {args.size[0]}x{args.size[1]} "
          f"(seeds {TEST_SEED}..{TEST_SEED + args.clips - 1}), generated in {time.perf_counter() - started:.1f} s", flush=True)
    largest = max(float(c.disparity.max()) for c in clips)
    num_disparities = int(16 * np.ceil((largest + 1) / 16))  # SGBM gets the range the test set needs

    sgbm_dense, sgbm_valid = [], []
    model_rows: dict[str, list[dict[str, float]]] = {precision: [] for precision in args.precisions}
    model_seconds = dict.fromkeys(args.precisions, 0.0)
    sgbm_coverage, sgbm_seconds = [], 0.0
    for clip in clips:
        for precision in args.precisions:
            started = time.perf_counter()
            result = model.predict(clip.left, clip.right, **settings, precision=precision)
            model_seconds[precision] += time.perf_counter() - started
            model_rows[precision].append(scores(result.disparity.numpy(), clip.disparity))
        started = time.perf_counter()
        classical = sgbm_video(clip.left, clip.right, num_disparities)
        sgbm_seconds += time.perf_counter() - started
        valid = np.isfinite(classical)
        sgbm_coverage.append(float(valid.mean()))
        sgbm_dense.append(scores(np.nan_to_num(classical, nan=0.0), clip.disparity))
        sgbm_valid.append(scores(np.nan_to_num(classical, nan=0.0), clip.disparity, valid))
    frames = args.clips * args.frames
    shown = {k: v for k, v in result.settings.items() if k != "precision"}
    rows = [
        (f"model ({_settings_text(shown | {'precision': precision})})",
         {**mean_scores(model_rows[precision]), "coverage": 1.0, "fps": frames / model_seconds[precision]})
        for precision in args.precisions
    ] + [
        (f"SGBM dense (invalid = 0), {num_disparities} disparities", {**mean_scores(sgbm_dense), "coverage": float(np.mean(sgbm_coverage)), "fps": frames / sgbm_seconds}),
        ("SGBM on its valid pixels only", {**mean_scores(sgbm_valid), "coverage": float(np.mean(sgbm_coverage))}),
    ]
    report["synthetic"] = {"clips": args.clips, "frames": args.frames, "size": list(args.size), "seeds_from": TEST_SEED,
                           "settings": shown, "precisions": args.precisions, "sgbm_num_disparities": num_disparities,
                           "rows": [{"method": n, **v} for n, v in rows]}
    print("\n" + table(rows, ["epe", "bad1", "tepe", "tbad1", "coverage", "fps"]) + "\n", flush=True)


def _settings_text(settings: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in settings.items()) or "library defaults"


def real_part(model: StereoVideoModel, settings: dict, args: argparse.Namespace, report: dict) -> None:
    from bidastereo.io import open_stereo

    pairs = list(open_stereo(args.real / "left", args.real / "right"))[: args.real_frames]
    left = np.stack([p[0] for p in pairs])
    right = np.stack([p[1] for p in pairs])
    predicted = model.predict(left, right, **settings).disparity.numpy()
    classical = sgbm_video(left, right, args.real_disparities)
    valid = np.isfinite(classical)
    candidates = {"model": predicted, "SGBM": np.nan_to_num(classical, nan=0.0), "zero disparity": np.zeros_like(predicted)}
    rows = []
    for name, disparity in candidates.items():
        photo = photometric_error(left, right, disparity, mask=valid)
        consistency = flow_consistency_from_frames(left, disparity, mask=valid)
        dense_photo = photometric_error(left, right, disparity)
        rows.append((name, {"photometric": photo.mean, "consistency": consistency.mean, "photometric (all pixels)": dense_photo.mean}))
    ratio = rows[0][1]["photometric"] / rows[1][1]["photometric"]
    report["real"] = {"frames": len(pairs), "size": list(left.shape[1:3]), "sgbm_coverage": float(valid.mean()),
                      "rows": [{"method": n, **v} for n, v in rows], "photometric_ratio_model_to_sgbm": ratio}
    print(f"real frames: {len(pairs)} of {left.shape[2]}x{left.shape[1]}, SGBM valid on {100 * valid.mean():.1f}% of pixels")
    print("\n" + table(rows, ["photometric", "consistency", "photometric (all pixels)"]))
    print(f"model / SGBM photometric error on SGBM's pixels: {ratio:.3f}\n", flush=True)
    if args.picture:
        _picture(predicted[0], classical[0], args.picture)


def _picture(model_disparity: np.ndarray, sgbm_disparity: np.ndarray, path: Path) -> None:
    """Model and SGBM disparity of one real frame side by side, one colour scale (black: no value)."""
    from bidastereo.io import colorize_disparity

    top = float(np.nanpercentile(sgbm_disparity, 99))
    images = [colorize_disparity(np.nan_to_num(d, nan=0.0), max_disparity=top) for d in (model_disparity, sgbm_disparity)]
    images[1][~np.isfinite(sgbm_disparity)] = 0
    gap = np.full((images[0].shape[0], 8, 3), 255, np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([images[0], gap, images[1]], axis=1), cv2.COLOR_RGB2BGR))
    print(f"picture written to {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="bidastereo-compact")
    parser.add_argument("--clips", type=int, default=20, help="test clips (0: none)")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW")
    parser.add_argument("--windows", type=lambda s: [int(v) for v in s.split(",")], default=[5, 10, 20])
    parser.add_argument("--sweep-clips", type=int, default=4, help="validation clips of the settings sweep (0: none, use the model's)")
    parser.add_argument("--real", type=Path, help="folder with left/ and right/ real frames (no ground truth)")
    parser.add_argument("--real-frames", type=int, help="only the first N real frames (default: all)")
    parser.add_argument("--real-disparities", type=int, default=64, help="SGBM's numDisparities on the real frames")
    parser.add_argument("--picture", type=Path, help="write the real-frame comparison picture here")
    parser.add_argument("--json", type=Path, help="write every number here")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--precisions", type=lambda s: s.split(","), default=["fp32"],
                        help="run the model on the test set in each of these, e.g. fp32,bf16 (default fp32)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel.from_pretrained(args.checkpoint, device="cpu")
    report = {"checkpoint": str(args.checkpoint), "recommended": model.recommended, "torch_threads": torch.get_num_threads(),
              "date": time.strftime("%Y-%m-%d")}
    settings = settings_sweep(model, args, report) if args.sweep_clips else {}
    if args.clips:
        synthetic_part(model, settings, args, report)
    if args.real:
        real_part(model, settings, args, report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
