"""The public API is pinned by tests/api_snapshot.json: any added, removed or changed public name,
parameter, default or annotation fails here, saying what changed and how to regenerate."""

from __future__ import annotations

import importlib
import json

import pytest
from api_snapshot import REGENERATE, SNAPSHOT, check, differences, public_module_names, snapshot

PREDICT = "bidastereo.model.StereoVideoModel.predict"


@pytest.fixture(scope="module")
def live():
    return snapshot()


@pytest.fixture()
def stored():
    return json.loads(SNAPSHOT.read_text(encoding="utf-8"))


@pytest.mark.filterwarnings("ignore:the module bidastereo:DeprecationWarning")  # moved modules' old paths
def test_every_public_module_of_the_snapshot_imports(stored):
    for name in stored["modules"]:
        importlib.import_module(name)  # an ImportError fails the test with its reason
    assert stored["modules"][0] == "bidastereo" and "bidastereo.io" in stored["modules"]


def test_the_public_api_matches_the_snapshot(live):
    assert live["modules"] == public_module_names()
    check(SNAPSHOT, live)


def edited_copy(tmp_path, stored, edit):
    edit(stored)
    path = tmp_path / "api_snapshot.json"
    path.write_text(json.dumps(stored))
    return path


def test_renaming_a_public_parameter_fails_the_check(tmp_path, stored, live):
    """As if ``predict(iters=...)`` were renamed ``iterations``: the copy holds the old name."""

    def rename(snapshot):
        (parameter,) = [p for p in snapshot["api"][PREDICT]["parameters"] if p["name"] == "iters"]
        parameter["name"] = "iterations"

    with pytest.raises(AssertionError) as caught:
        check(edited_copy(tmp_path, stored, rename), live)
    message = str(caught.value)
    assert f"{PREDICT}: parameter 'iterations' removed (was keyword-only, default None" in message
    assert f"{PREDICT}: parameter 'iters' added (keyword-only, default None" in message
    assert REGENERATE in message and "CHANGELOG" in message


def test_removed_added_and_changed_names_are_each_reported(stored, live):
    expected = json.loads(json.dumps(stored))
    del expected["api"]["bidastereo.ops.warp"]
    expected["api"]["bidastereo.ops.old_warp"] = {"kind": "function", "parameters": []}
    (window,) = [p for p in expected["api"][PREDICT]["parameters"] if p["name"] == "window"]
    window["default"] = "20"
    expected["modules"].remove("bidastereo.metrics")
    found = differences(expected, live)
    assert "public module bidastereo.metrics added" in found
    assert "bidastereo.ops.warp: added (a function)" in found
    assert "bidastereo.ops.old_warp: removed (was a function)" in found
    assert f"{PREDICT}: parameter 'window' default changed from 20 to None" in found
    assert len(found) == 4


def test_reordering_parameters_is_a_change(stored, live):
    expected = json.loads(json.dumps(stored))
    parameters = expected["api"]["bidastereo.ops.warp"]["parameters"]
    parameters.reverse()
    assert differences(expected, live) == ["bidastereo.ops.warp: parameter order changed from (flow, image) to (image, flow)"]
