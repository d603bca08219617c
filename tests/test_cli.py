"""The ``bidastereo`` command line, end to end: outputs equal ``model.predict``, bad input is refused
before any work with one line on stderr, interrupted runs leave complete files and resume exactly.

Runs that need real numbers go through ``python -m bidastereo`` on a tiny synthetic clip (3 frames
of 40x48, ``--window 2 --iters 2 --flow dis``: two windows). Checks of the command's handling
(resize, 16-bit range, refused input) call :func:`bidastereo.apps.cli.main` in-process with a fake
model, which costs no network run and proves the model is never built before the checks.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bidastereo import StereoVideoModel
from bidastereo.apps import cli
from bidastereo.io import (
    VideoWriter,
    disparity_to_point_cloud,
    open_stereo,
    read_npy_disparity,
    read_pfm,
    read_ply,
    read_png16_disparity,
    read_rgb_image,
    write_npy_disparity,
    write_pfm,
    write_rgb_png,
)
from bidastereo.metrics import aggregate_metrics, sequence_metrics

FRAMES, HEIGHT, WIDTH = 3, 40, 48
# One torch thread: runs in separate processes are compared bit for bit, and with more threads they
# have differed at the rounding level (3e-6 px, the first window's frames of one CI run; docs/distributed.md).
SETTINGS = ["--iters", "2", "--window", "2", "--flow", "dis", "--threads", "1"]
FOCAL, BASELINE = 50.0, 0.1


# --------------------------------------------------------------------------------- helpers
def synthetic_views(
    frames: int = FRAMES, height: int = HEIGHT, width: int = WIDTH
) -> list[tuple[np.ndarray, np.ndarray]]:
    """A smooth random texture moving right, seen by two cameras 4 px apart (disparity +4: the
    left view's point is 4 px right of the right view's): RGB uint8 pairs."""
    generator = np.random.default_rng(7)
    texture = cv2.GaussianBlur(generator.integers(0, 256, (height, width + 16, 3), dtype=np.uint8), (5, 5), 0)
    return [
        (texture[:, 4 + t : 4 + t + width].copy(), texture[:, 8 + t : 8 + t + width].copy()) for t in range(frames)
    ]


def write_folders(root: Path, views: list[tuple[np.ndarray, np.ndarray]]) -> tuple[Path, Path]:
    """Write the pairs as ``root/left/img<t>.png`` and ``root/right/img<t>.png``."""
    left, right = root / "left", root / "right"
    left.mkdir(parents=True)
    right.mkdir()
    for index, (left_image, right_image) in enumerate(views):
        write_rgb_png(left / f"img{index}.png", left_image)
        write_rgb_png(right / f"img{index}.png", right_image)
    return left, right


def write_video(path: Path, images: list[np.ndarray]) -> Path:
    """Write RGB frames as an mp4v video (lossy)."""
    with VideoWriter(path, 10.0) as video:
        for image in images:
            video.write(image)
    return path


def run_cli(*arguments: object, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``python -m bidastereo ARGUMENTS`` in a subprocess."""
    command = [sys.executable, "-m", "bidastereo", *map(str, arguments)]
    return subprocess.run(command, check=False, capture_output=True, text=True, timeout=timeout)


def visible_files(folder: Path) -> list[Path]:
    """Every file under ``folder`` whose name does not start with a dot (temporary files do)."""
    return sorted(path for path in folder.rglob("*") if path.is_file() and not path.name.startswith("."))


def load_output(path: Path) -> object:
    """Read any output file of ``predict``; raises if it is incomplete or corrupt."""
    if path.suffix == ".npy":
        return read_npy_disparity(path)
    if path.suffix == ".pfm":
        return read_pfm(path)
    if path.suffix == ".ply":
        return read_ply(path).points
    if path.suffix == ".json":
        return json.loads(path.read_text())
    if path.suffix == ".mp4":
        return video_frame_count(path)
    return read_png16_disparity(path) if path.parent.name == "disparity" else read_rgb_image(path)


def video_frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    return count


def predicted(model: StereoVideoModel, left: Path, right: Path | None = None) -> np.ndarray:
    """``model.predict`` with the clip's settings on the frames ``open_stereo`` reads back."""
    pairs = list(open_stereo(left, right))
    left_frames = np.stack([pair[0] for pair in pairs])
    right_frames = np.stack([pair[1] for pair in pairs])
    return model.predict(left_frames, right_frames, iters=2, window=2, flow="dis").disparity.numpy()


def error_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The single ``bidastereo: error:`` line the command printed on stderr."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bidastereo: error: "), lines
    return lines[0]


@pytest.fixture
def fake_model(monkeypatch: pytest.MonkeyPatch) -> dict[str, object]:
    """A model whose stream yields ``state["value"]`` everywhere; records the frame sizes it is fed."""
    state: dict[str, object] = {"value": 10.0, "sizes": []}

    def stream(self: StereoVideoModel, pairs: Iterator[tuple[np.ndarray, np.ndarray]], **settings: object):
        for index, (left_frame, _) in enumerate(pairs):
            state["sizes"].append(left_frame.shape[:2])
            yield index, torch.full(left_frame.shape[:2], float(state["value"]))

    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(lambda cls, *a, **k: cls.__new__(cls)))
    monkeypatch.setattr(StereoVideoModel, "stream", stream)
    return state


@pytest.fixture
def unbuildable_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if the command builds the model (it must refuse the input first)."""

    def refuse(cls: type, *arguments: object, **options: object) -> None:
        raise AssertionError("the model was built before the input was refused")

    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(refuse))


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The synthetic clip as two frame folders."""
    return write_folders(tmp_path_factory.mktemp("clip"), synthetic_views())


@pytest.fixture(scope="module")
def full_run(clip: tuple[Path, Path], reference_weights: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted ``predict`` of the clip with every kind of output."""
    out = tmp_path_factory.mktemp("full") / "out"
    result = run_cli(
        "predict", *clip, "--checkpoint", reference_weights, "--out", out, *SETTINGS,
        "--format", "npy,png16", "--format", "pfm", "--depth", "--focal", FOCAL, "--baseline", BASELINE,
        "--viz", "png,mp4", "--ply", "0",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"{FRAMES} frames in" in result.stdout
    return out


# --------------------------------------------------------------------------------- outputs
@pytest.mark.slow
def test_folder_outputs_equal_model_predict(
    full_run: Path, clip: tuple[Path, Path], reference_model: StereoVideoModel
):
    expected = predicted(reference_model, *clip)
    names = [f"img{index}" for index in range(FRAMES)]
    assert [path.stem for path in visible_files(full_run / "disparity") if path.suffix == ".npy"] == names
    for index, name in enumerate(names):
        disparity = np.load(full_run / "disparity" / f"{name}.npy")
        assert disparity.dtype == np.float32 and disparity.shape == (HEIGHT, WIDTH)
        np.testing.assert_allclose(disparity, expected[index], atol=1e-5)
        np.testing.assert_allclose(read_pfm(full_run / "disparity" / f"{name}.pfm"), expected[index], atol=1e-5)
        assert (
            np.abs(read_png16_disparity(full_run / "disparity" / f"{name}.png") - expected[index]).max() <= 1 / 256
        )
        depth = np.load(full_run / "depth" / f"{name}.npy")
        assert depth.dtype == np.float32
        np.testing.assert_allclose(depth, np.where(disparity > 0, FOCAL * BASELINE / disparity, 0), rtol=1e-6)
        np.testing.assert_array_equal(read_pfm(full_run / "depth" / f"{name}.pfm"), depth)
        assert read_rgb_image(full_run / "viz" / f"{name}.png").shape == (HEIGHT, WIDTH, 3)
    assert video_frame_count(full_run / "viz.mp4") == FRAMES
    cloud = read_ply(full_run / "pointcloud" / "img0.ply")
    left_image = read_rgb_image(clip[0] / "img0.png")
    reference = disparity_to_point_cloud(np.load(full_run / "disparity" / "img0.npy"), left_image, FOCAL, BASELINE)
    np.testing.assert_allclose(cloud.points, reference.points, rtol=1e-6)
    np.testing.assert_array_equal(cloud.colours, reference.colours)
    assert sorted(path.name for path in (full_run / "pointcloud").iterdir()) == ["img0.ply"]
    assert json.loads((full_run / "predict.json").read_text())["iters"] == 2


@pytest.mark.slow
def test_video_outputs_equal_model_predict_on_decoded_frames(
    reference_weights: Path, reference_model: StereoVideoModel, tmp_path: Path
):
    views = synthetic_views(frames=2)
    left = write_video(tmp_path / "left.mp4", [pair[0] for pair in views])
    right = write_video(tmp_path / "right.mp4", [pair[1] for pair in views])
    result = run_cli(
        "predict", left, right, "--checkpoint", reference_weights, "--out", tmp_path / "out", *SETTINGS
    )
    assert result.returncode == 0, result.stderr
    files = visible_files(tmp_path / "out" / "disparity")
    assert [path.name for path in files] == ["frame_000000.npy", "frame_000001.npy"]
    expected = predicted(reference_model, left, right)
    for index, path in enumerate(files):
        np.testing.assert_allclose(np.load(path), expected[index], atol=1e-5)


def test_side_by_side_video_is_split_into_views(fake_model: dict[str, object], tmp_path: Path):
    views = synthetic_views()
    video = write_video(tmp_path / "sbs.mp4", [np.concatenate(pair, axis=1) for pair in views])
    assert cli.main(["predict", str(video), "--checkpoint", __file__, "--out", str(tmp_path / "out")]) == 0
    assert fake_model["sizes"] == [(HEIGHT, WIDTH)] * FRAMES
    assert [path.name for path in visible_files(tmp_path / "out" / "disparity")] == [
        f"frame_{index:06d}.npy" for index in range(FRAMES)
    ]


def test_resize_runs_the_network_at_that_size_and_rescales_disparity(
    fake_model: dict[str, object], clip: tuple[Path, Path], tmp_path: Path
):
    out = tmp_path / "out"
    arguments = ["predict", *map(str, clip), "--checkpoint", __file__, "--out", str(out), "--resize", "32x64"]
    assert cli.main(arguments) == 0
    assert fake_model["sizes"] == [(32, 64)] * FRAMES
    disparity = np.load(out / "disparity" / "img0.npy")
    assert disparity.shape == (HEIGHT, WIDTH)  # written at the input size
    np.testing.assert_allclose(disparity, 10.0 * WIDTH / 64, rtol=1e-6)  # in input pixels: x 48 / 64


def test_disparity_beyond_16_bit_png_range_is_refused_without_partial_files(
    fake_model: dict[str, object], clip: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    fake_model["value"] = 300.0
    out = tmp_path / "out"
    arguments = ["predict", *map(str, clip), "--checkpoint", __file__, "--out", str(out), "--format", "npy,png16"]
    assert cli.main(arguments) == 2
    message = error_line(capsys)
    assert "'img0'" in message and "300.00 px" in message and "16-bit PNG" in message and "--format npy" in message
    assert not out.exists()  # not one file, not even a temporary one


# --------------------------------------------------------------------------------- refused input
def test_errors_are_one_line_on_stderr_with_status_2(reference_weights: Path, tmp_path: Path):
    result = run_cli(
        "predict",
        tmp_path / "missing",
        tmp_path / "missing",
        "--checkpoint",
        reference_weights,
        "--out",
        tmp_path / "out",
    )
    assert result.returncode == 2
    assert result.stderr == f"bidastereo: error: stereo input '{tmp_path / 'missing'}' does not exist\n"
    assert not (tmp_path / "out").exists()


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]):
    assert cli.main(["predict", "left", "right", "--out", "out"]) == 2  # no --checkpoint
    assert "--checkpoint" in capsys.readouterr().err
    assert cli.main(["predict", "l", "r", "--checkpoint", "c", "--out", "o", "--iters", "3"]) == 2
    assert "even integer" in capsys.readouterr().err
    assert cli.main(["--version"]) == 0


@pytest.mark.parametrize("problem", ["missing path", "counts differ", "unreadable image", "unknown checkpoint"])
def test_bad_input_is_refused_before_the_model_is_built(
    problem: str, unbuildable_model: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    left, right = write_folders(tmp_path, synthetic_views())
    checkpoint = __file__
    if problem == "missing path":
        left = tmp_path / "no-such-folder"
        expected = f"'{left}' does not exist"
    elif problem == "counts differ":
        (right / "img2.png").unlink()
        expected = "left has 3 frames, right has 2"
    elif problem == "unreadable image":
        (left / "img0.png").write_bytes(b"not a png")
        expected = f"cannot decode image file '{left / 'img0.png'}'"
    else:
        checkpoint = "bidastereo-nonexistent"
        expected = "'bidastereo-nonexistent' is neither an existing file nor a registered name (bidastereo-compact, "
    out = tmp_path / "out"
    assert cli.main(["predict", str(left), str(right), "--checkpoint", checkpoint, "--out", str(out)]) == 2
    assert expected in error_line(capsys)
    assert not out.exists()


def test_frames_of_different_sizes_are_refused_before_any_output(
    reference_model: StereoVideoModel,
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
):
    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(lambda cls, *a, **k: reference_model))
    left, right = write_folders(tmp_path, synthetic_views())
    odd = left / "img1.png"
    odd.unlink()
    write_rgb_png(odd, synthetic_views(width=50)[1][0])
    out = tmp_path / "out"
    arguments = ["predict", str(left), str(right), "--checkpoint", __file__, "--out", str(out), *SETTINGS]
    assert cli.main(arguments) == 2
    assert f"frame '{odd}' is 40x50 (HxW), but the first frame '{left / 'img0.png'}' is 40x48" in error_line(
        capsys
    )
    assert not out.exists()  # the second frame is read before the first window runs


def test_existing_outputs_are_refused_and_left_untouched(
    fake_model: dict[str, object], clip: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    out = tmp_path / "out"
    arguments = ["predict", *map(str, clip), "--checkpoint", __file__, "--out", str(out)]
    assert cli.main(arguments) == 0
    before = {path: (path.read_bytes(), path.stat().st_mtime_ns) for path in visible_files(out)}
    fake_model["value"] = 20.0
    fake_model["sizes"].clear()
    assert cli.main(arguments) == 2
    assert "holds outputs of an earlier run" in error_line(capsys)
    assert fake_model["sizes"] == []  # no frame was predicted
    assert {path: (path.read_bytes(), path.stat().st_mtime_ns) for path in visible_files(out)} == before
    assert cli.main([*arguments, "--overwrite"]) == 0
    np.testing.assert_array_equal(np.load(out / "disparity" / "img0.npy"), 20.0)


def test_an_interrupted_overwrite_leaves_no_file_of_the_earlier_run(
    fake_model: dict[str, object], clip: tuple[Path, Path], tmp_path: Path
):
    """Otherwise --resume would keep earlier values under the new settings."""
    out = tmp_path / "out"
    arguments = ["predict", *map(str, clip), "--checkpoint", __file__, "--out", str(out)]
    assert cli.main([*arguments, "--format", "npy,png16"]) == 0
    fake_model["value"] = 20.0

    def interrupted(self, pairs, **settings):
        for index, (left_frame, _) in enumerate(pairs):
            if index == 1:
                raise KeyboardInterrupt
            yield index, torch.full(left_frame.shape[:2], 20.0)

    original = StereoVideoModel.stream
    StereoVideoModel.stream = interrupted
    try:
        assert cli.main([*arguments, "--iters", "4", "--overwrite"]) == 130
    finally:
        StereoVideoModel.stream = original
    assert sorted(path.name for path in (out / "disparity").iterdir()) == ["img0.npy"]  # no png16 of the old run
    np.testing.assert_array_equal(np.load(out / "disparity" / "img0.npy"), 20.0)
    assert cli.main([*arguments, "--iters", "4", "--resume"]) == 0
    for path in sorted((out / "disparity").iterdir()):
        np.testing.assert_array_equal(np.load(path), 20.0)


@pytest.mark.slow
def test_resume_refuses_other_settings(
    full_run: Path, clip: tuple[Path, Path], unbuildable_model: None, capsys: pytest.CaptureFixture[str]
):
    arguments = ["predict", *map(str, clip), "--checkpoint", __file__, "--out", str(full_run), "--resume"]
    assert cli.main([*arguments, "--iters", "4", "--window", "2", "--flow", "dis"]) == 2
    message = error_line(capsys)
    assert "settings differ" in message and "iters: 2 then, 4 now" in message and "checkpoint:" in message


@pytest.mark.slow
def test_resume_of_a_finished_run_does_nothing(
    full_run: Path,
    clip: tuple[Path, Path],
    reference_weights: Path,
    unbuildable_model: None,
    capsys: pytest.CaptureFixture[str],
):
    arguments = [
        "predict", *map(str, clip), "--checkpoint", str(reference_weights), "--out", str(full_run), *SETTINGS,
        "--format", "npy,png16,pfm", "--depth", "--focal", str(FOCAL), "--baseline", str(BASELINE),
        "--viz", "png,mp4", "--ply", "0", "--resume",
    ]  # fmt: skip
    assert cli.main(arguments) == 0
    assert "nothing to do" in capsys.readouterr().out


# --------------------------------------------------------------------------------- interruptions
def start_and_interrupt(
    arguments: list[object], out: Path, signal_number: int
) -> subprocess.CompletedProcess[str]:
    """Start ``predict``, send ``signal_number`` once its first disparity file exists, and wait."""
    # A child inherits an ignored SIGINT (say, from a runner in the background), not a handled one.
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", "bidastereo", *map(str, arguments)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    deadline = time.monotonic() + 240
    while not visible_files(out / "disparity"):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"predict ended or stalled before it could be interrupted: {process.communicate()}")
        time.sleep(0.005)
    process.send_signal(signal_number)
    stdout, stderr = process.communicate(timeout=120)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def check_only_complete_files(out: Path) -> list[Path]:
    files = visible_files(out)
    for path in files:
        load_output(path)  # raises for a partial file
    assert len([path for path in files if path.suffix == ".npy"]) < FRAMES, "the run was not interrupted"
    return files


@pytest.mark.slow
def test_killed_run_leaves_complete_files_and_resume_equals_uninterrupted_run(
    full_run: Path, clip: tuple[Path, Path], reference_weights: Path, tmp_path: Path
):
    out = tmp_path / "out"
    arguments = [
        "predict",
        *clip,
        "--checkpoint",
        reference_weights,
        "--out",
        out,
        *SETTINGS,
        "--format",
        "npy,png16",
        "--viz",
        "png",
    ]
    killed = start_and_interrupt(arguments, out, signal.SIGKILL)
    assert killed.returncode == -signal.SIGKILL
    kept = {path: path.read_bytes() for path in check_only_complete_files(out)}
    resumed = run_cli(*arguments, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert all(path.read_bytes() == content for path, content in kept.items())
    files = [path.relative_to(out) for path in visible_files(out)]
    assert len(files) == 3 * FRAMES + 1  # npy, png16, viz per frame; predict.json
    assert not [path for path in out.rglob(".*") if path.is_file()]  # the killed run's temporaries are gone
    for relative in files:
        if relative.suffix != ".json":
            np.testing.assert_array_equal(
                load_output(out / relative), load_output(full_run / relative), err_msg=str(relative)
            )


@pytest.mark.slow
def test_ctrl_c_exits_130_leaving_only_complete_files(
    clip: tuple[Path, Path], reference_weights: Path, tmp_path: Path
):
    out = tmp_path / "out"
    arguments = [
        "predict",
        *clip,
        "--checkpoint",
        reference_weights,
        "--out",
        out,
        *SETTINGS,
        "--format",
        "npy,pfm",
    ]
    interrupted = start_and_interrupt(arguments, out, signal.SIGINT)
    assert interrupted.returncode == 130, interrupted.stderr
    assert "interrupted" in interrupted.stderr and "Traceback" not in interrupted.stderr
    check_only_complete_files(out)
    assert [path for path in out.rglob(".*") if path.is_file()] == []  # temporary files were removed


# --------------------------------------------------------------------------------- other commands
def test_convert_weights(reference_weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    from safetensors.torch import load_file

    destination = tmp_path / "weights.safetensors"
    assert cli.main(["convert-weights", str(reference_weights), str(destination)]) == 0
    converted, original = load_file(str(destination)), load_file(str(reference_weights))
    assert converted.keys() == original.keys()
    assert all(torch.equal(converted[key], original[key]) for key in original)
    capsys.readouterr()
    assert cli.main(["convert-weights", str(reference_weights), str(destination)]) == 2
    assert "exists" in error_line(capsys)
    assert cli.main(["convert-weights", str(reference_weights), str(tmp_path / "weights.pth")]) == 2
    assert "must end in .safetensors" in error_line(capsys)


def write_sequence(root: Path, name: str, seed: int, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predictions (npy), ground truth (pfm) and occlusion masks (png) of one sequence under ``root``."""
    generator = np.random.default_rng(seed)
    truth = generator.uniform(1, 30, (frames, 8, 10)).astype(np.float32)
    prediction = (truth + generator.normal(0, 1.5, truth.shape)).astype(np.float32)
    occluded = generator.random(truth.shape) < 0.2
    for kind in ("pred", "gt", "mask"):
        (root / kind / name).mkdir(parents=True)
    for index in range(frames):
        write_npy_disparity(root / "pred" / name / f"f{index}.npy", prediction[index])
        write_pfm(root / "gt" / name / f"f{index}.pfm", truth[index])
        cv2.imwrite(str(root / "mask" / name / f"f{index}.png"), occluded[index].astype(np.uint8) * 255)
    return prediction, truth, ~occluded


def test_evaluate_reproduces_sequence_metrics(tmp_path: Path):
    sequences = [("seq2", 1, 3), ("seq10", 2, 2)]  # natural order: seq2 first
    expected = [sequence_metrics(*write_sequence(tmp_path, *sequence)) for sequence in sequences]
    report = tmp_path / "metrics.json"
    folders = [f"--{kind}={tmp_path / kind}" for kind in ("pred", "gt", "mask")]
    result = run_cli("evaluate", *folders, "--json", report)
    assert result.returncode == 0, result.stderr
    assert [line.split()[0] for line in result.stdout.splitlines()[1:4]] == ["seq2", "seq10", "all"]
    written = json.loads(report.read_text())
    assert [(entry["name"], entry["frames"]) for entry in written["sequences"]] == [("seq2", 3), ("seq10", 2)]
    for entry, metrics in zip(written["sequences"], expected):
        assert entry["metrics"] == pytest.approx(metrics, rel=1e-12)
    overall = aggregate_metrics(expected, weights=[frames for _, _, frames in sequences])
    assert written["aggregate"] == {"frames": 5, "metrics": pytest.approx(overall, rel=1e-12)}


def test_evaluate_png16_zero_is_no_ground_truth_and_names_must_pair(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    from bidastereo.io import write_png16_disparity

    truth = np.full((2, 4, 5), 8.0, dtype=np.float32)
    truth[:, 0] = 0  # KITTI: no ground truth
    prediction = truth + 1
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    for index in range(2):
        write_npy_disparity(tmp_path / "pred" / f"{index:03d}.npy", prediction[index])
        write_png16_disparity(tmp_path / "gt" / f"{index:03d}.png", truth[index])
    assert (
        cli.main(
            [
                "evaluate",
                "--pred",
                str(tmp_path / "pred"),
                "--gt",
                str(tmp_path / "gt"),
                "--json",
                str(tmp_path / "m.json"),
            ]
        )
        == 0
    )
    metrics = json.loads((tmp_path / "m.json").read_text())["aggregate"]["metrics"]
    assert metrics == pytest.approx(sequence_metrics(prediction, truth, truth > 0))
    assert metrics["epe_mean"] == pytest.approx(1.0) and math.isclose(metrics["temp_epe_mean"], 0.0)
    (tmp_path / "pred" / "001.npy").rename(tmp_path / "pred" / "007.npy")
    capsys.readouterr()
    assert cli.main(["evaluate", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]) == 2
    assert "do not pair up by name" in (message := error_line(capsys))
    assert "only in the first: ['007']; only in the second: ['001']" in message


@pytest.mark.slow
def test_evaluate_reads_a_predict_output_folder(full_run: Path, capsys: pytest.CaptureFixture[str]):
    arguments = [
        "evaluate",
        "--pred",
        str(full_run),
        "--gt",
        str(full_run / "disparity"),
        "--gt-format",
        "pfm",
        "--pred-format",
        "npy",
    ]
    assert cli.main(arguments) == 0
    row = capsys.readouterr().out.splitlines()[1].split()
    assert row[:2] == ["disparity", str(FRAMES)] and float(row[2]) == 0.0


def test_python_dash_m_and_the_console_script_run_cli_main():
    from importlib.metadata import entry_points

    import bidastereo.__main__ as module

    assert module.main is cli.main
    assert entry_points(group="console_scripts")["bidastereo"].value == "bidastereo.apps.cli:main"
