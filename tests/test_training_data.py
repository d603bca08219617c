"""Training clips of the generalization recipe: scale-and-crop, augmentations, reproducibility,
and exporting a stretch of an unfinished run."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from model_helpers import tiny_config

from bidastereo.apps import cli
from bidastereo.errors import InputError
from bidastereo.training import (
    COMPACT_GENERAL_RECIPE,
    COMPACT_GENERAL_STREAM_2_RECIPE,
    COMPACT_GENERAL_STREAM_3_RECIPE,
    COMPACT_GENERAL_STREAM_RECIPE,
    Recipe,
    SyntheticClips,
)
from bidastereo.weights import read_trained_metadata
from test_synthetic import _warp_right_to_left

SMALL = replace(COMPACT_GENERAL_RECIPE, height=64, width=96, frames=2, init=None)


def test_clips_are_the_crop_size_and_a_pure_function_of_step_and_index():
    data = SyntheticClips(SMALL)
    first, again, other = data.clip(3, 0), data.clip(3, 0), data.clip(3, 1)
    assert first.left.shape == first.right.shape == (2, 64, 96, 3) and first.disparity.shape == (2, 64, 96)
    for name in ("left", "right", "disparity"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.disparity, other.disparity)
    batch = data.batch(3)
    assert batch.left.shape == (SMALL.batch_size, 2, 3, 64, 96)


def test_scaled_and_cropped_clips_keep_their_ground_truth():
    # Without the pixel augmentations, the cropped right view warped by the cropped disparity
    # gives back the cropped left view: the crop is the same window of both views and the map.
    recipe = replace(SMALL, augment={"render_scale": (1.5, 2.0)}, scene={**SMALL.scene, "photometric": False, "noise": 0.0})
    data = SyntheticClips(recipe)
    for step in range(3):
        clip = data.clip(step, 0)
        inside = np.arange(96)[None, :] - clip.disparity[0] - 1 >= 0
        error, shifted = (
            np.abs(_warp_right_to_left(clip.right[0], clip.disparity[0] + offset) - clip.left[0]).mean(-1)[inside]
            for offset in (0.0, 1.0)
        )
        assert np.median(error) < 2.0 and np.median(error) < 0.5 * np.median(shifted)


@pytest.mark.parametrize(
    "recipe, curved", [(COMPACT_GENERAL_STREAM_2_RECIPE, 0.5), (COMPACT_GENERAL_STREAM_3_RECIPE, 0.2)]
)
def test_the_later_stream_stretches_draw_curved_surfaces_from_a_committed_file(recipe: Recipe, curved: float):
    # Their init is a file in the repository (the first stretch's fp16 weights), not a run folder
    # a fresh clone lacks; a share of their surfaces is curved, with the ground truth still exact.
    root = Path(__file__).resolve().parents[1]
    assert read_trained_metadata(root / recipe.init).metadata["recipe"]["seed"] == COMPACT_GENERAL_STREAM_RECIPE.seed
    assert recipe.scene["curved"] == curved and recipe.stream_training
    small = replace(recipe, height=64, width=96, frames=2, overlap=1, init=None, augment={},
                    scene={**recipe.scene, "photometric": False, "noise": 0.0, "curved": 1.0})
    clip = SyntheticClips(small).clip(0, 0)
    visible = np.arange(96)[None, :] - clip.disparity[0] - 1 >= 0
    error = np.abs(_warp_right_to_left(clip.right[0], clip.disparity[0]) - clip.left[0]).mean(-1)[visible]
    assert np.median(error) < 2.0


def test_the_recipe_draws_larger_disparities_than_0_2_0():
    largest = max(float(SyntheticClips(replace(SMALL, height=128, width=160)).clip(s, 0).disparity.max()) for s in range(6))
    assert largest > 40


@pytest.mark.parametrize(
    "augment, message",
    [({"spin": 1.0}, "unknown augment options"), ({"blur": 2.0}, "blur"), ({"render_scale": [0.5, 1.0]}, "render_scale")],
)
def test_bad_augment_options_fail_when_the_recipe_is_made(augment, message):
    with pytest.raises(InputError, match=message):
        Recipe(augment=augment)


def test_recipe_json_round_trip_keeps_the_augment_options(tmp_path):
    # recipe.json stores tuples as lists; a recipe read back is the same recipe.
    text = json.dumps(COMPACT_GENERAL_RECIPE.__dict__)
    again = Recipe(**json.loads(text))
    assert again.augment_options() == COMPACT_GENERAL_RECIPE.augment_options()


@pytest.mark.slow
def test_export_now_writes_the_weights_of_an_unfinished_run(tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config().to_dict()))
    common = ["train", str(tmp_path / "run"), "--config", str(config), "--frames", "2", "--size", "64x64", "--iters", "2",
              "--precision", "fp32", "--validate-every", "50", "--checkpoint-every", "1", "--no-progress"]
    assert cli.main([*common, "--steps", "2"]) == 0
    out = tmp_path / "stretch.safetensors"
    # Same recipe, more steps: a different run; so stretch exports use the same --steps.
    assert cli.main([*common, "--steps", "2", "--export", str(out), "--export-now"]) == 0
    assert read_trained_metadata(out).metadata["steps_done"] == 2
    assert cli.main([*common, "--steps", "2", "--export-now"]) == 2
    assert "--export-now needs --export" in capsys.readouterr().err


def test_resume_drops_a_log_line_cut_short_by_a_kill(tmp_path):
    from bidastereo.training.loop import _truncate_log

    log = tmp_path / "train.log"
    log.write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n{"step": 3, "lo')
    _truncate_log(log, 2)
    assert log.read_text() == '{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n'
