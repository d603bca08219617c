"""``bidastereo.apps.distributed`` without a cluster: importing it without Ray, manifests, and the
segment plan that makes a long video split across workers equal one sequential run.

The tests that run a Ray cluster are in ``test_distributed_ray.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from model_helpers import random_clip, tiny_model

from bidastereo.apps import cli
from bidastereo.apps.distributed import Job, Segment, plan_segments, read_manifest
from bidastereo.errors import InputError, ReadError
from bidastereo.io import StereoFrameFolders, write_rgb_png
from bidastereo.apps.jobs import NetworkSettings, PredictionJob
from bidastereo.inference.schedule import make_schedule, plan

#: Runs Python with ``ray`` unimportable, as in an installation without the extra.
WITHOUT_RAY = "import sys; sys.modules['ray'] = None\n"


def run_python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)


# --------------------------------------------------------------------------------- without Ray
def test_the_library_and_its_cli_do_not_import_ray():
    result = run_python(
        "import sys, bidastereo, bidastereo.apps.cli, bidastereo.apps.distributed\n"
        "assert 'ray' not in sys.modules, 'ray was imported'\n"
    )
    assert result.returncode == 0, result.stderr


NOT_INSTALLED = (
    'bidastereo.apps.distributed runs on Ray, which is not installed: pip install ".[ray]" in a checkout of bidastereo '
    "(the ray extra)"
)


def test_running_without_ray_is_one_clear_error(tmp_path: Path):
    manifest = tmp_path / "jobs.csv"
    manifest.write_text("left,right,out\nsbs.mp4,,out\n")
    result = run_python(
        WITHOUT_RAY + "from bidastereo.apps import cli\n"
        f"raise SystemExit(cli.main(['predict-many', {str(manifest)!r}, '--checkpoint', 'bidastereo-compact']))\n"
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"bidastereo: error: {NOT_INSTALLED}"]
    api = run_python(
        WITHOUT_RAY + "from pathlib import Path\nfrom bidastereo.apps.distributed import Job, predict_many\n"
        "predict_many([Job(Path('l'), Path('r'), Path('o'))], 'bidastereo-compact')\n"
    )
    assert f"RayNotInstalledError: {NOT_INSTALLED}" in api.stderr


def test_options_are_checked_before_any_cluster_starts():
    with pytest.raises(InputError, match="depth and point clouds need focal"):
        from bidastereo.apps.distributed import predict_many

        predict_many([Job(Path("l"), Path("r"), Path("o"))], "bidastereo-compact", depth=True)
    with pytest.raises(InputError, match="iters must be an even integer >= 2, got 3"):
        predict_many([Job(Path("l"), Path("r"), Path("o"))], "bidastereo-compact", iters=3)
    with pytest.raises(InputError, match="unknown disparity format 'tiff'"):
        predict_many([Job(Path("l"), Path("r"), Path("o"))], "bidastereo-compact", formats="npy,tiff")
    with pytest.raises(InputError, match="one viz.mp4 cannot be written"):
        predict_many([Job(Path("l"), Path("r"), Path("o"))], "bidastereo-compact", viz=["mp4"], segment_frames=10)
    with pytest.raises(InputError, match="needs OutputOptions.viz_max") as error:
        predict_many([Job(Path("l"), Path("r"), Path("o"))], "bidastereo-compact", viz="png", segment_frames=10)
    assert "--viz png needs --viz-max" in error.value.cli_hint


# --------------------------------------------------------------------------------- manifests
def test_csv_and_json_manifests_give_the_same_jobs(tmp_path: Path):
    (tmp_path / "lists").mkdir()
    csv_manifest = tmp_path / "lists" / "jobs.csv"
    csv_manifest.write_text("left,right,out\nscene/left,scene/right,out/scene\n\n/videos/sbs.mp4,,/results/sbs\n")
    json_manifest = tmp_path / "lists" / "jobs.json"
    json_manifest.write_text(
        json.dumps(
            [
                {"out": "out/scene", "left": "scene/left", "right": "scene/right"},
                {"left": "/videos/sbs.mp4", "right": None, "out": "/results/sbs"},
            ]
        )
    )
    folder = (tmp_path / "lists").resolve()
    expected = [
        Job(folder / "scene/left", folder / "scene/right", folder / "out/scene"),
        Job(Path("/videos/sbs.mp4"), None, Path("/results/sbs")),
    ]
    assert read_manifest(csv_manifest) == expected
    assert read_manifest(json_manifest) == expected
    reordered = tmp_path / "lists" / "reordered.csv"
    reordered.write_text("out,left,right\nout/scene,scene/left,scene/right\n")
    assert read_manifest(reordered) == expected[:1]


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("jobs.csv", "left,out\na,b\n", "line 1: the header must name the columns left,right,out, got 'left,out'"),
        ("jobs.csv", "left,right,out\na,b,c\nd,e\n", "line 3: 2 fields, the header has 3"),
        ("jobs.csv", "left,right,out\na,b,c\n,e,f\n", "line 3: 'left' is empty"),
        ("jobs.csv", "left,right,out\na,b,\n", "line 2: 'out' is empty"),
        ("jobs.csv", "left,right,out\na,b,same\nc,d,same\n", "line 3: 'out' is '"),
        ("jobs.csv", "left,right,out\n", "lists no jobs"),
        ("jobs.json", '[{"left": "a", "out": "b"}, {"left": 3, "out": "c"}]', "item 2: 'left' must be a path"),
        ("jobs.json", '[{"left": "a", "out": "b", "rigth": "c"}]', "item 1: unknown key 'rigth'"),
        ("jobs.json", '[{"left": "a"}]', "item 1: 'out' is empty"),
        ("jobs.json", '{"left": "a", "out": "b"}', "must hold a JSON list of objects"),
        ("jobs.json", "[{", "is not valid JSON"),
    ],
)
def test_malformed_manifest_is_one_error_naming_row_and_field(tmp_path: Path, name: str, text: str, message: str):
    manifest = tmp_path / name
    manifest.write_text(text)
    with pytest.raises(InputError) as raised:
        read_manifest(manifest)
    assert str(raised.value).startswith(f"manifest '{manifest}'") and message in str(raised.value)


def test_malformed_manifest_on_the_command_line_is_one_line_and_status_2(tmp_path: Path, capsys):
    manifest = tmp_path / "jobs.csv"
    manifest.write_text("left,right,out\na,b,\n")
    assert cli.main(["predict-many", str(manifest), "--checkpoint", "bidastereo-compact"]) == 2
    assert capsys.readouterr().err == f"bidastereo: error: manifest '{manifest}' line 2: 'out' is empty\n"
    with pytest.raises(ReadError, match="does not exist"):
        read_manifest(tmp_path / "missing.csv")


# --------------------------------------------------------------------------------- segments
SCHEDULES = [("stream", 4, 1), ("stream", 5, 2), ("stream", 20, 4), ("stream", 6, 0), ("official", 4, None), ("official", 6, None)]


@pytest.mark.parametrize(("name", "window", "overlap"), SCHEDULES)
@pytest.mark.parametrize("total", [7, 23, 61, 100])
@pytest.mark.parametrize("segment_frames", [1, 9, 30])
def test_segments_write_every_frame_once_from_windows_of_the_sequential_run(
    name: str, window: int, overlap: int | None, total: int, segment_frames: int
):
    schedule = make_schedule(name, window, overlap)
    steps = plan(schedule, total)
    segments = plan_segments(schedule, total, segment_frames)
    written = [frame for segment in segments for frame in segment.written]
    assert written == list(range(total))
    assert [segment.last for segment in segments] == [False] * (len(segments) - 1) + [True]
    emitted_by = {window.frames[slot]: window.frames for window, emitted in steps for slot in emitted}
    for segment in segments:
        assert segment.start <= segment.written.start and segment.written.stop <= segment.stop <= total
        assert segment.start in {window.start for window, _ in steps}  # on the sequential run's grid
        for part_window, emitted in plan(schedule, segment.stop - segment.start):
            frames = tuple(frame + segment.start for frame in part_window.frames)
            for slot in emitted:
                if frames[slot] in segment.written:
                    assert frames == emitted_by[frames[slot]]
    if len(segments) > 1:
        assert min(len(segment.written) for segment in segments) >= segment_frames / 2


@pytest.mark.parametrize(
    ("name", "window", "overlap", "flow"),
    [("stream", 5, 1, "dis"), ("stream", 9, 3, "raft"), ("official", 4, None, "dis")],
)
@pytest.mark.slow
def test_segments_equal_the_unsplit_carry_free_run_bit_for_bit(name: str, window: int, overlap: int | None, flow: str):
    model = tiny_model()
    left, right = random_clip(frames=30, height=40, width=48, seed=3)
    settings = {"iters": 2, "window": window, "overlap": overlap, "schedule": name, "flow": flow, "carry_state": False}
    whole = dict(model.stream(left, right, **settings))
    segments = plan_segments(make_schedule(name, window, overlap), 30, 8)
    assert len(segments) >= 3
    for segment in segments:
        part = dict(model.stream(left[segment.start : segment.stop], right[segment.start : segment.stop], **settings))
        for frame in segment.written:
            assert torch.equal(part[frame - segment.start], whole[frame]), (segment, frame)


def test_a_segment_whose_input_is_shorter_or_longer_than_planned_is_refused(tmp_path: Path):
    from bidastereo.apps.jobs import _pairs_of as _segment_pairs

    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir()
    right.mkdir()
    image = torch.zeros(8, 8, 3, dtype=torch.uint8).numpy()
    for index in range(6):
        write_rgb_png(left / f"{index}.png", image)
        write_rgb_png(right / f"{index}.png", image)
    reader = StereoFrameFolders(left, right)
    assert len(list(_segment_pairs(reader, Segment(2, 6, range(3, 6), last=True), (8, 8)))) == 4
    with pytest.raises(InputError, match="the input ended after 6 frames"):
        list(_segment_pairs(reader, Segment(4, 8, range(5, 7), last=False), (8, 8)))
    with pytest.raises(InputError, match="more frames than the 5 of its header"):
        list(_segment_pairs(reader, Segment(2, 5, range(3, 5), last=True), (8, 8)))


def test_predict_json_records_segments_only_where_they_change_the_values():
    """Segments restart a carried motion state; with carry_state off they change nothing."""
    from bidastereo.apps.distributed import _extra_settings
    from bidastereo.apps.jobs import NetworkSettings, PredictionJob

    job = PredictionJob(Path("left"), Path("right"), Path("out"), "bidastereo-compact")
    assert _extra_settings(job, 500) == {}  # bidastereo-compact recommends carry_state=False
    carried = PredictionJob(
        Path("left"), Path("right"), Path("out"), "bidastereo-compact", network=NetworkSettings(carry_state=True)
    )
    assert _extra_settings(carried, 500) == {"segment_frames": 500}
    assert _extra_settings(carried, None) == {}


# --------------------------------------------------------------------------------- GPUs
def gpu_job(device: str | None) -> PredictionJob:
    return PredictionJob("l", "r", "o", "bidastereo-compact", network=NetworkSettings(device=device))


class FakeCluster:
    """What ``_workers_that_fit`` reads of Ray: the cluster's resources."""

    def __init__(self, resources: dict[str, float]) -> None:
        self.resources = resources

    def cluster_resources(self) -> dict[str, float]:
        return self.resources


def test_workers_hold_a_gpu_each_by_default_where_the_cluster_has_gpus():
    from bidastereo.apps.distributed import _gpus_per_task, _workers_that_fit

    gpus, cpus = {"CPU": 16.0, "GPU": 2.0}, {"CPU": 16.0}
    assert _gpus_per_task(None, [gpu_job(None)], gpus) == 1.0
    assert _gpus_per_task(None, [gpu_job("cuda:0")], gpus) == 1.0
    assert _gpus_per_task(None, [gpu_job(None)], cpus) == 0.0
    assert _gpus_per_task(None, [gpu_job("cpu")], gpus) == 0.0  # no job can use them
    assert _gpus_per_task(0.5, [gpu_job(None)], gpus) == 0.5
    assert _workers_that_fit(FakeCluster(gpus), 1.0, _gpus_per_task(None, [gpu_job(None)], gpus)) == 2
    with pytest.raises(InputError, match="a job asks for device 'cuda', but the workers would hold no GPU: give them"):
        _gpus_per_task(0.0, [gpu_job(None), gpu_job("cuda")], gpus)
    with pytest.raises(InputError, match="would hold no GPU: the cluster has none"):
        _gpus_per_task(None, [gpu_job("cuda")], cpus)


def test_a_worker_runs_on_its_own_gpu_never_on_one_it_does_not_hold(monkeypatch: pytest.MonkeyPatch):
    from bidastereo.apps import distributed
    from bidastereo.apps.distributed import _device_on_worker, _PredictionWorker

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert _device_on_worker(None, [3]) == "cuda"  # Ray shows the worker its GPU 3 as cuda:0
    assert _device_on_worker(None, []) == "cpu"  # GPUs visible to a worker that holds none (Ray's announced change)
    assert _device_on_worker("cpu", [0]) == "cpu"
    with pytest.raises(InputError, match="the job asks for device 'cuda:1', but its Ray worker holds no GPU"):
        _device_on_worker("cuda:1", [])
    monkeypatch.setattr(distributed, "_import_ray", lambda: type("Ray", (), {"get_gpu_ids": staticmethod(lambda: [])}))
    assert _PredictionWorker._here(gpu_job(None)).network.device == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert _device_on_worker(None, []) is None  # the default: MPS or the CPU
    with pytest.raises(InputError, match="this Ray worker holds GPU 0, but PyTorch sees no CUDA device"):
        _device_on_worker(None, [0])


def test_gpus_per_task_is_auto_on_the_command_line_and_the_summary_names_each_jobs_device():
    from bidastereo.apps.distributed import JobResult, summary_table

    parser = cli.build_parser()
    common = ["predict-many", "jobs.csv", "--checkpoint", "bidastereo-compact"]
    assert parser.parse_args(common).gpus_per_task is None
    assert parser.parse_args([*common, "--gpus-per-task", "auto"]).gpus_per_task is None
    assert parser.parse_args([*common, "--gpus-per-task", "0.5"]).gpus_per_task == 0.5
    with pytest.raises(SystemExit):
        parser.parse_args([*common, "--gpus-per-task", "many"])
    results = [
        JobResult(gpu_job(None), frames=5, devices=("cuda",), threads=(2,)),
        JobResult(gpu_job(None), status="failed", error="bad"),
    ]
    table = summary_table(results)
    assert table.splitlines()[:3] == [
        "job   frames   seconds  device  threads  status",
        "o          5       0.0  cuda          2  done",
        "o          0       0.0  -             -  failed: bad",
    ]
    hinted = JobResult(gpu_job(None), status="failed", error='pass existing="overwrite"', cli_hint="--overwrite")
    assert summary_table([hinted]).splitlines()[1].endswith('failed: pass existing="overwrite"')
    assert summary_table([hinted], cli_hints=True).splitlines()[1].endswith(
        'failed: pass existing="overwrite" (on the command line: --overwrite)'
    )
