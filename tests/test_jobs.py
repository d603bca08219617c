"""``bidastereo.apps.jobs``: a job is checked before any work, writes what ``predict`` writes, and a
resume after ``kill -9`` restarts where the run stopped, with files equal to an uninterrupted run's
bit for bit, for both values of ``carry_state``.

Runs use the packaged ``bidastereo-compact`` on a synthetic clip of 64x64, with window 5 and
overlap 1 given (windows every 4 frames, whatever the checkpoint recommends).
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bidastereo import StereoVideoModel
from bidastereo.errors import BiDAStereoError
from bidastereo.io import open_stereo
from bidastereo.apps.jobs import (
    MOTION_STATE_FOLDER,
    NetworkSettings,
    OutputOptions,
    PredictionJob,
    restart_segment,
    run_prediction,
)
from bidastereo.inference.schedule import make_schedule, plan
from bidastereo.training.synthetic import SceneOptions, generate_clip, save_clip

FRAMES = 40
#: The windows of every run here: given, so that the frame arithmetic holds for any shipped file.
WINDOWS = NetworkSettings(window=5, overlap=1)


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("clip")
    save_clip(generate_clip(1_000_003, SceneOptions(height=64, width=64, frames=FRAMES)), folder)
    return folder


@pytest.fixture(scope="module")
def compact() -> StereoVideoModel:
    return StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")


def disparity_files(out: Path) -> list[Path]:
    return sorted(path for path in (out / "disparity").glob("*.npy") if not path.name.startswith("."))


def predict_command(clip: Path, out: Path, carry_state: bool, *extra: str) -> list[str]:
    flag = "--carry-state" if carry_state else "--no-carry-state"
    return [
        sys.executable, "-m", "bidastereo", "predict", str(clip / "left"), str(clip / "right"),
        "--checkpoint", "bidastereo-compact", "--out", str(out), "--device", "cpu", "--threads", "1", flag,
        "--window", str(WINDOWS.window), "--overlap", str(WINDOWS.overlap), *extra,
    ]  # fmt: skip


def test_the_restart_is_the_segment_planners_rule():
    schedule = make_schedule("stream", 5, 1)
    steps = plan(schedule, 200)
    segment, first_window = restart_segment(schedule, 200, range(181, 200))
    assert steps[first_window][0].start <= 181 < steps[first_window][0].stop
    assert segment.start == steps[first_window - 2][0].start  # two windows of warm-up
    assert segment.stop == 200 and segment.last
    official = make_schedule("official", 4)
    segment, first_window = restart_segment(official, 30, range(17, 30))
    assert segment.start == plan(official, 30)[first_window][0].start  # independent windows: no warm-up


@pytest.mark.slow
@pytest.mark.parametrize("carry_state", [False, True])
def test_a_killed_run_resumes_where_it_stopped_and_equals_an_uninterrupted_run(
    clip: Path, tmp_path: Path, carry_state: bool
):
    full, killed = tmp_path / "full", tmp_path / "killed"
    whole = subprocess.run(predict_command(clip, full, carry_state), capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr
    process = subprocess.Popen(predict_command(clip, killed, carry_state), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    while len(disparity_files(killed)) < 30:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    kept = len(disparity_files(killed))
    assert kept < FRAMES, "the run ended before it was killed"
    if carry_state:
        assert list((killed / MOTION_STATE_FOLDER).glob("window_*.safetensors"))
    resumed = subprocess.run(
        predict_command(clip, killed, carry_state, "--resume"), capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr
    ran = re.search(r"the network ran on (\d+) frames from frame (\d+)", resumed.stdout)
    assert ran is not None, resumed.stdout
    # The restart is at most three windows' steps (4 frames each here) before the first missing
    # frame: two windows of warm-up before the one that emits it (the segment planner's rule).
    assert 0 < int(ran[2]) <= kept and int(ran[1]) == FRAMES - int(ran[2]) <= FRAMES - kept + 12
    names = [path.name for path in disparity_files(full)]
    assert [path.name for path in disparity_files(killed)] == names and len(names) == FRAMES
    for name in names:
        assert (killed / "disparity" / name).read_bytes() == (full / "disparity" / name).read_bytes(), name


def test_a_frame_range_writes_those_frames_equal_to_the_whole_run(
    clip: Path, compact: StereoVideoModel, tmp_path: Path
):
    job = PredictionJob(clip / "left", clip / "right", tmp_path / "whole", "bidastereo-compact", network=WINDOWS, threads=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        run_prediction(job, compact)
        assert torch.get_num_threads() == 2  # the job's thread count is for the job only
    finally:
        torch.set_num_threads(threads)
    part = PredictionJob(
        clip / "left", clip / "right", tmp_path / "part", "bidastereo-compact", network=WINDOWS, frames=range(21, 29),
        threads=1,
    )
    report = run_prediction(part, compact)
    assert report.frames_written == 8 and report.start > 0 and report.frames_computed < FRAMES
    assert [path.name for path in disparity_files(tmp_path / "part")] == [f"frame_{i:06d}.npy" for i in range(21, 29)]
    for path in disparity_files(tmp_path / "part"):
        assert path.read_bytes() == (tmp_path / "whole" / "disparity" / path.name).read_bytes()


def test_an_online_job_records_its_lookahead_and_resumes_from_the_first_frame(
    clip: Path, compact: StereoVideoModel, tmp_path: Path
):
    """Restarted elsewhere, an online run would compute its first flow pair's encodings in
    another batch than the whole run did: it restarts at frame 0 and rewrites only what is missing."""
    network = NetworkSettings(window=5, schedule="online", lookahead=1, carry_state=True)
    job = PredictionJob(
        clip / "left", clip / "right", tmp_path / "out", "bidastereo-compact", network=network, frames=range(0, 8),
        threads=1,
    )
    run_prediction(job, compact)
    recorded = json.loads((tmp_path / "out" / "predict.json").read_text())
    used = (recorded["schedule"], recorded["lookahead"], recorded["carry_state"], recorded["overlap"])
    assert used == ("online", 1, True, None)
    assert not (tmp_path / "out" / MOTION_STATE_FOLDER).exists()  # nothing to restart from but frame 0
    files = {path.name: path.read_bytes() for path in disparity_files(tmp_path / "out")}
    (tmp_path / "out" / "disparity" / "frame_000005.npy").unlink()
    report = run_prediction(PredictionJob(**{**job.__dict__, "existing": "resume"}), compact)
    assert report.start == 0 and report.files_written == 1
    assert {path.name: path.read_bytes() for path in disparity_files(tmp_path / "out")} == files


def test_a_warm_online_job_records_warm_iters_and_writes_what_predict_computes(
    clip: Path, compact: StereoVideoModel, tmp_path: Path
):
    network = NetworkSettings(window=4, schedule="online", lookahead=1, warm_iters=2)
    job = PredictionJob(
        clip / "left", clip / "right", tmp_path / "out", "bidastereo-compact", network=network, frames=range(0, 6),
        threads=1,
    )
    run_prediction(job, compact)
    recorded = json.loads((tmp_path / "out" / "predict.json").read_text())
    assert (recorded["lookahead"], recorded["warm_iters"]) == (1, 2)
    frames = sorted(disparity_files(tmp_path / "out"))
    # The job reads past its last frame for its lookahead, as a prediction of the whole clip does.
    wanted = compact.predict(open_stereo(clip / "left", clip / "right"), schedule="online", window=4, lookahead=1,
                             warm_iters=2).disparity  # fmt: skip
    for index, path in enumerate(frames):  # the job runs on one thread: other float sums than this process's
        np.testing.assert_allclose(np.load(path), wanted[index].numpy(), atol=1e-4, rtol=0, err_msg=path.name)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"outputs": OutputOptions(formats=("tiff",))}, "unknown disparity format 'tiff'"),
        ({"outputs": OutputOptions(depth=True)}, "need focal"),
        ({"network": NetworkSettings(iters=3)}, "iters must be an even integer >= 2, got 3"),
        ({"network": NetworkSettings(schedule="official", carry_state=True)}, "carry_state=True needs schedule='stream'"),
        pytest.param({"existing": "keep"}, "existing must be", marks=pytest.mark.outside_annotations),
        ({"threads": 0}, "threads must be an integer >= 1"),
        ({"network": NetworkSettings(engine="tensorrt")}, "unknown engine 'tensorrt' (registered: pytorch, onnxruntime)"),
        ({"left": Path("no-such-folder")}, "does not exist"),
    ],
)
def test_everything_is_checked_before_the_model_is_built_or_a_file_written(
    clip: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: dict, message: str
):
    def refuse(*arguments: object, **options: object) -> None:
        raise AssertionError("the model was built before the job was refused")

    monkeypatch.setattr(StereoVideoModel, "from_pretrained", classmethod(refuse))
    fields = {"left": clip / "left", "right": clip / "right", "out": tmp_path / "out", "checkpoint": "bidastereo-compact"}
    job = PredictionJob(**(fields | change))
    with pytest.raises(BiDAStereoError, match=re.escape(message)):
        run_prediction(job)
    assert not (tmp_path / "out").exists()


def test_resume_of_a_complete_folder_computes_nothing(clip: Path, compact: StereoVideoModel, tmp_path: Path):
    job = PredictionJob(clip / "left", clip / "right", tmp_path / "out", "bidastereo-compact", network=WINDOWS, frames=range(0, 4))
    run_prediction(job, compact)
    again = run_prediction(PredictionJob(**{**job.__dict__, "existing": "resume"}), compact)
    assert again.complete and again.frames_computed == 0
    files = {path: path.read_bytes() for path in disparity_files(tmp_path / "out")}
    assert len(files) == 4 and np.load(next(iter(files))).dtype == np.float32


def test_a_carrying_resume_without_the_state_of_the_first_missing_window_starts_from_an_earlier_one(
    clip: Path, compact: StereoVideoModel, tmp_path: Path
):
    """A kill between writing a window's frames and storing the next window's state leaves no
    state for the window that emits the first missing frame: the resume refines from the latest
    window before it with a stored state, and its files are still the uninterrupted run's."""
    network = NetworkSettings(window=WINDOWS.window, overlap=WINDOWS.overlap, carry_state=True)
    whole = PredictionJob(clip / "left", clip / "right", tmp_path / "whole", "bidastereo-compact", network=network, threads=1)
    run_prediction(whole, compact)
    out = tmp_path / "cut"
    shutil.copytree(tmp_path / "whole", out)
    schedule = make_schedule("stream", WINDOWS.window, WINDOWS.overlap)  # windows every 4 frames
    steps = plan(schedule, FRAMES)
    first_missing = 33  # emitted by the window at 32, whose state the "killed" run did not store
    assert steps[8][0].start == 32 and 33 in [steps[8][0].frames[p] for p in steps[8][1]]
    for path in disparity_files(out)[first_missing:]:
        path.unlink()
    for path in (out / MOTION_STATE_FOLDER).glob("window_*.safetensors"):
        if int(path.stem.removeprefix("window_")) >= 32:
            path.unlink()
    assert (out / MOTION_STATE_FOLDER / "window_000028.safetensors").is_file()
    report = run_prediction(PredictionJob(**{**whole.__dict__, "out": out, "existing": "resume"}), compact)
    assert report.start == 28 and report.frames_computed == FRAMES - 28  # refined from the window at 28
    assert report.frames_warmed_up == 8 and report.frames_written == FRAMES - first_missing
    for path in disparity_files(tmp_path / "whole"):
        assert (out / "disparity" / path.name).read_bytes() == path.read_bytes(), path.name
