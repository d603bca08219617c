"""Tests of ``bidastereo evaluate`` without ground truth: predictions scored on their stereo frames
(flow consistency and photometric error), per sequence and in total, and its errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bidastereo.apps import cli
from bidastereo.training.evaluation import FRAME_METRIC_COLUMNS
from bidastereo.io import VideoWriter, write_npy_disparity
from bidastereo.metrics import flow_consistency_from_frames, photometric_error

FRAMES, HEIGHT, WIDTH, DISPARITY, SPEED = 3, 40, 48, 4, 2


def stereo_clip(frames: int = FRAMES, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 ``[T, H, W, 3]`` views of a texture moving left by SPEED px per frame, at a
    constant disparity of DISPARITY px: ``right(x - DISPARITY) == left(x)``."""
    generator = np.random.default_rng(seed)
    canvas_width = WIDTH + DISPARITY + SPEED * frames
    canvas = cv2.GaussianBlur(generator.integers(0, 256, (HEIGHT, canvas_width, 3), dtype=np.uint8), (5, 5), 0)
    left = np.stack([canvas[:, SPEED * t : SPEED * t + WIDTH] for t in range(frames)])
    right = np.stack([canvas[:, SPEED * t + DISPARITY : SPEED * t + DISPARITY + WIDTH] for t in range(frames)])
    return left, right


def write_clip(root: Path, left: np.ndarray, right: np.ndarray) -> tuple[Path, Path]:
    """The views as ``root/left/img<t>.png`` and ``root/right/img<t>.png`` (cv2, so BGR on disk)."""
    for view, images in (("left", left), ("right", right)):
        (root / view).mkdir(parents=True)
        for index, image in enumerate(images):
            cv2.imwrite(str(root / view / f"img{index}.png"), image[..., ::-1])
    return root / "left", root / "right"


def write_predictions(folder: Path, disparity: np.ndarray, names: list[str] | None = None) -> Path:
    """Disparity maps as ``folder/disparity/<name>.npy``, the layout ``bidastereo predict`` writes."""
    (folder / "disparity").mkdir(parents=True)
    for index, values in enumerate(disparity):
        name = names[index] if names is not None else f"img{index}"
        write_npy_disparity(folder / "disparity" / f"{name}.npy", values.astype(np.float32))
    return folder


def constant_disparity(frames: int = FRAMES) -> np.ndarray:
    return np.full((frames, HEIGHT, WIDTH), float(DISPARITY))


def noisy_disparity(std: float, frames: int = FRAMES, seed: int = 1) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0, std, (frames, HEIGHT, WIDTH))
    return (constant_disparity(frames) + noise).astype(np.float32)


def evaluate(*arguments: object) -> int:
    return cli.main(["evaluate", *map(str, arguments)])


def error_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The single ``bidastereo: error:`` line the command printed on stderr."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bidastereo: error: "), lines
    return lines[0]


def test_scores_of_one_sequence_equal_the_library_functions(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    left, right = stereo_clip()
    left_dir, right_dir = write_clip(tmp_path / "scene", left, right)
    exact = write_predictions(tmp_path / "exact", constant_disparity())
    noisy_values = noisy_disparity(1.0)
    noisy = write_predictions(tmp_path / "noisy", noisy_values)

    assert evaluate("--pred", exact, "--left", left_dir, "--right", right_dir, "--json", tmp_path / "exact.json") == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["sequence", "frames", "consist", "used%", "photo", "used%"]
    assert lines[1].split()[:2] == ["exact", str(FRAMES)] and len(lines) == 3  # no "all" row for one sequence
    report = json.loads((tmp_path / "exact.json").read_text())
    assert report["left"] == str(left_dir) and report["right"] == str(right_dir) and "gt" not in report
    metrics = report["sequences"][0]["metrics"]
    assert list(metrics) == list(FRAME_METRIC_COLUMNS)
    assert metrics["flow_consistency_mean"] == 0.0 and metrics["photometric_mean"] == 0.0
    assert metrics["photometric_used"] == pytest.approx(100 * (WIDTH - DISPARITY) / WIDTH)
    assert metrics["flow_consistency_used"] > 80
    assert report["aggregate"] == {"frames": FRAMES, "metrics": pytest.approx(metrics, rel=1e-12)}

    assert evaluate("--pred", noisy, "--left", left_dir, "--right", right_dir, "--json", tmp_path / "noisy.json") == 0
    metrics = json.loads((tmp_path / "noisy.json").read_text())["sequences"][0]["metrics"]
    consistency = flow_consistency_from_frames(left, noisy_values)
    photometric = photometric_error(left, right, noisy_values)
    assert metrics == pytest.approx(
        {
            "flow_consistency_mean": consistency.mean,
            "flow_consistency_used": 100 * consistency.used_fraction,
            "photometric_mean": photometric.mean,
            "photometric_used": 100 * photometric.used_fraction,
        },
        rel=1e-9,
    )
    assert metrics["flow_consistency_mean"] > 0.5 and metrics["photometric_mean"] > 1.0


def test_sequence_subfolders_get_a_row_each_and_a_frame_weighted_total(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    counts = {"seq2": 3, "seq10": 2}  # natural order: seq2 first
    expected = {}  # each sequence's scores from the library functions on its own frames
    for seed, (name, frames) in enumerate(counts.items()):
        left, right = stereo_clip(frames, seed)
        for view, images in (("left", left), ("right", right)):
            (tmp_path / view / name).mkdir(parents=True)
            for index, image in enumerate(images):
                cv2.imwrite(str(tmp_path / view / name / f"{index:04d}.png"), image[..., ::-1])
        names = [f"{index:04d}" for index in range(frames)]
        disparity = noisy_disparity(0.5 * (seed + 1), frames, seed)
        write_predictions(tmp_path / "pred" / name, disparity, names)
        consistency = flow_consistency_from_frames(left, disparity)
        photometric = photometric_error(left, right, disparity)
        expected[name] = {
            "flow_consistency_mean": consistency.mean,
            "flow_consistency_used": 100 * consistency.used_fraction,
            "photometric_mean": photometric.mean,
            "photometric_used": 100 * photometric.used_fraction,
        }
    arguments = ["--pred", tmp_path / "pred", "--left", tmp_path / "left", "--right", tmp_path / "right"]
    assert evaluate(*arguments, "--json", tmp_path / "scores.json") == 0
    assert [line.split()[0] for line in capsys.readouterr().out.splitlines()[1:4]] == ["seq2", "seq10", "all"]
    report = json.loads((tmp_path / "scores.json").read_text())
    assert [(entry["name"], entry["frames"]) for entry in report["sequences"]] == list(counts.items())
    for entry in report["sequences"]:
        assert entry["metrics"] == pytest.approx(expected[entry["name"]], rel=1e-9), entry["name"]
    # The total weighs each sequence by its frames (the authors' dataset numbers), computed here by hand.
    total = {key: (3 * expected["seq2"][key] + 2 * expected["seq10"][key]) / 5 for key in expected["seq2"]}
    assert report["aggregate"] == {"frames": 5, "metrics": pytest.approx(total, rel=1e-9)}


def test_a_one_frame_sequence_has_no_consistency(tmp_path: Path):
    left, right = stereo_clip(1)
    left_dir, right_dir = write_clip(tmp_path / "scene", left, right)
    pred = write_predictions(tmp_path / "pred", constant_disparity(1))
    assert evaluate("--pred", pred, "--left", left_dir, "--right", right_dir, "--json", tmp_path / "m.json") == 0
    metrics = json.loads((tmp_path / "m.json").read_text())["aggregate"]["metrics"]
    assert metrics["flow_consistency_mean"] is None and metrics["flow_consistency_used"] is None
    assert metrics["photometric_mean"] == 0.0


def test_videos_pair_with_predictions_by_order(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    left, right = stereo_clip()
    videos = []
    for view, images in (("left", left), ("right", right)):
        with VideoWriter(tmp_path / f"{view}.mp4", 10.0) as video:
            for image in images:
                video.write(image)
        videos.append(tmp_path / f"{view}.mp4")
    pred = write_predictions(tmp_path / "pred", constant_disparity(), [f"frame_{i:06d}" for i in range(FRAMES)])
    assert evaluate("--pred", pred, "--left", videos[0], "--right", videos[1]) == 0
    row = capsys.readouterr().out.splitlines()[1].split()
    assert row[:3] == ["pred", str(FRAMES), "0.000"] and math.isfinite(float(row[4]))
    (pred / "disparity" / f"frame_{FRAMES - 1:06d}.npy").unlink()
    assert evaluate("--pred", pred, "--left", videos[0], "--right", videos[1]) == 2
    assert f"has {FRAMES} frames but predictions '{pred / 'disparity'}' have {FRAMES - 1}" in error_line(capsys)


def test_predictions_that_do_not_match_the_frames_get_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    left_dir, right_dir = write_clip(tmp_path / "scene", *stereo_clip())
    frames = ["--left", left_dir, "--right", right_dir]
    missing = write_predictions(tmp_path / "missing", constant_disparity(FRAMES - 1))
    assert evaluate("--pred", missing, *frames) == 2
    message = error_line(capsys)
    assert "do not pair up by name (2 and 3 entries)" in message and "only in the second: ['img2']" in message

    wrong_size = write_predictions(tmp_path / "wrong_size", constant_disparity())
    write_npy_disparity(wrong_size / "disparity" / "img1.npy", np.zeros((HEIGHT, WIDTH - 1), np.float32), overwrite=True)
    assert evaluate("--pred", wrong_size, *frames) == 2
    assert f"is {HEIGHT}x{WIDTH - 1} (HxW) but frame 1 of the stereo input '{left_dir}' is {HEIGHT}x{WIDTH}" in (
        error_line(capsys)
    )

    not_finite = write_predictions(tmp_path / "not_finite", constant_disparity())
    values = np.full((HEIGHT, WIDTH), np.nan, np.float32)
    write_npy_disparity(not_finite / "disparity" / "img2.npy", values, overwrite=True)
    assert evaluate("--pred", not_finite, *frames) == 2
    assert f"holds {HEIGHT * WIDTH} NaN or infinite values" in error_line(capsys)


def test_options_of_the_two_ways_do_not_mix(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    left_dir, right_dir = write_clip(tmp_path / "scene", *stereo_clip())
    pred = write_predictions(tmp_path / "pred", constant_disparity())
    assert evaluate("--pred", pred) == 2
    assert "pass --gt DIR to score against ground truth, or --left and --right" in error_line(capsys)
    assert evaluate("--pred", pred, "--gt", pred, "--left", left_dir, "--right", right_dir) == 2
    assert "--left and --right are for scores without ground truth" in error_line(capsys)
    assert evaluate("--pred", pred, "--left", left_dir, "--right", right_dir, "--strict", "--mask", pred) == 2
    assert "--mask, --strict apply to ground truth and need --gt" in error_line(capsys)
    assert evaluate("--pred", pred, "--left", left_dir) == 2
    assert "pass the right-view folder too" in error_line(capsys)
