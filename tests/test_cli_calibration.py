"""``bidastereo predict --calibration``, ``--rectify auto``, the rectification check and ``bidastereo
rectify``, end to end on the ray-cast rig (tests/rig_helpers.py), with a fake model that returns the
rig's exact rectified disparity: depth and points come out on the original left grid, exactly."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from bidastereo import StereoVideoModel
from bidastereo.apps import cli
from bidastereo.geometry.calibration import read_calibration, write_calibration
from bidastereo.io import read_ply, read_rgb_image, write_rgb_png
from bidastereo.geometry.rectification import Rectification
from rig_helpers import RenderedRig, render_rig, rectified_disparity
from test_rectification import inside_surfaces

NAMES = ("f0", "f1")


@pytest.fixture(scope="module")
def rig() -> RenderedRig:
    return render_rig()


@pytest.fixture(scope="module")
def inputs(rig: RenderedRig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """left/, right/ (two copies of the rig's views) and rig.yml."""
    folder = tmp_path_factory.mktemp("rig")
    for side, image in (("left", rig.left.image), ("right", rig.right.image)):
        (folder / side).mkdir()
        for name in NAMES:
            write_rgb_png(folder / side / f"{name}.png", image)
    write_calibration(folder / "rig.yml", rig.calibration)
    return folder


@pytest.fixture
def exact_model(monkeypatch: pytest.MonkeyPatch, rig: RenderedRig) -> dict[str, object]:
    """A model whose stream yields the rig's exact rectified disparity for every frame it is fed."""
    truth = torch.from_numpy(rectified_disparity(rig, Rectification.from_calibration(rig.calibration)))
    fed: dict[str, object] = {"frames": []}

    def stream(self: StereoVideoModel, pairs: Iterator[tuple[np.ndarray, np.ndarray]], **settings: object):
        for index, (left, _) in enumerate(pairs):
            fed["frames"].append(left)
            yield index, truth.clone()

    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(lambda cls, *a, **k: cls.__new__(cls)))
    monkeypatch.setattr(StereoVideoModel, "stream", stream)
    return fed


def predict(inputs: Path, out: Path, *options: str, left: str = "left", right: str = "right") -> int:
    return cli.main(["predict", str(inputs / left), str(inputs / right), "--checkpoint", __file__, "--out", str(out),
                     *options])  # fmt: skip


def error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bidastereo: error: "), lines
    return lines[0]


def test_depth_and_points_on_the_original_left_grid(
    exact_model, rig: RenderedRig, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    out = tmp_path / "out"
    assert predict(inputs, out, "--calibration", str(inputs / "rig.yml"), "--depth", "--ply", "1") == 0
    assert "rectification check: median |dy|" in capsys.readouterr().out
    rectification = Rectification.from_calibration(rig.calibration)
    expected_left, _ = rectification.rectify(rig.left.image, rig.right.image)
    np.testing.assert_array_equal(exact_model["frames"][0], expected_left)  # the network saw rectified frames
    np.testing.assert_array_equal(np.load(out / "disparity" / "f0.npy"), rectified_disparity(rig, rectification))
    depth = np.load(out / "depth" / "f1.npy")
    assert depth.shape == rig.left.depth.shape
    known = rig.seen_by_both & (depth > 0) & inside_surfaces(rig.left)
    assert known.sum() > 0.6 * depth.size
    assert np.max(np.abs(depth[known] - rig.left.depth[known]) / rig.left.depth[known]) < 0.01
    cloud = read_ply(out / "pointcloud" / "f1.ply")
    points = rig.left.points[depth > 0]  # the same pixels, in the same row-major order
    assert cloud.points.shape == points.shape
    inside = known[depth > 0]
    error = np.linalg.norm(cloud.points[inside] - points[inside], axis=1) / points[inside, 2]
    assert error.max() < 0.01
    recorded = json.loads((out / "predict.json").read_text())["rectification"]
    assert recorded == {"calibration": [str((inputs / "rig.yml").resolve())], "alpha": 0.0}


def test_resume_needs_the_same_rectification(exact_model, inputs: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    assert predict(inputs, out, "--calibration", str(inputs / "rig.yml")) == 0
    capsys.readouterr()
    assert predict(inputs, out, "--calibration", str(inputs / "rig.yml"), "--alpha", "1", "--resume") == 2
    assert "rectification" in error_line(capsys)


def test_the_check_stops_an_unrectified_pair_before_the_model(
    exact_model, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    assert predict(inputs, tmp_path / "out") == 2
    message = error_line(capsys)
    assert "does not look rectified" in message and "--calibration FILE" in message
    assert exact_model["frames"] == [] and not (tmp_path / "out").exists()
    assert predict(inputs, tmp_path / "out", "--no-rectification-check") == 0


def test_the_check_stops_a_swapped_pair(exact_model, inputs: Path, tmp_path: Path, capsys):
    rectified = tmp_path / "rectified"
    assert cli.main(["rectify", str(inputs / "left"), str(inputs / "right"), "--calibration", str(inputs / "rig.yml"),
                     "--out", str(rectified)]) == 0  # fmt: skip
    capsys.readouterr()
    assert predict(rectified, tmp_path / "out", "--calibration", str(rectified / "calibration.yml"),
                   left="right", right="left") == 2  # fmt: skip
    assert "looks swapped" in error_line(capsys)


def test_rectify_writes_the_rectified_frames_and_calibration(
    rig: RenderedRig, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    out = tmp_path / "rectified"
    command = ["rectify", str(inputs / "left"), str(inputs / "right"), "--calibration", str(inputs / "rig.yml"),
               "--out", str(out)]  # fmt: skip
    assert cli.main(command) == 0
    assert "wrote 2 rectified pairs" in capsys.readouterr().out
    rectification = Rectification.from_calibration(rig.calibration)
    left, right = rectification.rectify(rig.left.image, rig.right.image)
    for name in NAMES:
        np.testing.assert_array_equal(read_rgb_image(out / "left" / f"{name}.png"), left)
        np.testing.assert_array_equal(read_rgb_image(out / "right" / f"{name}.png"), right)
    written = read_calibration(out / "calibration.yml")
    assert written.rectified
    geometry = Rectification.from_calibration(written).geometry
    assert geometry.focal_px == pytest.approx(rectification.geometry.focal_px)
    assert geometry.baseline == pytest.approx(rectification.geometry.baseline)
    assert cli.main(command) == 2
    assert "pass --overwrite" in error_line(capsys)
    assert cli.main([*command, "--overwrite"]) == 0


def test_auto_rectification_reports_its_residual_and_refuses_depth(
    exact_model, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    assert predict(inputs, tmp_path / "out", "--rectify", "auto") == 0
    assert "rectification estimated from the frames: residual median |dy|" in capsys.readouterr().out
    assert predict(inputs, tmp_path / "depth", "--rectify", "auto", "--depth") == 2
    message = error_line(capsys)
    assert "relative only" in message and "--calibration FILE" in message


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--calibration", "rig.yml", "--depth", "--focal", "300", "--baseline", "0.2"], "come from the calibration"),
        (["--calibration", "rig.yml", "--rectify", "auto"], "not both"),
        (["--calibration", "a.yml", "b.yml", "c.yml"], "one file or a pair"),
        (["--calibration", "rig.yml", "--alpha", "2"], "alpha must be"),
        (["--calibration", "absent.yml"], "absent.yml' does not exist"),
    ],
)
def test_bad_rectification_options_are_refused(
    exact_model, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
):
    options = [str(inputs / option) if option.endswith(".yml") else option for option in options]
    assert predict(inputs, tmp_path / "out", *options) == 2
    assert message in error_line(capsys)
    assert exact_model["frames"] == []
