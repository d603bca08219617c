"""The runtime contract checker (``BIDASTEREO_TYPECHECK=1``, see conftest.py): it instruments every
function of the package and names the argument and dimension that break an annotation; without
the variable nothing is instrumented, so users pay nothing."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import jaxtyping
import pytest
import torch

import bidastereo
from bidastereo import ops
from bidastereo.flow import DISFlow

TYPECHECK = os.environ.get("BIDASTEREO_TYPECHECK") == "1"
JAXTYPING_DIR = Path(jaxtyping.__file__).parent

checker_on = pytest.mark.skipif(not TYPECHECK, reason="needs BIDASTEREO_TYPECHECK=1 (set by .ci/run)")


def is_instrumented(function: object) -> bool:
    """Whether jaxtyping's wrapper is anywhere in the chain of decorators of ``function``."""
    while function is not None:
        code = getattr(function, "__code__", None)
        if code is not None and Path(code.co_filename).parent == JAXTYPING_DIR:
            return True
        function = getattr(function, "__wrapped__", None)
    return False


def package_functions() -> list[tuple[str, object]]:
    """Every function and method defined in a module of the package, by qualified name."""
    found = []
    modules = [bidastereo] + [
        importlib.import_module(info.name)
        for info in pkgutil.walk_packages(bidastereo.__path__, "bidastereo.")
        if not info.name.endswith("__main__")
    ]
    for module in modules:
        for name, value in vars(module).items():
            if getattr(value, "__module__", None) != module.__name__:
                continue
            if inspect.isfunction(value):
                found.append((f"{module.__name__}.{name}", value))
            elif inspect.isclass(value):
                for attribute, member in vars(value).items():
                    member = getattr(member, "__func__", member)  # classmethods, staticmethods
                    if inspect.isfunction(member) and not attribute.startswith("__"):
                        found.append((f"{module.__name__}.{value.__qualname__}.{attribute}", member))
    return found


def full_message(error: BaseException) -> str:
    """The error and the errors it was raised from (beartype's reason is the cause)."""
    parts = []
    while error is not None:
        parts.append(str(error))
        error = error.__cause__
    return "\n".join(parts)


@checker_on
def test_every_function_of_the_package_is_instrumented():
    functions = package_functions()
    assert len(functions) > 200
    missing = [name for name, function in functions if not is_instrumented(function)]
    assert missing == []


def test_nothing_is_instrumented_by_default():
    """Users pay nothing: a fresh process that imports the package without the variable finds no
    function instrumented. A subprocess, so that it runs under .ci/run too, which sets the variable
    (and so instruments the package) for the whole suite."""
    environment = {name: value for name, value in os.environ.items() if name != "BIDASTEREO_TYPECHECK"}
    script = (
        "import json, test_typecheck as t; functions = t.package_functions(); "
        "print(json.dumps([len(functions), [name for name, f in functions if t.is_instrumented(f)]]))"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=Path(__file__).parent, env=environment, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    count, instrumented = json.loads(result.stdout.strip().splitlines()[-1])
    assert count > 200
    assert instrumented == []


@checker_on
def test_an_op_given_the_wrong_channel_count_names_the_argument_and_dimension():
    with pytest.raises(jaxtyping.TypeCheckError) as caught:
        ops.warp(torch.zeros(2, 3, 8, 8), torch.zeros(2, 1, 8, 8))  # flow is declared [batch, 2, H, W]
    message = full_message(caught.value)
    assert "bidastereo.ops.warp" in message
    assert "parameter 'flow'" in message
    assert "Float[Tensor, 'batch 2 height width']" in message
    assert "dimension size 1 does not equal 2" in message


@checker_on
def test_a_dimension_shared_by_two_arguments_must_agree():
    with pytest.raises(jaxtyping.TypeCheckError) as caught:
        ops.warp(torch.zeros(2, 3, 8, 8), torch.zeros(2, 2, 8, 9))  # width 9 against the image's 8
    message = full_message(caught.value)
    assert "parameter 'flow'" in message
    assert "width=8" in message  # bound by `image`
    assert "dimension width is 9 which does not equal the existing value of 8" in message


@checker_on
def test_a_flow_backend_returning_flows_of_the_wrong_shape_is_caught(monkeypatch):
    """Flows at 1/2 instead of 1/4 resolution break ``QuarterFlows`` (``height//4``)."""
    frames = torch.rand(3, 3, 32, 64) * 255

    def half_resolution(self, frames, pairs):
        return [(torch.zeros(2, 16, 32), torch.zeros(2, 16, 32)) for _ in pairs]

    monkeypatch.setattr(DISFlow, "_compute_pairs", half_resolution)
    with pytest.raises(jaxtyping.TypeCheckError) as caught:
        DISFlow().compute(frames, [0, 1])
    message = full_message(caught.value)
    assert "return value of bidastereo.flow.dis.DISFlow.compute" in message
    assert "Float32[Tensor, 'pairs 2 height//4 width//4']" in message
    assert "height=32" in message and "width=64" in message


@checker_on
def test_left_and_right_videos_share_their_frame_size():
    from model_helpers import tiny_model

    with pytest.raises(jaxtyping.TypeCheckError) as caught:
        tiny_model().predict(torch.zeros(2, 3, 8, 8), torch.zeros(2, 3, 8, 9), iters=2)
    message = full_message(caught.value)
    assert "StereoVideoModel.predict" in message and "parameter 'right'" in message
    assert "width=8" in message


def run_fresh(code: str, typecheck: bool, hide_beartype: bool = False) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh Python process, with or without ``BIDASTEREO_TYPECHECK=1`` (no conftest)."""
    environment = {name: value for name, value in os.environ.items() if name != "BIDASTEREO_TYPECHECK"}
    if typecheck:
        environment["BIDASTEREO_TYPECHECK"] = "1"
    prelude = "import sys; sys.modules['beartype'] = None\n" if hide_beartype else ""
    return subprocess.run(
        [sys.executable, "-c", prelude + code], env=environment, capture_output=True, text=True, timeout=300
    )


THREE_CHANNEL_FLOW = (
    "import torch\nfrom bidastereo.ops import resize_flow\n"
    "print(tuple(resize_flow(torch.zeros(1, 3, 8, 8), (16, 16), 2.0).shape))\n"
)


def test_the_package_checks_its_annotations_in_a_users_process_when_asked():
    """The package installs the checker itself: no test harness in the user's process."""
    checked = run_fresh(THREE_CHANNEL_FLOW, typecheck=True)
    assert checked.returncode != 0
    assert "TypeCheckError" in checked.stderr and "bidastereo.ops.resize_flow" in checked.stderr
    assert "parameter 'flow'" in checked.stderr
    unchecked = run_fresh(THREE_CHANNEL_FLOW, typecheck=False)
    assert unchecked.returncode == 0, unchecked.stderr
    assert unchecked.stdout.strip() == "(1, 3, 16, 16)"  # accepted without the variable


def test_asking_for_the_checker_without_beartype_is_one_clear_error():
    result = run_fresh("import bidastereo\n", typecheck=True, hide_beartype=True)
    assert result.returncode != 0
    assert 'pip install ".[typecheck]" in a checkout' in result.stderr.strip().splitlines()[-1]
