"""docs/api.md is generated from the code (tests/api_docs.py) and must be current; the errors it
lists for a function are those its code and the package code it calls raise."""

from __future__ import annotations

from api_docs import DOCS, REGENERATE, raised_errors, render

from bidastereo import StereoVideoModel, ops
from bidastereo.io import write_png16_disparity
from bidastereo.inference.schedule import make_schedule


def test_the_checked_in_reference_is_current():
    assert DOCS.read_text(encoding="utf-8") == render(), f"docs/api.md is out of date: run `{REGENERATE}`"


def test_raised_errors_are_found_in_the_code_and_in_the_package_code_it_calls():
    assert raised_errors(ops.warp) == {"ShapeError"}
    assert raised_errors(make_schedule) == {"InputError"}  # its own, _integer's and the schedules' checks
    assert raised_errors(write_png16_disparity) >= {"InputError", "ShapeError", "OutputExistsError"}
    # predict -> _stream (a method) -> stereo_pairs -> checked_frame -> ShapeError
    assert raised_errors(StereoVideoModel.predict) >= {"InputError", "ShapeError"}
