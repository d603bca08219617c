"""The modules that moved into the layer folders in 0.3 (``bidastereo._MOVED_MODULES``): each old
path still imports, for one minor version, as the very module at its new path, with a
DeprecationWarning that names both paths and the version that removes the old one."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import bidastereo
from bidastereo._deprecation import moved_modules

PACKAGE = Path(bidastereo.__file__).parent


def test_every_new_path_imports_and_no_old_one_is_left_as_a_file():
    for old, new in bidastereo._MOVED_MODULES.items():
        assert importlib.import_module(new).__name__ == new
        assert not (PACKAGE / f"{old.removeprefix('bidastereo.').replace('.', '/')}.py").exists(), old


def test_an_old_path_is_the_new_module_and_warns_at_the_importing_line():
    """In a fresh interpreter: nothing of the package has imported the old paths there."""
    script = (
        "import json, warnings\n"
        "warnings.simplefilter('always')\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    import bidastereo.schedule as old\n"
        "    from bidastereo.jobs import PredictionJob\n"
        "    from bidastereo import calibration\n"
        "import bidastereo.inference.schedule as new, bidastereo.apps.jobs, bidastereo.geometry.calibration\n"
        "print(json.dumps({\n"
        "    'same': old is new and PredictionJob is bidastereo.apps.jobs.PredictionJob\n"
        "    and calibration is bidastereo.geometry.calibration,\n"
        "    'spec': old.__spec__.name, 'name': old.__name__,\n"
        "    'warnings': [[w.category.__name__, str(w.message), w.filename, w.lineno] for w in caught],\n"
        "}))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found["same"] and found["spec"] == found["name"] == "bidastereo.inference.schedule"
    moved = [w for w in found["warnings"] if w[0] == "DeprecationWarning" and w[1].startswith("the module")]
    assert [w[1] for w in moved] == [
        f"the module bidastereo.{old} is now bidastereo.{new} (since bidastereo 0.3); "
        f"bidastereo.{old} will stop working in 0.4"
        for old, new in (("schedule", "inference.schedule"), ("jobs", "apps.jobs"), ("calibration", "geometry.calibration"))
    ]
    assert [(w[2], w[3]) for w in moved] == [("<string>", 4), ("<string>", 5), ("<string>", 6)]


def test_a_second_import_of_an_old_path_does_not_warn_again(monkeypatch, recwarn):
    monkeypatch.setattr(sys, "meta_path", list(sys.meta_path))
    moved_modules({"bidastereo.moved_ops_for_a_test": "bidastereo.ops"}, since="0.3", removed_in="0.4")
    monkeypatch.delitem(sys.modules, "bidastereo.moved_ops_for_a_test", raising=False)
    first = importlib.import_module("bidastereo.moved_ops_for_a_test")
    second = importlib.import_module("bidastereo.moved_ops_for_a_test")
    monkeypatch.delitem(sys.modules, "bidastereo.moved_ops_for_a_test")
    assert first is second is importlib.import_module("bidastereo.ops")
    assert first.__spec__.name == "bidastereo.ops"
    assert [str(w.message) for w in recwarn if issubclass(w.category, DeprecationWarning)] == [
        "the module bidastereo.moved_ops_for_a_test is now bidastereo.ops (since bidastereo 0.3); "
        "bidastereo.moved_ops_for_a_test will stop working in 0.4"
    ]
