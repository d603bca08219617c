"""Live input: a video file opened as a camera is read at its frame rate, and frames the model has
no time for are dropped and counted (or all kept with ``drop=False``); ``predict --sbs-camera``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from model_helpers import tiny_model

from bidastereo import StereoVideoModel
from bidastereo.apps import cli
from bidastereo.errors import ReadError
from bidastereo.io import VideoWriter
from bidastereo.apps.jobs import NetworkSettings
from bidastereo.apps.live import LiveJob, LiveStereo, camera_source, run_live
from bidastereo.inference.online import OnlineStream

FRAMES, FPS, HEIGHT, WIDTH = 30, 100.0, 40, 48


@pytest.fixture(scope="module")
def side_by_side(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """30 frames at 100 frames/s of a texture moving left, 4 px of disparity, left | right in each frame."""
    generator = np.random.default_rng(3)
    texture = generator.integers(0, 256, (HEIGHT, WIDTH + FRAMES + 8, 3), dtype=np.uint8)
    path = tmp_path_factory.mktemp("live") / "sbs.mp4"
    with VideoWriter(path, FPS) as video:
        for t in range(FRAMES):
            video.write(np.concatenate([texture[:, t : t + WIDTH], texture[:, 4 + t : 4 + t + WIDTH]], axis=1))
    return path


def test_two_cameras_are_paired_frame_by_frame(side_by_side: Path, tmp_path: Path):
    views = {"left": [], "right": []}
    for pair in LiveStereo(str(side_by_side), drop=False):
        views["left"].append(pair.left)
        views["right"].append(pair.right)
    for name, images in views.items():
        with VideoWriter(tmp_path / f"{name}.mp4", FPS) as video:
            for image in images:
                video.write(image)
    pairs = list(LiveStereo(str(tmp_path / "left.mp4"), str(tmp_path / "right.mp4"), drop=False))
    assert [pair.number for pair in pairs] == list(range(FRAMES))
    # Each view re-encoded once more: the pairs are the side-by-side video's, up to the codec's loss.
    for pair, left, right in zip(pairs, views["left"], views["right"]):
        assert np.abs(pair.left.astype(int) - left).mean() < 8 and np.abs(pair.right.astype(int) - right).mean() < 8


def test_a_video_file_is_read_at_its_frame_rate(side_by_side: Path):
    pairs = list(LiveStereo(str(side_by_side), drop=False))
    assert [pair.number for pair in pairs] == list(range(FRAMES))
    assert pairs[0].left.shape == pairs[0].right.shape == (HEIGHT, WIDTH, 3)
    assert pairs[-1].captured - pairs[0].captured >= 0.95 * (FRAMES - 1) / FPS


@pytest.fixture
def slow_pushes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every push takes at least 30 ms: three frames' time of the 100 frames/s video."""
    push = OnlineStream.push

    def slow(self, left, right):
        time.sleep(0.03)
        return push(self, left, right)

    monkeypatch.setattr(OnlineStream, "push", slow)


def live_job(source: Path, out: Path, **options) -> LiveJob:
    network = NetworkSettings(iters=2, window=3, lookahead=1, flow="dis")
    return LiveJob(str(source), None, out, __file__, network=network, **options)


def test_frames_the_model_has_no_time_for_are_dropped_and_counted(side_by_side: Path, tmp_path: Path, slow_pushes):
    report = run_live(live_job(side_by_side, tmp_path / "out"), model=tiny_model())
    written = sorted(int(path.stem.removeprefix("frame_")) for path in (tmp_path / "out" / "disparity").glob("*.npy"))
    assert report.frames_captured == FRAMES and report.frames_dropped > 0
    assert report.frames_written + report.frames_dropped == FRAMES == len(written) + report.frames_dropped
    assert written[-1] == FRAMES - 1  # the newest frame is never the one dropped
    assert np.load(tmp_path / "out" / "disparity" / f"frame_{written[0]:06d}.npy").shape == (HEIGHT, WIDTH)
    assert len(report.latencies) == report.frames_written and min(report.latencies) >= 0.03
    assert json.loads((tmp_path / "out" / "predict.json").read_text())["lookahead"] == 1


def test_without_dropping_every_frame_waits_and_the_latency_grows(side_by_side: Path, tmp_path: Path, slow_pushes):
    report = run_live(live_job(side_by_side, tmp_path / "out", drop=False), model=tiny_model())
    assert (report.frames_captured, report.frames_dropped, report.frames_written) == (FRAMES, 0, FRAMES)
    assert report.latencies[-1] > report.latencies[0] + 0.2  # 30 pushes of 30 ms against 0.3 s of video
    assert "latency (capture to disparity): median" in report.latency_line()


def test_max_frames_stops_the_run(side_by_side: Path, tmp_path: Path):
    report = run_live(live_job(side_by_side, tmp_path / "out", drop=False, max_frames=4), model=tiny_model())
    assert report.frames_written == 4


def test_predict_reads_a_side_by_side_camera(side_by_side: Path, tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(lambda cls, *a, **k: tiny_model()))
    out = tmp_path / "out"
    arguments = ["predict", "--sbs-camera", str(side_by_side), "--checkpoint", __file__, "--out", str(out),
                 "--iters", "2", "--window", "3", "--lookahead", "2", "--flow", "dis", "--threads", "1",
                 "--warm-iters", "2"]  # fmt: skip
    assert cli.main(arguments) == 0
    summary = capsys.readouterr().out
    assert "captured" in summary and "dropped" in summary and "latency (capture to disparity): median" in summary
    assert "lookahead 2 frames" in summary
    assert json.loads((out / "predict.json").read_text())["warm_iters"] == 2


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--left-camera", "0"], "two cameras need both --left-camera and --right-camera"),
        (["--sbs-camera", "0", "--left-camera", "1"], "pass --sbs-camera alone"),
        (["left/", "--sbs-camera", "0"], "pass either input files"),
        (["--sbs-camera", "0", "--resume"], "--resume apply to input files, not to live cameras"),
        (["--sbs-camera", "0", "--schedule", "stream"], "live input runs the 'online' schedule, got schedule 'stream'"),
        ([], "predict needs LEFT"),
    ],
)
def test_predict_refuses_bad_live_options(extra, message, tmp_path: Path, capsys):
    status = cli.main(["predict", *extra, "--checkpoint", __file__, "--out", str(tmp_path / "out")])
    assert status == 2 and message in capsys.readouterr().err


def test_a_source_that_cannot_be_opened_is_named(tmp_path: Path):
    with pytest.raises(ReadError, match="cannot open side-by-side camera '.*missing.mp4'"):
        LiveStereo(str(tmp_path / "missing.mp4"))


def test_camera_sources():
    assert camera_source("0") == 0 and camera_source("12") == 12
    assert camera_source("rtsp://camera/stream") == "rtsp://camera/stream" and camera_source("a.mp4") == "a.mp4"
