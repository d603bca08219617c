"""The online engine: one pair per push, each frame back once its lookahead has arrived."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import CountingFlow, random_clip, tiny_model

from bidastereo.errors import InputError, ShapeError
from bidastereo.flow import FlowBackend, RAFTFlow
from bidastereo.ops import Padding
from bidastereo.inference.schedule import make_schedule
from bidastereo.inference.streaming import WindowOptions, run_schedule


def pushed(live, left, right):
    """Every ``(push number, frame index, disparity)`` a stream returned, the close as push ``len(left)``."""
    returned = []
    for number in range(len(left)):
        returned += [(number, index, disparity) for index, disparity in live.push(left[number], right[number])]
    return returned + [(len(left), index, disparity) for index, disparity in live.close()]


def test_lookahead_0_returns_the_pushed_frame_from_the_same_push():
    model = tiny_model()
    left, right = random_clip(6)
    live = model.online(lookahead=0, window=3, iters=2)
    for index in range(6):
        assert [frame for frame, _ in live.push(left[index], right[index])] == [index]
    assert live.close() == []


@pytest.mark.parametrize("window, lookahead", [(4, 1), (4, 2), (5, 2), (3, 7), (1, 0), (1, 3)])
def test_each_frame_comes_back_once_in_order_when_its_window_has_run(window, lookahead):
    """Frame t returns from the push of the end of its window (schedule.end), at most lookahead pushes later."""
    model = tiny_model()
    left, right = random_clip(9)
    live = model.online(lookahead=lookahead, window=window, iters=2)
    schedule = live.schedule
    returned = pushed(live, left, right)
    assert [index for _, index, _ in returned] == list(range(9))
    for number, index, disparity in returned:
        assert number == min(schedule.end(index), 9) and number - index <= min(lookahead, window - 1)
        assert disparity.shape == (40, 48) and disparity.dtype == torch.float32
        assert disparity.untyped_storage().nbytes() == disparity.numel() * 4  # not a view of a whole window


def test_a_push_costs_one_encoder_pass_one_flow_pair_and_one_refinement():
    model = tiny_model()
    backend = CountingFlow(RAFTFlow(model.raft))
    encoded, refined = [], []
    encode, refine = model.network.encode, model.network.refine
    model.network.encode = lambda images: encoded.append(len(images)) or encode(images)
    model.network.refine = lambda *args, **kwargs: refined.append(args[4]) or refine(*args, **kwargs)
    left, right = random_clip(8)
    live = model.online(lookahead=2, window=4, iters=2, carry_state=True, flow=backend)
    for index in range(8):
        live.push(left[index], right[index])
        assert encoded == [2] * (index + 1)  # this pair's left and right frames, nothing before
        assert backend.pairs == [(i, i + 1) for i in range(index)]  # the one new pair
        assert backend.inner.frames_encoded == (index + 1 if index else 0)  # RAFT reuses the previous frame's encoding
        assert refined == [min(4, f + 1) for f in range(2, index + 1)]  # windows end at frames 2, 3, ...
    live.close()
    assert len(refined) == 6  # the last window's output serves the close


def test_the_engine_keeps_one_window_of_frames():
    model = tiny_model()
    left, right = random_clip(12)
    live = model.online(lookahead=1, window=4, iters=2, carry_state=True)
    for index in range(12):
        live.push(left[index], right[index])
        runner = live._runner
        kept = list(range(max(0, index - 2), index + 1))  # the next window's frames already here
        assert sorted(runner.images) == sorted(runner.features) == kept
        assert sorted(runner.flows) == [(f, f + 1) for f in kept[:-1]]
        assert sorted(runner.states) == (kept if index >= live.schedule.first_end else [])  # carried to the next window


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["online", "online-warm"])  # whole windows, and warm starts (warm_iters=2)
def test_peak_memory_stays_flat_over_500_pushed_frames(mode):
    """500 pairs pushed against 50, same size and window, each in a fresh process."""
    probe = Path(__file__).with_name("memory_probe.py")

    def peak(frames: int) -> int:
        command = [sys.executable, str(probe), str(frames), mode]
        result = subprocess.run(command, capture_output=True, text=True, check=True)
        return int(result.stdout.split()[-1])

    short, long = peak(50), peak(500)
    assert long <= 1.05 * short, f"peak RSS {long} KiB over 500 pushed frames vs {short} KiB over 50"


class PairByPair(FlowBackend):
    """Each pair's flow computed alone, so its bits do not depend on the batch it was asked in."""

    name = "pair-by-pair"

    def __init__(self, inner: FlowBackend) -> None:
        self.inner = inner

    def compute(self, frames, pairs, *, frame_ids=None):
        flows = [self.inner.compute(frames[p : p + 2], [0]) for p in pairs]
        return torch.cat([f for f, _ in flows]), torch.cat([b for _, b in flows])


def stream_in_batches_of_one(model, left, right, window, carry_state, flow):
    """The stream engine with overlap window - 1, every frame encoded on its own (as a push does)."""
    config = model.config
    options = WindowOptions(2, share_between_windows=True, carry_state=carry_state, frames_per_batch=1)
    pairs = ((left[t].float(), right[t].float()) for t in range(len(left)))
    outputs = run_schedule(
        pairs, make_schedule("stream", window, window - 1), model.network, flow, model.device, options,
        lambda height, width: Padding.for_size(height, width, config.pad_multiple, config.min_padded_size),
    )  # fmt: skip
    return torch.stack([disparity for _, disparity in outputs])


@pytest.mark.parametrize("carry_state", [False, True])
@pytest.mark.parametrize("frames, window, lookahead", [(11, 4, 3), (11, 4, 4), (9, 5, 6), (3, 5, 5)])
def test_a_lookahead_of_the_window_gives_the_stream_schedule_bit_for_bit(frames, window, lookahead, carry_state):
    """With lookahead >= window - 1 online runs the windows of "stream" with overlap window - 1 and takes
    each frame from the same one, and carries states along the same chain: the same bits, given
    features and flows computed in the same batches (one frame, one pair)."""
    model = tiny_model()
    left, right = random_clip(frames)
    flow = PairByPair(RAFTFlow(model.raft))
    live = model.online(lookahead=lookahead, window=window, iters=2, carry_state=carry_state, flow=flow)
    online = torch.stack([disparity for _, _, disparity in pushed(live, left, right)])
    assert torch.equal(online, stream_in_batches_of_one(model, left, right, window, carry_state, flow))


def test_in_the_default_batches_online_and_stream_differ_in_the_last_bits_only():
    """model.stream encodes 8 frames at a time and RAFT pairs 4 at a time: other float sums."""
    model = tiny_model()
    left, right = random_clip(11)
    online = model.predict(left, right, schedule="online", lookahead=3, window=4, iters=2).disparity
    stream = model.predict(left, right, schedule="stream", window=4, overlap=3, iters=2).disparity
    torch.testing.assert_close(online, stream, atol=1e-5, rtol=0)  # measured: 4.8e-7 px


def test_stream_with_the_online_schedule_is_the_push_engine():
    model = tiny_model()
    left, right = random_clip(7)
    live = model.online(lookahead=1, window=3, iters=2, carry_state=True)
    by_push = torch.stack([disparity for _, _, disparity in pushed(live, left, right)])
    streamed = list(model.stream(left, right, schedule="online", lookahead=1, window=3, iters=2, carry_state=True))
    assert [index for index, _ in streamed] == list(range(7))
    assert torch.equal(torch.stack([disparity for _, disparity in streamed]), by_push)


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "frame, error, message",
    [
        (torch.zeros(3, 40, 50, dtype=torch.uint8), ShapeError,
         r"left frame 2 is \(40, 50\) \(H, W\) but this stream's frames are \(40, 48\); start another stream"),
        (torch.zeros(4, 40, 48, dtype=torch.uint8), ShapeError, r"left frame 2 has shape \(4, 40, 48\)"),
        (torch.zeros(3, 40, 48), InputError, r"left frame 2 has dtype float32 but this stream's frames are uint8"),
        (np.zeros((40, 48, 3), np.uint16), InputError, r"left frame 2 has dtype uint16; expected uint8"),
        ("frame.png", InputError, r"left frame 2 is a str; expected a torch.Tensor"),
    ],
)
def test_a_bad_frame_is_refused_and_the_stream_goes_on(frame, error, message):
    model = tiny_model()
    left, right = random_clip(5)
    expected = [disparity for _, _, disparity in pushed(model.online(lookahead=1, window=3, iters=2), left, right)]
    live = model.online(lookahead=1, window=3, iters=2)
    returned = live.push(left[0], right[0]) + live.push(left[1], right[1])
    with pytest.raises(error, match=message):
        live.push(frame, right[2])
    for index in range(2, 5):
        returned += live.push(left[index], right[index])
    returned += live.close()
    assert [index for index, _ in returned] == list(range(5))
    assert all(torch.equal(disparity, wanted) for (_, disparity), wanted in zip(returned, expected))


def test_a_closed_stream_refuses_pushes_and_closes_once():
    model = tiny_model()
    left, right = random_clip(2)
    live = model.online(lookahead=2, window=3, iters=2)
    assert live.push(left[0], right[0]) == [] and live.push(left[1], right[1]) == []
    assert [index for index, _ in live.close()] == [0, 1]  # a video shorter than the lookahead: one window
    assert live.close() == [] and model.online().close() == []
    with pytest.raises(InputError, match="this online stream is closed"):
        live.push(left[0], right[0])


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "call, message",
    [
        (lambda m: m.online(lookahead=-1), r"lookahead must be an integer >= 0 \(frames a frame waits for; 0: causal"),
        (lambda m: m.online(lookahead=1.5), r"lookahead must be an integer, got 1\.5"),
        (lambda m: m.online(window=0), r"window must be an integer >= 1, got 0"),
        (lambda m: m.predict(*random_clip(2), lookahead=1), r"lookahead applies to the 'online' schedule only"),
        (lambda m: m.predict(*random_clip(2), schedule="online", overlap=1), r"'online' schedule has no overlap"),
        (lambda m: m.stream(*random_clip(2), schedule="online", refine_from=1), r"the 'online' schedule takes none"),
    ],
)
def test_bad_online_settings_are_refused_before_any_work(call, message):
    with pytest.raises(InputError, match=message):
        call(tiny_model())
