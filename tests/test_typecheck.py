"""The runtime contract checker (``BIDASTEREO_TYPECHECK=1``, see conftest.py): it instruments every
function of the package and names the argument and dimension that break an annotation; without
the variable nothing is instrumented, so users pay nothing."""

from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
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


@pytest.mark.skipif(TYPECHECK, reason="BIDASTEREO_TYPECHECK=1 instruments the package")
def test_nothing_is_instrumented_by_default():
    functions = package_functions()
    assert len(functions) > 200
    assert [name for name, function in functions if is_instrumented(function)] == []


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
