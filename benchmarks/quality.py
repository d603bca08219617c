"""What a trained checkpoint is worth, on data it was and was not trained on, against OpenCV's SGBM.

One run measures one or more checkpoints (``--checkpoint`` and each ``--compare``) side by side,
each at its recommended settings (or the best of a settings sweep, ``--sweep-clips``), on:

1. **held-out**: clips of the training generator, :mod:`bidastereo.training.synthetic` (seeds from
   ``bidastereo.training.TEST_SEED``, never drawn for training or validation). This measures
   interpolation inside the training distribution;
2. **unseen**: clips of :mod:`bidastereo.training.raycast`, ray-cast 3D scenes built on another idea
   (perspective, curved surfaces, shading, a forward-moving camera) that training never draws
   from. This measures generalization;
3. **unseen, photo textures** (``--unseen-photo-clips``): ray-cast clips of the unseen set's seeds
   where a shape wears a real photograph with probability 0.6 (``RaycastOptions(photo_textures=0.6)``:
   the test photographs of :mod:`bidastereo.training.photos`, which training never uses). Skipped, saying
   so, where the photographs are missing (the ``train`` extra). This measures real surfaces;
4. **quick-start**: the README's quick-start clip exactly as 0.2.0's ``bidastereo synth demo/``
   writes it (seed 0, 20 frames of 256x320, :data:`QUICK_START`), a fixed test case;
5. **real** (``--real``, e.g. ``../shared/real-demo``): frames without ground truth, scored by
   the left-right photometric error and the flow-consistency (flicker) score over the pixels
   where SGBM gives a value, and by agreement with SGBM where SGBM is trustworthy: the fractions
   of the pixels whose SGBM disparity passes a left-right check (:func:`lr_consistent`, against
   SGBM's right-view disparity) where a method is within 1 px and within 3 px of SGBM, overall and
   in the edge band (those pixels within 3 px of a jump of more than 1 px of SGBM's disparity):
   near depth edges, where blurred disparities err.

On the sets with ground truth: EPE, the EPE near depth edges (``edge_epe``: within 2 px of a
ground-truth disparity jump of more than 1 px, :func:`bidastereo.metrics.edge_band`), bad-1px,
TEPE and temporal bad-1px over every pixel, with
TEPE also split into the frame pairs that straddle a window boundary of the model's schedule
and the pairs inside a window. SGBM is tuned per set (its block size, by the lowest dense EPE,
or photometric error on real frames, of the candidates; its disparity range from the set's
largest disparity) and reported dense (no value = disparity 0) and on its own pixels only.
Metrics use the usual denominators (``strict=True``), not the authors' non-zero-error quirk.

``--card CARD.json`` writes the first checkpoint's export card: its settings as the
``recommended`` inference defaults and its fp32 figures against SGBM's on each set, which
``bidastereo train RUN --export FILE --export-metadata CARD.json`` merges into a published file.
``--card-from REPORT.json --card CARD.json`` writes it from a saved ``--json`` report instead,
measuring nothing.

``--carry-state-both`` runs each stream-schedule checkpoint twice, with ``carry_state`` as
recommended and flipped, labelled by its value: what carrying the motion state across windows is
worth, overall and at window boundaries (use clips longer than one window, e.g. ``--frames 20``).

Pictures go to ``--out`` (default ``benchmarks/output``, not committed): the first frame of the
quick-start clip, of an unseen clip and of a photo-textured one (left frame, ground truth, each
model, SGBM) and of the real frames. Run by hand, e.g.::

    python benchmarks/quality.py --checkpoint bidastereo-compact --compare runs/compact-0.2.0.safetensors \
        --real ../shared/real-demo --json benchmarks/results/quality.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from bidastereo import StereoVideoModel
from bidastereo.machine import describe_machine
from bidastereo.metrics import edge_band, edge_band_epe, flow_consistency_from_frames, photometric_error, sequence_metrics
from bidastereo.training.photos import missing_photos
from bidastereo.training.raycast import RaycastOptions, generate_scene_clip
from bidastereo.inference.schedule import make_schedule, plan
from bidastereo.training.synthetic import QUICK_START, SceneOptions, generate_clip
from bidastereo.training import TEST_SEED, VALIDATION_SEED

#: The settings sweep runs on validation clips at the test size (not the training validation set).
SWEEP_SEED = VALIDATION_SEED + 1000
#: Seeds of the unseen (ray-cast) test family, with and without photo textures.
UNSEEN_SEED = 0
#: The share of the shapes of the photo-textured unseen set that wear a photograph.
UNSEEN_PHOTO_TEXTURES = 0.6
#: The README's quick-start clip (``bidastereo.synthetic.QUICK_START``, seed 0), as 0.2.0 wrote it.
QUICK_START_SEED = 0
#: SGBM block sizes tried on each set.
SGBM_BLOCKS = (3, 5, 7, 9)

SUMMARY = {"epe": "epe_mean", "bad1": "epe_bad_1px", "tepe": "temp_epe_mean", "tbad1": "temp_epe_bad_1px"}


# ----------------------------------------------------------------------------- SGBM
def sgbm(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> np.ndarray:
    """OpenCV's semi-global block matching on one RGB pair; NaN where it gives no value."""
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block, P1=8 * 3 * block**2, P2=32 * 3 * block**2,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    grey = [cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) for image in (left, right)]
    disparity = matcher.compute(*grey).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan  # OpenCV marks invalid pixels with minDisparity - 1
    return disparity


def sgbm_video(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> np.ndarray:
    return np.stack([sgbm(l, r, num_disparities, block) for l, r in zip(left, right)])


def sgbm_right_video(left: np.ndarray, right: np.ndarray, num_disparities: int, block: int = 5) -> np.ndarray:
    """SGBM's disparity of the right view (a right pixel x matches the left one at x + d): SGBM on
    the mirrored pair with the views swapped, mirrored back."""
    mirrored = sgbm_video(right[:, :, ::-1].copy(), left[:, :, ::-1].copy(), num_disparities, block)
    return mirrored[:, :, ::-1].copy()


def tuned_sgbm(clips: list, num_disparities: int) -> tuple[int, list[np.ndarray]]:
    """The block size with the lowest dense EPE on ``clips``, and its disparities per clip."""
    best = None
    for block in SGBM_BLOCKS:
        outputs = [sgbm_video(c.left, c.right, num_disparities, block) for c in clips]
        epe = float(np.mean([scores(np.nan_to_num(o, nan=0.0), c.disparity)["epe"] for o, c in zip(outputs, clips)]))
        if best is None or epe < best[0]:
            best = (epe, block, outputs)
    return best[1], best[2]


# ----------------------------------------------------------------------------- scores
def scores(prediction: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """The SUMMARY metrics, and ``edge_epe``: the EPE within 2 px of the ground truth's depth edges."""
    metrics = sequence_metrics(torch.from_numpy(prediction), torch.from_numpy(truth), None if valid is None else torch.from_numpy(valid), strict=True)
    edges = edge_band_epe(prediction, truth, valid)
    return {**{short: metrics[key] for short, key in SUMMARY.items()}, "edge_epe": edges.mean}


def lr_consistent(left_disparity: np.ndarray, right_disparity: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Where the right view confirms the left view's disparity, ``[..., H, W]`` boolean:
    ``|d_L(x) - d_R(x - d_L(x))| <= tolerance`` (``x - d_L(x)`` rounded). False where either map
    has no value (NaN) or the match falls outside the frame, and at occlusions (left pixels hidden
    from the right camera, whose match lands on the occluder), where a matcher's value is a guess."""
    width = left_disparity.shape[-1]
    target = np.rint(np.arange(width) - np.nan_to_num(left_disparity, nan=0.0)).astype(np.int64)
    inside = (target >= 0) & (target < width)
    matched = np.take_along_axis(right_disparity, np.clip(target, 0, width - 1), axis=-1)
    return np.isfinite(left_disparity) & inside & (np.abs(left_disparity - matched) <= tolerance)


def fill_holes(disparity: np.ndarray) -> np.ndarray:
    """``disparity`` ``[..., W]`` with each NaN set to the smaller of the nearest values left and
    right in its row (an occluded pixel takes the background's disparity, so a depth edge stays at
    the occluder's border), 0 in a row without values: finite, for :func:`edge_band`."""
    width = disparity.shape[-1]
    valid, columns = np.isfinite(disparity), np.arange(width)
    before = np.maximum.accumulate(np.where(valid, columns, -1), axis=-1)  # -1: none to the left
    after = np.minimum.accumulate(np.where(valid, columns, width)[..., ::-1], axis=-1)[..., ::-1]  # width: none
    from_left = np.where(before >= 0, np.take_along_axis(disparity, np.clip(before, 0, width - 1), axis=-1), np.nan)
    from_right = np.where(after < width, np.take_along_axis(disparity, np.clip(after, 0, width - 1), axis=-1), np.nan)
    return np.nan_to_num(np.fmin(from_left, from_right), nan=0.0)


def within_shares(disparity: np.ndarray, reference: np.ndarray, mask: np.ndarray, thresholds=(1, 3)) -> dict:
    """For each threshold (px): the fraction of the ``mask`` pixels where ``disparity`` is within
    it of ``reference`` (NaN for an empty mask)."""
    errors = np.abs(disparity - reference)[mask]
    return {t: float((errors <= t).mean()) if errors.size else float("nan") for t in thresholds}


def boundary_pairs(settings: dict, frames: int) -> np.ndarray:
    """For each consecutive pair ``(t, t + 1)``: True when the two frames come from different windows."""
    schedule = make_schedule(settings["schedule"], settings["window"], settings.get("overlap"))
    owner = np.empty(frames, int)
    for window, emitted in plan(schedule, frames):
        owner[list(emitted)] = window.index
    return owner[:-1] != owner[1:]


def temporal_split(prediction: np.ndarray, truth: np.ndarray, boundary: np.ndarray) -> dict[str, float]:
    """TEPE over the pairs at window boundaries and over the pairs inside windows."""
    errors = np.abs((prediction[:-1] - prediction[1:]) - (truth[:-1] - truth[1:])).mean(axis=(1, 2))
    return {
        "tepe_boundary": float(errors[boundary].mean()) if boundary.any() else float("nan"),
        "tepe_interior": float(errors[~boundary].mean()) if (~boundary).any() else float("nan"),
    }


def mean_scores(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(np.nanmean([row[key] for row in rows])) for key in rows[0]}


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


def _settings_text(settings: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in settings.items()) or "library defaults"


# ----------------------------------------------------------------------------- the sets
def layered_clips(first_seed: int, count: int, args: argparse.Namespace) -> list:
    options = SceneOptions(height=args.size[0], width=args.size[1], frames=args.frames)
    return [generate_clip(first_seed + k, options) for k in range(count)]


def unseen_clips(count: int, args: argparse.Namespace, photo_textures: float = 0.0) -> list:
    options = RaycastOptions(height=args.size[0], width=args.size[1], frames=args.frames, photo_textures=photo_textures)
    return [generate_scene_clip(UNSEEN_SEED + k, options) for k in range(count)]


def settings_sweep(model: StereoVideoModel, args: argparse.Namespace) -> tuple[dict, list]:
    """Every schedule / carry_state / window on validation clips; the best (lowest EPE + TEPE) and all rows."""
    clips = layered_clips(SWEEP_SEED, args.sweep_clips, args)
    rows = []
    for schedule, carry in (("official", None), ("stream", False), ("stream", True)):
        for window in args.windows:
            # The official schedule needs an even window (the authors' kernel_size): 5 runs as 6.
            settings = {"schedule": schedule, "window": window + window % 2 if schedule == "official" else window}
            if schedule == "stream":
                settings.update(overlap=max(1, window // 5), carry_state=carry)
            results = [scores(model.predict(c.left, c.right, **settings).disparity.numpy(), c.disparity) for c in clips]
            rows.append((settings, mean_scores(results)))
            print(f"  {_settings_text(settings)}: " + ", ".join(f"{k} {v:.3f}" for k, v in rows[-1][1].items()), flush=True)
    best = min(rows, key=lambda row: row[1]["epe"] + row[1]["tepe"])[0]
    return best, [{"setting": _settings_text(n), **n, **v} for n, v in rows]


def with_carry_state_flipped(models: dict, settings: dict) -> tuple[dict, dict]:
    """Each stream-schedule model twice, labelled by its ``carry_state``: the recommended value and
    the other one (same weights), so that one run measures what carrying the state is worth."""
    flipped_models, flipped_settings = {}, {}
    for label, model in models.items():
        if settings[label].get("schedule") != "stream":
            flipped_models[label], flipped_settings[label] = model, settings[label]
            continue
        recommended = bool(settings[label].get("carry_state", False))
        for carry in (recommended, not recommended):
            name = f"{label}, carry_state {'on' if carry else 'off'}"
            flipped_models[name], flipped_settings[name] = model, {**settings[label], "carry_state": carry}
    return flipped_models, flipped_settings


def ground_truth_set(name: str, clips: list, models: dict, settings: dict, precisions: list[str]) -> tuple[dict, dict]:
    """Every model (each precision) and tuned SGBM on ``clips``; the report and the first frame's maps."""
    largest = max(float(c.disparity.max()) for c in clips)
    num_disparities = int(16 * np.ceil((largest + 1) / 16))  # SGBM gets the range the set needs
    started = time.perf_counter()
    block, classical = tuned_sgbm(clips, num_disparities)
    sgbm_seconds = (time.perf_counter() - started) / len(SGBM_BLOCKS)
    frames = sum(c.left.shape[0] for c in clips)
    rows, first_maps = [], {"left": clips[0].left[0], "ground truth": clips[0].disparity[0]}
    for label, model in models.items():
        for precision in precisions:
            per_clip, seconds = [], 0.0
            for clip in clips:
                started = time.perf_counter()
                result = model.predict(clip.left, clip.right, **settings[label], precision=precision)
                seconds += time.perf_counter() - started
                prediction = result.disparity.numpy()
                boundary = boundary_pairs(result.settings, prediction.shape[0])
                per_clip.append({**scores(prediction, clip.disparity), **temporal_split(prediction, clip.disparity, boundary)})
                if clip is clips[0] and precision == precisions[0]:
                    first_maps[label] = prediction[0]
            shown = {k: v for k, v in result.settings.items() if k != "precision"}
            rows.append((f"{label} ({precision})", {**mean_scores(per_clip), "coverage": 1.0, "fps": frames / seconds,
                                                   "settings": _settings_text(shown)}))
            print(f"  {name}: {rows[-1][0]} done", flush=True)
    dense = [np.nan_to_num(o, nan=0.0) for o in classical]
    # SGBM has no windows: its TEPE is split by the first model's schedule, for comparison.
    boundary = boundary_pairs(next(iter(settings.values())), clips[0].left.shape[0])
    coverage = float(np.mean([np.isfinite(o).mean() for o in classical]))
    rows.append((f"SGBM dense (no value = 0), block {block}, {num_disparities} disparities",
                 {**mean_scores([{**scores(d, c.disparity), **temporal_split(d, c.disparity, boundary)} for d, c in zip(dense, clips)]),
                  "coverage": coverage, "fps": frames / sgbm_seconds}))
    rows.append(("SGBM on its own pixels only",
                 {**mean_scores([scores(d, c.disparity, np.isfinite(o)) for d, o, c in zip(dense, classical, clips)]), "coverage": coverage}))
    first_maps["SGBM"] = classical[0][0]
    print(f"\n{name}: {len(clips)} clips of {clips[0].left.shape[0]} frames at {clips[0].left.shape[1]}x{clips[0].left.shape[2]}")
    print(table(rows, ["epe", "edge_epe", "bad1", "tepe", "tepe_boundary", "tepe_interior", "tbad1", "coverage", "fps"]) + "\n", flush=True)
    report = {"clips": len(clips), "frames": int(clips[0].left.shape[0]), "size": list(clips[0].left.shape[1:3]),
              "sgbm_block": block, "sgbm_num_disparities": num_disparities, "rows": [{"method": n, **v} for n, v in rows]}
    return report, first_maps


def real_set(folder: Path, models: dict, settings: dict, args: argparse.Namespace) -> tuple[dict, dict]:
    from bidastereo.io import open_stereo

    pairs = list(open_stereo(folder / "left", folder / "right"))[: args.real_frames]
    left = np.stack([p[0] for p in pairs])
    right = np.stack([p[1] for p in pairs])
    best = None
    for block in SGBM_BLOCKS:  # tuned by the photometric error on its own pixels
        output = sgbm_video(left, right, args.real_disparities, block)
        error = photometric_error(left, right, np.nan_to_num(output, nan=0.0), mask=np.isfinite(output)).mean
        if best is None or error < best[0]:
            best = (error, block, output)
    _, block, classical = best
    valid = np.isfinite(classical)
    consistent = lr_consistent(classical, sgbm_right_video(left, right, args.real_disparities, block))
    edges = consistent & edge_band(fill_holes(classical), radius=3).numpy()
    candidates = {label: model.predict(left, right, **settings[label]).disparity.numpy() for label, model in models.items()}
    candidates[f"SGBM (block {block})"] = np.nan_to_num(classical, nan=0.0)
    candidates["zero disparity"] = np.zeros(left.shape[:3], np.float32)
    rows = []
    for name, disparity in candidates.items():
        rows.append((name, {
            "photometric": photometric_error(left, right, disparity, mask=valid).mean,
            "consistency": flow_consistency_from_frames(left, disparity, mask=valid).mean,
            "photometric (all pixels)": photometric_error(left, right, disparity).mean,
            **{f"within {t} px of SGBM LR-consistent": v for t, v in within_shares(disparity, classical, consistent).items()},
            **{f"within {t} px of SGBM, edges": v for t, v in within_shares(disparity, classical, edges).items()},
        }))
    sgbm_row = rows[len(models)][1]
    for name, values in rows[: len(models)]:
        values["photometric / SGBM"] = values["photometric"] / sgbm_row["photometric"]
        values["consistency / SGBM"] = values["consistency"] / sgbm_row["consistency"]
    print(f"real: {len(pairs)} frames of {left.shape[2]}x{left.shape[1]}, SGBM valid on {100 * valid.mean():.1f}% of pixels, "
          f"LR-consistent on {100 * consistent.mean():.1f}% ({100 * edges.mean():.1f}% in its edge band); within: fractions of those")
    print(table(rows, ["photometric", "consistency", "photometric (all pixels)", "photometric / SGBM", "consistency / SGBM",
                       *(key for key in rows[0][1] if key.startswith("within"))]) + "\n", flush=True)
    maps = {"left": left[0], **{label: candidates[label][0] for label in models}, "SGBM": classical[0]}
    report = {"frames": len(pairs), "size": list(left.shape[1:3]), "sgbm_block": block, "sgbm_coverage": float(valid.mean()),
              "sgbm_lr_consistent": float(consistent.mean()), "sgbm_lr_consistent_edges": float(edges.mean()),
              "rows": [{"method": n, **v} for n, v in rows]}
    return report, maps


def picture(maps: dict, path: Path) -> None:
    """The left frame, then each disparity map (one colour scale, black: no value), labelled, in a row."""
    from bidastereo.io import colorize_disparity

    disparities = {k: v for k, v in maps.items() if k != "left"}
    reference = disparities.get("ground truth", disparities.get("SGBM"))
    top = float(np.nanpercentile(reference, 99.5))
    tiles = [maps["left"]]
    for disparity in disparities.values():
        image = colorize_disparity(np.nan_to_num(disparity, nan=0.0), max_disparity=top)
        image[~np.isfinite(disparity)] = 0
        tiles.append(image)
    labelled = []
    for label, tile in zip(["left frame", *disparities], tiles):
        tile = np.ascontiguousarray(tile)
        cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        labelled.append(tile)
    gap = np.full((tiles[0].shape[0], 6, 3), 255, np.uint8)
    row = np.concatenate([part for tile in labelled for part in (tile, gap)][:-1], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
    print(f"picture written to {path}")


#: The card's name of each set of a report.
CARD_SETS = {"unseen": "unseen_raycast", "unseen_photo": "unseen_photo_raycast", "quick_start": "quick_start",
             "held_out": "held_out_synthetic"}


def export_card(report: dict, label: str, command: str) -> dict:
    """What ``bidastereo train --export-metadata`` merges into a published file: the checkpoint
    ``label``'s settings as its ``recommended`` inference defaults, and its fp32 figures against
    SGBM's dense ones on each set of ``report`` (a run of this script). Raises ``SystemExit``
    naming the problem when the report has no fp32 run of ``label`` on a ground-truth set."""
    model_row = f"{label} (fp32)"
    if not any(model_row in {row["method"] for row in report[name]["rows"]} for name in CARD_SETS if name in report):
        raise SystemExit(f"no fp32 run of {label} on a ground-truth set in the report; a card records fp32 figures")
    quality = {"benchmark": f"{command}, {report['date']}", "machine": report["machine"]}
    metrics = ("epe", "bad1", "tepe", "tbad1")
    for name, card_name in CARD_SETS.items():
        if name not in report:
            continue
        rows = {row["method"]: row for row in report[name]["rows"]}
        sgbm = next(method for method in rows if method.startswith("SGBM dense"))
        quality[card_name] = {
            "clips": report[name]["clips"], "frames": report[name]["frames"], "size": report[name]["size"],
            "model": {key: rows[model_row][key] for key in metrics},
            "sgbm_dense": {key: rows[sgbm][key] for key in metrics},
            "sgbm": sgbm,
        }
    if "real" in report:
        row = next(row for row in report["real"]["rows"] if row["method"] == label)
        quality["real_demo"] = {"frames": report["real"]["frames"], "photometric_model_over_sgbm": row["photometric / SGBM"],
                                "consistency_model_over_sgbm": row["consistency / SGBM"]}
    return {"recommended": report["settings"][label], "quality": quality}


def write_card(card_path: Path, report: dict, label: str, command: str) -> None:
    card_path.parent.mkdir(parents=True, exist_ok=True)
    card_path.write_text(json.dumps(export_card(report, label, command), indent=2) + "\n")


def card_from_report(report_path: Path, card_path: Path) -> str:
    """Write the export card of a saved report's first checkpoint (the first label of its
    settings); returns the label. Reports written before they recorded their command name it as
    not recorded. A report run with ``--carry-state-both`` (its labels are not the recommended
    settings) is refused, as is one without an fp32 run (:func:`export_card`)."""
    report = json.loads(report_path.read_text())
    label = next(iter(report["settings"]))
    if "carry_state" in label:
        raise SystemExit(f"{report_path}: a --carry-state-both report; its settings are not all the recommended ones")
    command = report.get("command", f"benchmarks/quality.py (command not recorded; report {report_path.name})")
    write_card(card_path, report, label, command)
    return label


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="bidastereo-compact")
    parser.add_argument("--compare", action="append", default=[], help="another checkpoint measured in the same run (repeatable)")
    parser.add_argument("--clips", type=int, default=20, help="held-out clips of the training generator (0: none)")
    parser.add_argument("--unseen-clips", type=int, default=10, help="ray-cast clips (0: none)")
    parser.add_argument("--unseen-photo-clips", type=int,
                        help="ray-cast clips with photo textures, the unseen set's seeds (default: --unseen-clips; 0: none)")
    parser.add_argument("--frames", type=int, default=20, help="frames per held-out and unseen clip")
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW")
    parser.add_argument("--no-quick-start", action="store_true", help="skip the quick-start clip")
    parser.add_argument("--windows", type=lambda s: [int(v) for v in s.split(",")], default=[5, 10, 20])
    parser.add_argument("--sweep-clips", type=int, default=0, help="validation clips of a settings sweep (0: the checkpoints' recommended settings)")
    parser.add_argument("--real", type=Path, help="folder with left/ and right/ real frames (no ground truth)")
    parser.add_argument("--real-frames", type=int, help="only the first N real frames (default: all)")
    parser.add_argument("--real-disparities", type=int, default=64, help="SGBM's numDisparities on the real frames")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/output"), help="folder for the pictures")
    parser.add_argument("--json", type=Path, help="write every number here")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--card", type=Path,
                        help="write the first checkpoint's export card here (bidastereo train --export-metadata)")
    parser.add_argument("--card-from", type=Path, metavar="REPORT.json",
                        help="write --card from this saved --json report (its first checkpoint) and measure nothing")
    parser.add_argument("--carry-state-both", action="store_true",
                        help="also run each stream-schedule checkpoint with carry_state flipped from its recommendation")
    parser.add_argument("--precisions", type=lambda s: s.split(","), default=["fp32"],
                        help="run the models on the ground-truth sets in each of these, e.g. fp32,bf16 (default fp32)")
    args = parser.parse_args()
    if args.card and args.carry_state_both:
        parser.error("--card records the recommended settings as measured: leave out --carry-state-both")
    if args.card_from:
        if not args.card:
            parser.error("--card-from needs --card CARD.json, the file to write")
        label = card_from_report(args.card_from, args.card)
        print(f"card of {label} written to {args.card}")
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoints = [args.checkpoint, *args.compare]
    # A file is labelled by its stem (runs/compact-0.2.0.safetensors: "compact-0.2.0"), a name by itself.
    models = {Path(c).stem if Path(c).suffix else str(c): StereoVideoModel.from_pretrained(c, device="cpu") for c in checkpoints}
    command = "benchmarks/quality.py " + " ".join(sys.argv[1:])
    report = {"checkpoints": checkpoints, "recommended": {k: m.recommended for k, m in models.items()},
              "machine": describe_machine(), "date": time.strftime("%Y-%m-%d"), "command": command}
    settings, sweeps = {}, {}
    for label, model in models.items():
        if args.sweep_clips:
            settings[label], sweeps[label] = settings_sweep(model, args)
        else:
            settings[label] = dict(model.recommended)
    if args.carry_state_both:
        models, settings = with_carry_state_flipped(models, settings)
    report["settings"] = settings
    if sweeps:
        report["sweeps"] = {"clips": args.sweep_clips, "seeds_from": SWEEP_SEED, "chosen_by": "lowest EPE + TEPE", "rows": sweeps}
    if args.unseen_clips:
        report["unseen"], maps = ground_truth_set("unseen (ray-cast)", unseen_clips(args.unseen_clips, args), models, settings, args.precisions)
        report["unseen"]["seeds_from"] = UNSEEN_SEED
        picture(maps, args.out / "unseen.png")
    photo_clips = args.unseen_clips if args.unseen_photo_clips is None else args.unseen_photo_clips
    missing = missing_photos("test") if photo_clips else []
    if missing:
        print(f"unseen, photo textures: skipped, the test photographs are missing ({', '.join(missing)}); "
              "install them with pip install 'bidastereo[train]'\n", flush=True)
    elif photo_clips:
        clips = unseen_clips(photo_clips, args, UNSEEN_PHOTO_TEXTURES)
        report["unseen_photo"], maps = ground_truth_set("unseen, photo textures (ray-cast)", clips, models, settings, args.precisions)
        report["unseen_photo"].update(seeds_from=UNSEEN_SEED, photo_textures=UNSEEN_PHOTO_TEXTURES)
        picture(maps, args.out / "unseen_photo.png")
    if not args.no_quick_start:
        clips = [generate_clip(QUICK_START_SEED, QUICK_START)]
        report["quick_start"], maps = ground_truth_set("quick-start clip", clips, models, settings, args.precisions)
        picture(maps, args.out / "quick_start.png")
    if args.clips:
        report["held_out"], _ = ground_truth_set("held-out (training generator)", layered_clips(TEST_SEED, args.clips, args), models, settings, args.precisions)
        report["held_out"]["seeds_from"] = TEST_SEED
    if args.real:
        report["real"], maps = real_set(args.real, models, settings, args)
        picture(maps, args.out / "real.png")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.card:
        write_card(args.card, report, next(iter(models)), command)


if __name__ == "__main__":
    main()
