"""The inference plan: settings resolved and checked once, taken by predict, stream and online as
they are, and recorded by jobs and live runs from that one object."""

from __future__ import annotations

import json

import pytest
import torch
from model_helpers import random_clip, tiny_model

from bidastereo.errors import InputError
from bidastereo.inference.plan import InferencePlan


def test_a_plan_runs_exactly_the_settings_it_was_resolved_from():
    model = tiny_model()
    left, right = random_clip(frames=5)
    plan = InferencePlan.resolve(model.recommended, iters=2, window=3, overlap=1, flow="dis")
    given = model.predict(left, right, iters=2, window=3, overlap=1, flow="dis")
    planned = model.predict(left, right, plan=plan)
    assert torch.equal(given.disparity, planned.disparity) and given.settings == planned.settings
    streamed = torch.stack([disparity for _, disparity in model.stream(left, right, plan=plan)])
    assert torch.equal(streamed, given.disparity)


def test_an_online_plan_is_what_online_runs():
    model = tiny_model()
    left, right = random_clip(frames=4)
    plan = InferencePlan.resolve(model.recommended, iters=2, schedule="online", window=3, lookahead=1, flow="dis")
    live = model.online(plan=plan)
    pushed = [disparity for frame in range(4) for _, disparity in live.push(left[frame], right[frame])]
    pushed += [disparity for _, disparity in live.close()]
    offline = model.predict(left, right, iters=2, schedule="online", window=3, lookahead=1, flow="dis")
    assert torch.equal(torch.stack(pushed), offline.disparity)
    with pytest.raises(InputError, match="'online' schedule; this plan's is 'stream'"):
        model.online(plan=InferencePlan.resolve(model.recommended, iters=2))


def test_a_plan_and_loose_settings_are_refused_together():
    model = tiny_model()
    left, right = random_clip(frames=3)
    plan = InferencePlan.resolve(model.recommended, iters=2, window=3)
    with pytest.raises(InputError, match="plan= holds every setting; iters, precision cannot be given with it"):
        model.predict(left, right, plan=plan, iters=4, precision="bf16")
    with pytest.raises(InputError, match="the plan is for engine='onnxruntime', but this model runs engine='pytorch'"):
        model.predict(left, right, plan=InferencePlan.resolve(model.recommended, iters=2, engine="onnxruntime"))


@pytest.mark.outside_annotations
def test_a_plan_that_is_not_one_is_refused():
    left, right = random_clip(frames=3)
    with pytest.raises(InputError, match="plan must be a bidastereo.inference.plan.InferencePlan, got a dict"):
        tiny_model().predict(left, right, plan={"iters": 2})


def test_resolving_checks_every_setting_once():
    with pytest.raises(InputError, match="iters must be an even integer"):
        InferencePlan.resolve({}, iters=3)
    with pytest.raises(InputError, match="warm_iters needs engine='pytorch'"):
        InferencePlan.resolve({}, schedule="online", warm_iters=2, engine="onnxruntime")
    recommended = InferencePlan.resolve({"iters": 6, "window": 8})
    assert (recommended.iters, recommended.schedule.window_size) == (6, 8)


def test_the_record_is_what_predict_json_holds(tmp_path):
    """A job's predict.json takes its settings from the plan's record (one place for jobs and live runs)."""
    from bidastereo.apps.jobs import NetworkSettings, PredictionJob, prepare_prediction
    from bidastereo.training.synthetic import SceneOptions, generate_clip, save_clip

    save_clip(generate_clip(0, SceneOptions(height=64, width=64, frames=3)), tmp_path / "clip")
    job = PredictionJob(
        tmp_path / "clip" / "left", tmp_path / "clip" / "right", tmp_path / "out", "bidastereo-compact",
        network=NetworkSettings(iters=2, window=3, schedule="online", lookahead=0, flow="dis"),
    )  # fmt: skip
    prepared = prepare_prediction(job)
    record = prepared.plan.record()
    assert record == {
        "iters": 2, "window": 3, "overlap": None, "carry_state": False, "schedule": "online", "flow": "dis",
        "precision": "fp32", "lookahead": 0, "warm_iters": 0,
    }  # fmt: skip
    written = prepared.writer.settings
    assert {key: written[key] for key in record} == record and prepared.settings == record
    assert json.loads(json.dumps(written)) == written  # what predict.json will hold
