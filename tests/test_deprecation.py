"""``bidastereo._deprecation.renamed_argument``: the old keyword keeps working with a warning that
names both names and the versions, giving both is a TypeError, and the signature stays the new one."""

from __future__ import annotations

import inspect
import typing
import warnings

import pytest

from bidastereo._deprecation import renamed_argument


@renamed_argument("kernel_size", "window", since="0.3", removed_in="0.4")
def windows(frames: int, window: int = 20, *, overlap: int = 0) -> tuple[int, int, int]:
    return frames, window, overlap


class Predictor:
    @renamed_argument("iterations", "iters", since="0.3", removed_in="0.4")
    @renamed_argument("step", "overlap", since="0.3", removed_in="0.4")
    def predict(self, frames: int, *, iters: int = 20, overlap: int = 1) -> tuple[int, int, int]:
        return frames, iters, overlap


def test_the_new_name_works_silently():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert windows(5, window=4) == windows(5, 4) == (5, 4, 0)
        assert Predictor().predict(3, iters=2, overlap=0) == (3, 2, 0)


def test_the_old_name_works_and_warns_naming_both_at_the_callers_line():
    with pytest.warns(DeprecationWarning) as caught:
        line = inspect.currentframe().f_lineno + 1
        result = windows(5, kernel_size=4)
    assert result == (5, 4, 0)
    (warning,) = caught
    message = str(warning.message)
    assert "'kernel_size'" in message and "'window'" in message and "0.3" in message and "0.4" in message
    assert "windows()" in message
    assert (warning.filename, warning.lineno) == (__file__, line)


def test_stacked_renames_on_a_method():
    with pytest.warns(DeprecationWarning) as caught:
        assert Predictor().predict(3, iterations=2, step=0) == (3, 2, 0)
    messages = sorted(str(warning.message) for warning in caught)
    assert len(messages) == 2 and "'iterations'" in messages[0] and "'step'" in messages[1]
    assert all("Predictor.predict()" in message for message in messages)
    assert Predictor.predict.__renamed_arguments__ == {"iterations": ("iters", "0.3", "0.4"), "step": ("overlap", "0.3", "0.4")}


@pytest.mark.parametrize(
    "call",
    [lambda: windows(5, window=4, kernel_size=4), lambda: windows(5, 4, kernel_size=4)],
    ids=["both by keyword", "new one by position"],
)
def test_giving_both_names_is_a_type_error(call):
    with pytest.raises(TypeError, match="got both 'kernel_size' and 'window'"):
        call()


def test_signature_and_type_hints_are_the_new_ones():
    assert list(inspect.signature(windows).parameters) == ["frames", "window", "overlap"]
    assert typing.get_type_hints(windows)["window"] is int
    assert list(inspect.signature(Predictor.predict).parameters) == ["self", "frames", "iters", "overlap"]


def test_a_rename_must_match_the_signature():
    def function(window: int) -> int:
        return window

    with pytest.raises(TypeError, match="no parameter 'size'"):
        renamed_argument("kernel_size", "size", since="0.3", removed_in="0.4")(function)
    with pytest.raises(TypeError, match="still has a parameter 'window'"):
        renamed_argument("window", "window", since="0.3", removed_in="0.4")(function)


def test_the_cascade_outputs_authors_names_still_read_with_a_warning():
    import torch

    from bidastereo.network import CascadeOutput

    output = CascadeOutput(torch.zeros(2, 1, 8, 8), (), torch.ones(2, 3, 1, 1))
    with pytest.warns(DeprecationWarning, match="CascadeOutput.disparity_flow is now CascadeOutput.x_flow"):
        assert output.disparity_flow is output.x_flow
    with pytest.warns(DeprecationWarning, match="motion_state_1_16 is now CascadeOutput.coarsest_motion_state"):
        assert output.motion_state_1_16 is output.coarsest_motion_state
