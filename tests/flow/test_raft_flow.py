"""The RAFT backend's shortcuts change nothing: batching, the frame cache, the transposed volume.

On the released architecture they are bit-identical to the authors' pair-by-pair calls (golden
test below). The narrow test network is compared to 1e-5: for so few channels the convolution
library picks batch-size-dependent kernels, which reorders float32 sums.
"""

from __future__ import annotations

import pytest
import torch
from model_helpers import tiny_config

from bidastereo.flow import RAFTFlow, check_flow_output
from bidastereo.memory import raft_batch_bytes
from bidastereo.network import RAFT
from bidastereo.ops import resize_flow


@pytest.fixture(scope="module")
def raft():
    torch.manual_seed(0)
    return RAFT(tiny_config().raft).eval()


@pytest.fixture(scope="module")
def frames():
    return torch.rand(5, 3, 128, 160, generator=torch.Generator().manual_seed(1)) * 255


def plain_flows(raft, frames, pairs):
    """The authors' way: RAFT(a, b) called pair by pair and direction by direction."""
    size = (frames.shape[-2] // 4, frames.shape[-1] // 4)
    with torch.inference_mode():
        forward = [resize_flow(raft(frames[i + 1 : i + 2], frames[i : i + 1]), size, 0.25) for i in pairs]
        backward = [resize_flow(raft(frames[i : i + 1], frames[i + 1 : i + 2]), size, 0.25) for i in pairs]
    return torch.cat(forward), torch.cat(backward)


def assert_same(actual, expected):
    torch.testing.assert_close(actual, expected, atol=1e-5, rtol=0)


@pytest.mark.golden
@pytest.mark.parametrize("pairs_per_batch", [1, 2, 4])
def test_batched_flows_equal_pair_by_pair_calls_exactly(reference_model, golden_forward, pairs_per_batch):
    right = golden_forward["right"].float()
    forward, backward = RAFTFlow(reference_model.raft, pairs_per_batch=pairs_per_batch).compute(right, [0, 1, 2])
    expected_forward, expected_backward = plain_flows(reference_model.raft, right, [0, 1, 2])
    assert torch.equal(forward, expected_forward) and torch.equal(backward, expected_backward)


@pytest.mark.parametrize("pairs_per_batch", [1, 3, 8])
def test_batched_flows_equal_pair_by_pair_calls(raft, frames, pairs_per_batch):
    forward, backward = RAFTFlow(raft, pairs_per_batch=pairs_per_batch).compute(frames, [0, 1, 2, 3])
    expected_forward, expected_backward = plain_flows(raft, frames, [0, 1, 2, 3])
    assert_same(forward, expected_forward)
    assert_same(backward, expected_backward)
    check_flow_output(RAFTFlow(raft), (forward, backward), 4, 128, 160, frames.device)


def test_each_frame_is_encoded_once_and_reused_across_calls(raft, frames):
    backend = RAFTFlow(raft)
    first = backend.compute(frames[:3], [0, 1], frame_ids=[0, 1, 2])
    assert backend.frames_encoded == 3  # both directions of both pairs share the encodings
    second = backend.compute(frames[2:], [0, 1], frame_ids=[2, 3, 4])
    assert backend.frames_encoded == 5  # frame 2 came from the cache
    expected = plain_flows(raft, frames, [0, 1, 2, 3])
    assert_same(torch.cat([first[0], second[0]]), expected[0])
    assert_same(torch.cat([first[1], second[1]]), expected[1])
    backend.reset()
    backend.compute(frames[2:], [0], frame_ids=[2, 3, 4])
    assert backend.frames_encoded == 7  # reset forgot frames 2 and 3


def test_pairs_subset_in_any_order(raft, frames):
    forward, backward = RAFTFlow(raft).compute(frames, [3, 0])
    expected_forward, expected_backward = plain_flows(raft, frames, [3, 0])
    assert_same(forward, expected_forward)
    assert_same(backward, expected_backward)


def test_no_pairs_gives_empty_flows(raft, frames):
    forward, backward = RAFTFlow(raft).compute(frames[:1], [])
    assert forward.shape == backward.shape == (0, 2, 32, 40)


def test_invalid_batch_size_is_rejected(raft):
    with pytest.raises(ValueError, match="pairs_per_batch must be at least 1"):
        RAFTFlow(raft, pairs_per_batch=0)


def test_cached_encodings_are_not_reused_for_another_video(raft, frames):
    """Two videos streamed through one backend share frame ids but not pixels."""
    backend = RAFTFlow(raft)
    other = frames.flip(-1).contiguous()
    backend.compute(frames[:2], [0], frame_ids=[0, 1])
    forward, backward = backend.compute(other[1:3], [0], frame_ids=[1, 2])
    assert backend.frames_encoded == 4  # frame id 1 of the other video was encoded afresh
    expected_forward, expected_backward = plain_flows(raft, other, [1])
    assert_same(forward, expected_forward)
    assert_same(backward, expected_backward)


# --------------------------------------------------------------------------------- memory
@pytest.fixture()
def refined(raft, monkeypatch) -> list[int]:
    """The number of flows in each call of ``raft.refine``, as they happen."""
    sizes: list[int] = []
    real = raft.refine

    def counting(source, pyramid, iters=None):
        sizes.append(source.features.shape[0])
        return real(source, pyramid, iters)

    monkeypatch.setattr(raft, "refine", counting)
    return sizes


def test_the_two_directions_of_a_batch_are_refined_one_after_the_other(raft, frames, refined):
    """Not concatenated: a batch's volume and its transposed copy are never pyramids together."""
    forward, backward = RAFTFlow(raft, pairs_per_batch=3).compute(frames, [0, 1, 2, 3])
    assert refined == [3, 3, 1, 1]
    expected_forward, expected_backward = plain_flows(raft, frames, [0, 1, 2, 3])
    assert_same(forward, expected_forward)
    assert_same(backward, expected_backward)


def test_max_memory_bounds_the_pairs_of_a_batch(raft, frames, refined):
    two_pairs = raft_batch_bytes(128, 160, 2, raft.config)
    bounded = RAFTFlow(raft, max_memory=two_pairs).compute(frames, [0, 1, 2, 3])
    assert refined == [2, 2, 2, 2]
    refined.clear()
    RAFTFlow(raft, max_memory=1).compute(frames, [0, 1])  # less than one pair needs: one at a time
    assert refined == [1, 1, 1, 1]
    expected = plain_flows(raft, frames, [0, 1, 2, 3])
    assert_same(bounded[0], expected[0])
    assert_same(bounded[1], expected[1])
    with pytest.raises(ValueError, match="max_memory must be a positive number of bytes"):
        RAFTFlow(raft, max_memory=0)


def test_without_max_memory_the_batch_fits_the_memory_the_device_has_free(raft, frames, refined, monkeypatch):
    from bidastereo.flow import raft as module

    free = raft_batch_bytes(128, 160, 3, raft.config) / module.FREE_MEMORY_SHARE
    monkeypatch.setattr(module, "available_memory", lambda device: int(free))
    RAFTFlow(raft).compute(frames, [0, 1, 2, 3])
    assert refined == [3, 3, 1, 1]


def test_cached_encodings_hold_only_their_own_frame(raft, frames):
    """A slice of a batch would keep the whole batch (every frame of the call) alive."""
    backend = RAFTFlow(raft, cached_frames=2)
    backend.compute(frames, [0, 1, 2, 3], frame_ids=list(range(5)))
    assert list(backend._encodings) == [3, 4]
    for image, encoding in backend._encodings.values():
        for tensor in (image, encoding.features, encoding.hidden, encoding.context):
            assert tensor.untyped_storage().nbytes() == tensor.numel() * tensor.element_size()
