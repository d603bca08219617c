"""``bidastereo synth`` and ``bidastereo train``: the offline path a newcomer takes, end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from model_helpers import tiny_config

from bidastereo import StereoVideoModel
from bidastereo.apps import cli
from bidastereo.io import open_stereo, read_npy_disparity
from bidastereo.training.synthetic import SceneOptions, generate_clip
from bidastereo.training import COMPACT_RECIPE, Recipe
from bidastereo.weights import read_trained_metadata

pytestmark = pytest.mark.slow  # trains through the command line


def test_synth_writes_the_clip_of_its_seed(tmp_path, capsys):
    assert cli.main(["synth", str(tmp_path / "demo"), "--frames", "3", "--size", "64x96", "--seed", "4"]) == 0
    expected = generate_clip(4, SceneOptions(height=64, width=96, frames=3))
    pairs = list(open_stereo(tmp_path / "demo" / "left", tmp_path / "demo" / "right"))
    assert np.array_equal(np.stack([p[0] for p in pairs]), expected.left)
    assert np.array_equal(read_npy_disparity(tmp_path / "demo" / "disparity" / "frame_000002.npy"), expected.disparity[2])
    assert "3 frames of 96x64" in capsys.readouterr().out


def test_synth_refuses_to_overwrite(tmp_path, capsys):
    assert cli.main(["synth", str(tmp_path), "--frames", "2", "--size", "32x32"]) == 0
    assert cli.main(["synth", str(tmp_path), "--frames", "2", "--size", "32x32", "--seed", "1"]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["synth", str(tmp_path), "--frames", "2", "--size", "32x32", "--seed", "1", "--overwrite"]) == 0


def test_train_then_predict_with_the_exported_weights(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config().to_dict()))
    out = tmp_path / "tiny.safetensors"
    arguments = [
        "train", str(tmp_path / "run"), "--config", str(config), "--steps", "3", "--frames", "2", "--size", "64x64",
        "--iters", "2", "--precision", "fp32", "--validate-every", "3", "--no-progress", "--export", str(out),
        "--temporal-weight", "0.5", "--edge-weight", "1",
    ]
    assert cli.main(arguments) == 0
    assert "step 3 of 3" in capsys.readouterr().out
    metadata = read_trained_metadata(out)
    assert metadata.flow == "dis" and metadata.recommended["iters"] == 2
    assert metadata.metadata["steps_done"] == 3 and metadata.metadata["recipe"]["steps"] == 3
    assert metadata.metadata["recipe"]["temporal_weight"] == 0.5 and metadata.metadata["recipe"]["edge_weight"] == 1
    # Running it again finds the run complete: nothing more is trained; the export is refused, not replaced.
    assert cli.main(arguments) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["synth", str(tmp_path / "clip"), "--frames", "2", "--size", "64x64"]) == 0
    model = StereoVideoModel.from_pretrained(out, device="cpu")
    result = model.predict(*(np.stack(x) for x in zip(*open_stereo(tmp_path / "clip" / "left", tmp_path / "clip" / "right"))))
    assert result.settings["iters"] == 2 and result.disparity.shape == (2, 64, 64)


def test_train_defaults_are_the_shipped_recipe():
    arguments = cli.build_parser().parse_args(["train", "runs/compact"])
    changes = {name: getattr(arguments, name) for name in cli.RECIPE_OPTIONS if getattr(arguments, name) is not None}
    assert changes == {} and arguments.size is None and arguments.recipe == "compact"
    assert COMPACT_RECIPE.config == "compact" and COMPACT_RECIPE != Recipe()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--size", "60x64"], "multiples of 32"),
        (["--precision", "fp16"], "fp16"),
        (["--data", "/nonexistent/folder"], "no sequence folders"),
        (["--temporal-weight", "-1"], "expected a number >= 0"),
    ],
)
def test_train_bad_options_fail_before_any_step(tmp_path, capsys, extra, message):
    assert cli.main(["train", str(tmp_path / "run"), "--steps", "2", "--no-progress", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


# A `bidastereo train` process that SIGKILLs itself when it is about to run step KILL_AT + 1:
# step KILL_AT is logged, the last checkpoint (and best.pt) is that of step KILL_AT - 1.
_KILLED_TRAIN = """
import os, signal, sys
from bidastereo.apps import cli
from bidastereo.training import Trainer

original = Trainer.step


def step(self):
    if self.state.step == int(os.environ["KILL_AT"]):
        os.kill(os.getpid(), signal.SIGKILL)
    return original(self)


Trainer.step = step
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_train_resumed_after_a_sigkill_between_checkpoints_equals_an_uninterrupted_run(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    import torch

    from bidastereo.training import BEST_NAME, CHECKPOINT_NAME, LOG_NAME

    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config().to_dict()))
    options = [
        "--config", str(config), "--steps", "6", "--frames", "2", "--size", "64x64", "--iters", "2",
        "--precision", "fp32", "--validate-every", "2", "--checkpoint-every", "2", "--threads", "1", "--no-progress",
    ]

    def train(run, script=None, kill_at=None):
        command = [sys.executable, "-c", script] if script else [sys.executable, "-m", "bidastereo"]
        environment = {**os.environ, "KILL_AT": str(kill_at)}
        return subprocess.run([*command, "train", str(run), *options], capture_output=True, text=True, env=environment)

    whole, split = tmp_path / "whole", tmp_path / "split"
    assert train(whole).returncode == 0
    killed = train(split, _KILLED_TRAIN, kill_at=3)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    log = [json.loads(line) for line in (split / LOG_NAME).read_text().splitlines()]
    assert [record["step"] for record in log] == [1, 2, 3]  # step 3 was logged, never checkpointed
    assert torch.load(split / CHECKPOINT_NAME, weights_only=False)["step"] == 2

    resumed = train(split)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr and "at step 2 of 6" in resumed.stderr
    # The log holds every step once (step 3 of the killed session was dropped and redone), and
    # every record but the wall-clock time equals the uninterrupted run's.
    records = {name: [json.loads(line) for line in (run / LOG_NAME).read_text().splitlines()] for name, run in
               (("whole", whole), ("split", split))}
    assert [record["step"] for record in records["split"]] == [1, 2, 3, 4, 5, 6]
    for expected, actual in zip(records["whole"], records["split"], strict=True):
        expected.pop("seconds"), actual.pop("seconds")
        assert actual == expected
    # Bit for bit: the final weights, optimiser state and the best validation weights.
    expected, actual = (torch.load(run / CHECKPOINT_NAME, weights_only=False) for run in (whole, split))
    assert actual["step"] == expected["step"] == 6
    assert actual["best_validation_epe"] == expected["best_validation_epe"]
    assert all(torch.equal(expected["network"][k], actual["network"][k]) for k in expected["network"])
    for index, state in expected["optimizer"]["state"].items():
        assert all(torch.equal(value, actual["optimizer"]["state"][index][name]) for name, value in state.items())
    expected_best, actual_best = (torch.load(run / BEST_NAME, weights_only=True) for run in (whole, split))
    assert expected_best.keys() == actual_best.keys()
    assert all(torch.equal(expected_best[k], actual_best[k]) for k in expected_best)
