"""Properties of each flow backend's ``compute`` (the contract in bidastereo.flow.base) over frame
sizes, frame counts and requested pairs: shapes, dtype, finiteness, pair order and batching do
not change a pair's flows, and the backward flow of a pair is the forward flow of the reversed
video (the direction convention)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import tiny_config

from bidastereo import DISFlow, RAFTFlow, ShapeError
from bidastereo.flow import check_flow_output
from bidastereo.network import RAFT


@pytest.fixture(scope="module")
def raft_network():
    torch.manual_seed(0)
    return RAFT(tiny_config().raft).eval()


@st.composite
def clips(draw: st.DrawFn, sides: st.SearchStrategy[int]) -> tuple[torch.Tensor, list[int]]:
    """Float32 frames ``[T, 3, H, W]`` in [0, 255] and a non-empty list of requested pairs (any
    order, repeats): every example checks a pair (no pairs: tests/flow/test_dis.py and
    tests/flow/test_raft_flow.py)."""
    frames, height, width = draw(st.integers(2, 4)), draw(sides), draw(sides)
    generator = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    video = torch.rand(frames, 3, height, width, generator=generator) * 255
    pairs = draw(st.lists(st.integers(0, frames - 2), min_size=1, max_size=4))
    return video, pairs


def check_contract(backend, video: torch.Tensor, pairs: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    forward, backward = check_flow_output(backend, backend.compute(video, pairs), len(pairs), *video.shape[-2:], video.device)
    height, width = video.shape[-2:]
    assert forward.shape == backward.shape == (len(pairs), 2, height // 4, width // 4)
    return forward, backward


@settings(max_examples=20, deadline=None)
@given(clip=clips(st.integers(16, 72)), preset=st.sampled_from(["ultrafast", "medium"]))
def test_dis_flows_meet_the_contract_pair_by_pair_and_in_both_directions(clip, preset):
    video, pairs = clip
    backend = DISFlow(preset)
    forward, backward = check_contract(backend, video, pairs)
    last = len(video) - 2
    for position, pair in enumerate(pairs):
        alone_forward, alone_backward = backend.compute(video, [pair])
        assert torch.equal(alone_forward[0], forward[position]) and torch.equal(alone_backward[0], backward[position])
        reversed_forward, reversed_backward = backend.compute(video.flip(0), [last - pair])
        assert torch.equal(reversed_forward[0], backward[position])
        assert torch.equal(reversed_backward[0], forward[position])


@settings(max_examples=10, deadline=None)
@given(frames=st.integers(1, 3), short=st.integers(1, 15), long=st.integers(1, 64), transpose=st.booleans())
def test_dis_refuses_frames_too_small_for_opencv(frames, short, long, transpose):
    height, width = (long, short) if transpose else (short, long)
    with pytest.raises(ShapeError, match="at least 16x16 pixels"):
        DISFlow().compute(torch.zeros(frames, 3, height, width), [0] if frames > 1 else [])


@settings(max_examples=8, deadline=None)
@given(clip=clips(st.sampled_from([64, 96, 128])), pairs_per_batch=st.integers(1, 3))
def test_raft_flows_meet_the_contract_in_any_batching_and_in_both_directions(raft_network, clip, pairs_per_batch):
    video, pairs = clip
    forward, backward = check_contract(RAFTFlow(raft_network, pairs_per_batch=pairs_per_batch), video, pairs)
    last = len(video) - 2
    for position, pair in enumerate(pairs):
        alone_forward, alone_backward = RAFTFlow(raft_network).compute(video, [pair])
        torch.testing.assert_close(alone_forward[0], forward[position], atol=1e-4, rtol=0)
        torch.testing.assert_close(alone_backward[0], backward[position], atol=1e-4, rtol=0)
        # The backward flow comes from the transposed correlation volume, this one from a fresh one.
        reversed_forward, _ = RAFTFlow(raft_network).compute(video.flip(0), [last - pair])
        torch.testing.assert_close(reversed_forward[0], backward[position], atol=1e-4, rtol=0)


@settings(max_examples=5, deadline=None)
@given(frames=st.integers(1, 3), short=st.integers(1, 63), transpose=st.booleans())
def test_raft_refuses_frames_too_small_for_its_pyramid(raft_network, frames, short, transpose):
    height, width = (64, short) if transpose else (short, 64)
    with pytest.raises(ShapeError, match="at least 64x64 pixels"):
        RAFTFlow(raft_network).compute(torch.zeros(frames, 3, height, width), [0] if frames > 1 else [])
