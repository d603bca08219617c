"""Properties of the front door, ``StereoVideoModel.predict`` and ``.stream``, over frame sizes
(1-pixel sides, sides that are not multiples of 32), frame counts, dtypes, layouts and containers.
A tiny random network keeps each call to milliseconds; run with BIDASTEREO_TYPECHECK=1 the
annotations are checked too."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import tiny_model

from bidastereo import DISFlow, ShapeError

#: Frame sides, with 1 and 3 (channel-sized) excluded where a layout would be ambiguous.
SIDES = st.integers(1, 40).filter(lambda side: side != 3)
LAYOUTS = ("tensor channels first", "tensor channels last", "numpy channels first", "numpy channels last", "frames", "pairs")
DTYPES = (np.uint8, np.float32, np.float64)


@pytest.fixture(scope="module")
def model():
    return tiny_model(seed=1)


@st.composite
def videos(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """A stereo clip ``[T, H, W, 3]`` of uint8 RGB (left, right)."""
    frames, height, width = draw(st.integers(1, 4)), draw(SIDES), draw(SIDES)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    return tuple(rng.integers(0, 256, (frames, height, width, 3), dtype=np.uint8) for _ in range(2))


def as_layout(video: np.ndarray, layout: str, dtype: type) -> object:
    """The same RGB values as ``dtype`` in ``layout`` (``"frames"``: a generator of per-frame arrays)."""
    values = video.astype(dtype)
    if layout == "tensor channels first":
        return torch.from_numpy(values).permute(0, 3, 1, 2)
    if layout == "tensor channels last":
        return torch.from_numpy(values)
    if layout == "numpy channels first":
        return np.ascontiguousarray(values.transpose(0, 3, 1, 2))
    if layout == "numpy channels last":
        return values
    return (torch.from_numpy(frame).permute(2, 0, 1) if index % 2 else frame for index, frame in enumerate(values))


def call_arguments(left: np.ndarray, right: np.ndarray, layout: str, dtype: type) -> tuple[object, object]:
    if layout == "pairs":
        return list(zip(left.astype(dtype), right.astype(dtype))), None
    return as_layout(left, layout, dtype), as_layout(right, layout, dtype)


@settings(max_examples=12, deadline=None)
@given(
    clip=videos(),
    layout=st.sampled_from(LAYOUTS),
    dtype=st.sampled_from(DTYPES),
    window=st.integers(2, 4),
    flow=st.sampled_from(["raft", "dis"]),
)
def test_predict_gives_the_same_disparity_for_every_dtype_and_layout(model, clip, layout, dtype, window, flow):
    left, right = clip
    options = dict(iters=2, window=window, flow=DISFlow() if flow == "dis" else flow)
    reference = model.predict(torch.from_numpy(left), torch.from_numpy(right), **options)
    frames, height, width = left.shape[:3]
    assert reference.disparity.shape == (frames, height, width)
    assert reference.disparity.dtype == torch.float32 and reference.disparity.device.type == "cpu"
    assert torch.isfinite(reference.disparity).all() and (reference.disparity >= 0).all()
    assert reference.num_frames == frames and reference.settings["window"] == window
    other = model.predict(*call_arguments(left, right, layout, dtype), **options)
    assert torch.equal(other.disparity, reference.disparity)


@settings(max_examples=10, deadline=None)
@given(clip=videos(), layout=st.sampled_from(LAYOUTS), dtype=st.sampled_from(DTYPES), window=st.integers(2, 4))
def test_stream_yields_every_frame_once_in_order_as_predict_computes_it(model, clip, layout, dtype, window):
    left, right = clip
    streamed = list(model.stream(*call_arguments(left, right, layout, dtype), iters=2, window=window))
    assert [index for index, _ in streamed] == list(range(len(left)))
    for _, disparity in streamed:
        assert disparity.shape == left.shape[1:3] and disparity.dtype == torch.float32
    predicted = model.predict(torch.from_numpy(left), torch.from_numpy(right), iters=2, window=window).disparity
    assert torch.equal(torch.stack([disparity for _, disparity in streamed]), predicted)


@settings(max_examples=10, deadline=None)
@given(frames=st.integers(1, 3), side=st.integers(1, 12), empty_axis=st.sampled_from([1, 2]), dtype=st.sampled_from(DTYPES))
def test_frames_without_pixels_get_a_clear_error(model, frames, side, empty_axis, dtype):
    shape = [frames, side, side, 3]
    shape[empty_axis] = 0
    video = np.zeros(shape, dtype)
    with pytest.raises(ShapeError, match="empty frames"):
        model.predict(video, video, iters=2)
    with pytest.raises(ShapeError, match="empty frames"):
        next(model.stream(video, video, iters=2))
