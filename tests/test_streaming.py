"""The streaming engine: the authors' windowing reproduced, overlap reuse, carried state, memory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import CountingFlow, random_clip, tiny_model

from bidastereo.config import BiDAStereoConfig
from bidastereo.errors import BiDAStereoError
from bidastereo.flow import FlowBackend, RAFTFlow
from bidastereo.network import CascadeOutput
from bidastereo.ops import Padding
from bidastereo.inference.schedule import make_schedule, plan
from bidastereo.inference.streaming import WindowOptions, run_schedule


@pytest.mark.golden
def test_official_schedule_reproduces_the_authors_video_procedure(reference_model, golden_video):
    """T=7, kernel 4: the last frame is duplicated and windows are padded to 160x192 (spec 7)."""
    result = reference_model.predict(golden_video["left"], golden_video["right"], iters=4, window=4, schedule="official")
    assert result.disparity.shape == golden_video["disparity"].shape
    assert (result.disparity - golden_video["disparity"]).abs().max() <= 1e-3


def single_pass(model, left, right, iters):
    """The whole clip as one window, computed directly from the network's parts."""
    padding = Padding.for_size(*left.shape[-2:], 32, 128)
    left, right = padding.pad(left.float()), padding.pad(right.float())
    with torch.inference_mode():
        forward, backward = RAFTFlow(model.raft).compute(right, list(range(len(right) - 1)))
        output = model.network.refine(model.network.encode(left), model.network.encode(right), forward, backward, len(left), iters)
    return padding.crop(output.x_flow[:, 0]).abs()


@pytest.mark.parametrize("schedule", ["stream", "official"])
def test_a_window_covering_the_video_equals_a_single_pass(schedule):
    model = tiny_model()
    left, right = random_clip(5)
    expected = single_pass(model, left, right, iters=4)
    result = model.predict(left, right, iters=4, window=6, schedule=schedule).disparity
    assert torch.equal(result, expected)


def test_streaming_computes_each_pair_and_each_frame_once():
    model = tiny_model()
    backend = CountingFlow(RAFTFlow(model.raft))
    encoded = []
    encode = model.network.encode
    model.network.encode = lambda images: encoded.append(len(images)) or encode(images)
    left, right = random_clip(11)
    model.predict(left, right, iters=2, window=5, overlap=2, flow=backend)
    assert sorted(backend.pairs) == [(i, i + 1) for i in range(10)]  # each pair once
    assert backend.inner.frames_encoded == 11  # RAFT encodes every frame once
    assert sum(encoded) == 2 * 11  # the feature network sees every left and right frame once


def test_official_windows_share_nothing():
    model = tiny_model()
    backend = CountingFlow(RAFTFlow(model.raft))
    left, right = random_clip(8)
    model.predict(left, right, iters=2, window=4, schedule="official", flow=backend)
    # windows [0,4) [2,6) [4,8) [6,8): 3 + 3 + 3 + 1 pairs, recomputed as the authors do
    assert len(backend.pairs) == 10 and backend.pairs.count((2, 3)) == 2
    assert backend.inner.frames_encoded == 4 + 4 + 4 + 2


def test_carried_state_changes_later_windows_only():
    model = tiny_model()
    left, right = random_clip(9)
    options = dict(iters=2, window=5, overlap=2)
    schedule = make_schedule("stream", 5, 2)
    first_window_frames = list(plan(schedule, 9)[0][1])
    carried = model.predict(left, right, carry_state=True, **options).disparity
    independent = model.predict(left, right, carry_state=False, **options).disparity
    assert torch.equal(carried[first_window_frames], independent[first_window_frames])
    later = [t for t in range(9) if t not in first_window_frames]
    assert not torch.equal(carried[later], independent[later])


def test_carried_state_enters_the_next_window_at_1_16():
    """The shared frames start from the previous window's 1/16 state, new frames from the learned one."""
    model = tiny_model()
    calls = []
    refine = model.network.refine

    def spy(*args, **kwargs):
        output = refine(*args, **kwargs)
        calls.append((kwargs.get("initial_motion_state"), output.coarsest_motion_state))
        return output

    model.network.refine = spy
    left, right = random_clip(8)
    model.predict(left, right, iters=2, window=5, overlap=2, carry_state=True)  # windows [0, 5) and [3, 8)
    (first_initial, first_final), (second_initial, _) = calls
    assert first_initial is None
    assert torch.equal(second_initial[:2], first_final[3:5])  # frames 3 and 4
    fresh = model.network.initial_motion_state(3, *second_initial.shape[-2:])
    assert torch.equal(second_initial[2:], fresh)



def test_warm_up_windows_fill_the_caches_without_refining_and_the_next_window_is_exact():
    """A run restarted at a window of the sequential run, with its first two windows only
    filling the caches, refines from its third window on and gives the sequential run's bits
    there (RAFT flow: the batches it caches frame encodings in are the same)."""
    model = tiny_model()
    left, right = random_clip(17)
    options = dict(iters=2, window=5, overlap=1, flow=RAFTFlow(model.raft))
    whole = model.predict(left, right, **options).disparity  # windows start at 0, 4, 8, 12
    refined = []
    refine = model.network.refine
    model.network.refine = lambda *args, **kwargs: refined.append(args[4]) or refine(*args, **kwargs)
    restart = 4
    part = list(model.stream(left[restart:], right[restart:], refine_from=8, **options))  # windows at 4, 8: warm-up
    assert [index for index, _ in part] == list(range(8, 13))  # from the first refined window's first frame
    assert refined == [5]  # one window refined: [12, 17)
    for index, disparity in part[1:]:  # frame 12 belongs to the window at 8 in the sequential run
        assert torch.equal(disparity, whole[restart + index]), restart + index


@pytest.mark.parametrize(
    "value", [-1, True, pytest.param(1.5, marks=pytest.mark.outside_annotations), pytest.param("4", marks=pytest.mark.outside_annotations)]
)
def test_refine_from_must_be_a_frame_index(value):
    model = tiny_model()
    left, right = random_clip(3)
    with pytest.raises(BiDAStereoError, match="refine_from must be a frame index"):
        model.stream(left, right, iters=2, window=5, refine_from=value)


# ------------------------------------------------------------------ engine with a stand-in network
class StandInNetwork:
    """Features carry the frame index; the output encodes (window call, frame index)."""

    config = BiDAStereoConfig()
    refinement = None  # no image-guided refinement: refine() is given no images

    def __init__(self) -> None:
        self.calls = 0

    def encode(self, images):
        return images[:, :1, ::4, ::4].clone()

    def initial_motion_state(self, num_frames, height, width):
        return torch.zeros(num_frames, 1, height, width)

    def refine(self, left, right, forward, backward, frames, iters, *, initial_motion_state=None, images=None):
        assert images is None
        assert len(forward) == len(backward) == frames - 1
        frame_ids = left[:, 0, 0, 0]
        value = -(self.calls * 1000 + frame_ids).view(-1, 1, 1, 1)
        self.calls += 1
        height, width = left.shape[-2:]
        return CascadeOutput(value.expand(-1, 1, 4 * height, 4 * width), (), torch.zeros(frames, 1, height // 4, width // 4))


class ZeroFlow(FlowBackend):
    name = "zero"

    def compute(self, frames, pairs, *, frame_ids=None):
        flow = frames.new_zeros((len(pairs), 2, frames.shape[-2] // 4, frames.shape[-1] // 4))
        return flow, flow.clone()


def run_stand_in(schedule, total):
    frames = ((torch.full((3, 8, 8), float(t)), torch.full((3, 8, 8), float(t))) for t in range(total))
    options = WindowOptions(iters=2, share_between_windows=schedule.name == "stream", carry_state=False)
    padding = Padding(0, 0, 0, 0)
    network = StandInNetwork()
    outputs = list(run_schedule(frames, schedule, network, ZeroFlow(), torch.device("cpu"), options, lambda h, w: padding))
    return outputs, network.calls


@pytest.mark.outside_annotations
@settings(max_examples=300, deadline=None)
@given(
    total=st.integers(1, 60),
    name=st.sampled_from(["stream", "official"]),
    window=st.integers(1, 24),
    overlap_fraction=st.floats(0, 0.99),
)
def test_every_frame_is_emitted_once_in_order_from_the_window_the_rules_say(total, name, window, overlap_fraction):
    if name == "official":
        window = max(2, window - window % 2)
        schedule = make_schedule(name, window)
    else:
        schedule = make_schedule(name, window, int(overlap_fraction * window))
    outputs, calls = run_stand_in(schedule, total)
    assert [index for index, _ in outputs] == list(range(total))
    expected_window = {window.frames[p]: k for k, (window, positions) in enumerate(plan(schedule, total)) for p in positions}
    for index, disparity in outputs:
        assert disparity.shape == (8, 8)
        assert disparity[0, 0].item() == expected_window[index] * 1000 + index
    assert calls == len(plan(schedule, total))


@pytest.mark.outside_annotations
def test_emission_lags_the_input_by_at_most_the_schedule_latency():
    schedule = make_schedule("stream", 6, 2)
    read = []

    def frames():
        for t in range(30):
            read.append(t)
            yield torch.full((3, 8, 8), float(t)), torch.full((3, 8, 8), float(t))

    options = WindowOptions(iters=2, share_between_windows=True, carry_state=False)
    for index, _ in run_schedule(frames(), schedule, StandInNetwork(), ZeroFlow(), torch.device("cpu"), options, lambda h, w: Padding(0, 0, 0, 0)):
        assert len(read) - 1 - index <= schedule.latency


@pytest.mark.slow
def test_peak_memory_does_not_grow_with_the_video_length():
    """200 frames against 20, same size and window, each in a fresh process."""
    probe = Path(__file__).with_name("memory_probe.py")

    def peak(frames: int) -> int:
        result = subprocess.run([sys.executable, str(probe), str(frames)], capture_output=True, text=True, check=True)
        return int(result.stdout.split()[-1])

    short, long = peak(20), peak(200)
    assert long <= 1.10 * short, f"peak RSS {long} KiB over 200 frames vs {short} KiB over 20"


def test_one_model_streams_several_videos_at_once():
    model = tiny_model()
    first, second = random_clip(6, seed=1), random_clip(6, seed=2)
    alone = [model.predict(*clip, iters=2, window=3, overlap=1).disparity for clip in (first, second)]
    streams = [model.stream(*clip, iters=2, window=3, overlap=1) for clip in (first, second)]
    outputs: list[list[torch.Tensor]] = [[], []]
    for pair in zip(*streams):  # interleaved, frame by frame
        for index, (_, disparity) in enumerate(pair):
            outputs[index].append(disparity)
    for interleaved, expected in zip(outputs, alone):
        torch.testing.assert_close(torch.stack(interleaved), expected, atol=1e-5, rtol=0)
