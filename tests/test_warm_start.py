"""Warm starts: a push continues the frames it shares with the previous one (issue 35).

The network's pieces (``continue_refinement``, ``start_next_frame``, ``upsample``) are checked
against the cascade they reuse, then the online engine that runs them push by push.
"""

from __future__ import annotations


import pytest
import torch
from model_helpers import random_clip, tiny_config, tiny_model

from bidastereo.errors import InputError
from bidastereo.network import BiDAStereoNet, RefinementState


def window_inputs(network: BiDAStereoNet, frames: int = 4, seed: int = 0):
    """Features, flows and padded images of a random window, as the engine gives them to the network."""
    left, right = random_clip(frames, 32, 48, seed)
    images = (left.float(), right.float())
    with torch.no_grad():
        features = network.encode(torch.cat(images))
    flows = torch.randn(2, frames - 1, 2, 8, 12, generator=torch.Generator().manual_seed(seed)) * 0.5
    return features[:frames], features[frames:], flows[0], flows[1], images


def refined_network(seed: int = 0) -> BiDAStereoNet:
    """The tiny network with an edge refinement whose last layer is not zero (so that it changes the output)."""
    torch.manual_seed(seed)
    network = BiDAStereoNet(tiny_config().with_refinement()).eval()
    with torch.no_grad():
        network.refinement.residual.weight.normal_(0, 0.1)
    return network


@pytest.mark.parametrize("with_refinement", [False, True])
def test_upsampling_where_the_cascade_ended_gives_its_output_bit_for_bit(with_refinement):
    network = refined_network() if with_refinement else tiny_model().network.eval()
    left, right, forward, backward, images = window_inputs(network)
    with torch.no_grad():
        output = network.refine(left, right, forward, backward, 4, 4, images=images if with_refinement else None)
        again = network.upsample(output.finest, images if with_refinement else None)
    assert torch.equal(again, output.x_flow)
    assert output.finest.flow.shape == (4, 2, 8, 12)  # the finest scale (1/4 here), before upsampling


def test_two_warm_calls_of_two_iterations_are_one_of_four():
    """Each call starts the correlation windows' alternation again, so even counts add up exactly."""
    network = tiny_model().network.eval()
    left, right, forward, backward, images = window_inputs(network, seed=1)
    with torch.no_grad():
        start = network.refine(left, right, forward, backward, 4, 2).finest
        twice = network.continue_refinement(left, right, forward, backward, 4, 2, start)
        twice = network.continue_refinement(left, right, forward, backward, 4, 2, twice)
        once = network.continue_refinement(left, right, forward, backward, 4, 4, start)
    for name in ("flow", "hidden", "motion_state"):
        assert torch.equal(getattr(twice, name), getattr(once, name)), name
    assert not torch.equal(once.flow, start.flow)  # the iterations did something


def test_a_new_frame_starts_from_its_predecessor_brought_along_the_flow():
    network = tiny_model().network.eval()
    left, right, forward, backward, images = window_inputs(network, seed=2)
    with torch.no_grad():
        previous = network.refine(left, right, forward, backward, 4, 2).finest[2:3]
        still = network.start_next_frame(previous, left[3:4], torch.zeros(1, 2, 8, 12))
        moved = network.start_next_frame(previous, left[3:4], torch.full((1, 2, 8, 12), 1.0))
        fresh = network.build_scales(left, right, forward, backward, 4)[-1].hidden[3:4]
    # Zero flow: the same disparity and state (bilinear sampling at the pixel centres, to rounding).
    torch.testing.assert_close(still.flow, previous.flow, atol=1e-6, rtol=0)
    torch.testing.assert_close(still.motion_state, previous.motion_state, atol=1e-6, rtol=0)
    assert torch.equal(still.hidden, fresh)  # the GRU state of its own features, as every stage starts
    # One pixel right and down: the frame's pixel (y, x) takes its predecessor's (y + 1, x + 1).
    torch.testing.assert_close(moved.flow[..., :-1, :-1], previous.flow[..., 1:, 1:])


def test_state_selection_and_concatenation_round_trip():
    state = RefinementState(torch.randn(4, 2, 3, 3), torch.randn(4, 5, 3, 3), torch.randn(4, 2, 3, 3))
    again = RefinementState.cat([state[0:1], state[1:3], state[3:4]])
    assert all(torch.equal(getattr(again, n), getattr(state, n)) for n in ("flow", "hidden", "motion_state"))


def pushed(live, left, right):
    returned = []
    for number in range(len(left)):
        returned += [(number, index, disparity) for index, disparity in live.push(left[number], right[number])]
    return returned + [(len(left), index, disparity) for index, disparity in live.close()]


@pytest.mark.parametrize("window, lookahead, frames", [(4, 0, 9), (4, 1, 9), (5, 2, 9), (3, 5, 8), (4, 1, 2), (1, 0, 4)])
def test_warm_frames_come_back_once_in_order_from_the_pushes_of_the_exact_schedule(window, lookahead, frames):
    model = tiny_model()
    left, right = random_clip(frames)
    exact = pushed(model.online(lookahead=lookahead, window=window, iters=2), left, right)
    warm = pushed(model.online(lookahead=lookahead, window=window, iters=2, warm_iters=2), left, right)
    assert [(number, index) for number, index, _ in warm] == [(number, index) for number, index, _ in exact]
    first = min(lookahead, window - 1)  # the first window runs the whole cascade, as the exact schedule's
    for (_, index, disparity), (_, _, wanted) in zip(warm, exact):
        assert disparity.shape == (40, 48) and disparity.dtype == torch.float32 and torch.isfinite(disparity).all()
        assert disparity.untyped_storage().nbytes() == disparity.numel() * 4  # its own memory
        if index <= first - lookahead or frames <= first:
            assert torch.equal(disparity, wanted), index


def test_a_warm_push_runs_the_finest_scale_only_and_upsamples_only_what_it_returns():
    model = tiny_model()
    network = model.network
    calls = {"refine": [], "continue": [], "upsample": []}
    refine, continue_refinement, upsample = network.refine, network.continue_refinement, network.upsample
    network.refine = lambda *a, **k: calls["refine"].append(a[4]) or refine(*a, **k)
    network.continue_refinement = lambda *a, **k: calls["continue"].append((a[4], a[5])) or continue_refinement(*a, **k)
    network.upsample = lambda state, images=None: calls["upsample"].append(len(state.hidden)) or upsample(state, images)
    left, right = random_clip(8)
    live = model.online(lookahead=1, window=4, iters=2, warm_iters=3)
    for index in range(8):
        returned = live.push(left[index], right[index])
        assert len(returned) == (1 if index else 0)
    live.close()
    assert calls["refine"] == [2]  # the first window (frames 0 and 1), through the whole cascade
    assert calls["continue"] == [(3, 3), (4, 3), (4, 3), (4, 3), (4, 3), (4, 3)]  # (frames, iterations) per push
    assert calls["upsample"] == [1] * 6 + [1]  # one returned frame per push, then the last at the close


def test_the_warm_engine_keeps_one_window_of_states():
    model = tiny_model()
    left, right = random_clip(10)
    live = model.online(lookahead=1, window=4, iters=2, warm_iters=2)
    for index in range(10):
        live.push(left[index], right[index])
        kept = list(range(max(0, index - 2), index + 1))
        assert sorted(live._runner.refined) == (kept if index >= 1 else [])
        assert all(state.hidden.untyped_storage().nbytes() == state.hidden.numel() * 4 for state in live._runner.refined.values())


def test_predict_and_stream_run_the_warm_push_engine_and_report_it():
    model = tiny_model()
    left, right = random_clip(7)
    by_push = torch.stack([d for _, _, d in pushed(model.online(lookahead=1, window=3, iters=2, warm_iters=2), left, right)])
    result = model.predict(left, right, schedule="online", lookahead=1, window=3, iters=2, warm_iters=2)
    assert torch.equal(result.disparity, by_push)
    assert result.settings["warm_iters"] == 2 and result.settings["lookahead"] == 1
    exact = model.predict(left, right, schedule="online", lookahead=1, window=3, iters=2, warm_iters=0)
    assert exact.settings["warm_iters"] == 0 and not torch.equal(exact.disparity, by_push)


@pytest.mark.outside_annotations  # a frame of another size: the run-time annotation check would stop it first
def test_a_bad_frame_is_refused_and_the_warm_stream_goes_on():
    model = tiny_model()
    left, right = random_clip(5)
    expected = [d for _, _, d in pushed(model.online(lookahead=1, window=3, iters=2, warm_iters=2), left, right)]
    live = model.online(lookahead=1, window=3, iters=2, warm_iters=2)
    returned = live.push(left[0], right[0]) + live.push(left[1], right[1])
    with pytest.raises(InputError, match="left frame 2 is"):
        live.push(torch.zeros(3, 40, 50, dtype=torch.uint8), right[2])
    for index in range(2, 5):
        returned += live.push(left[index], right[index])
    returned += live.close()
    assert [index for index, _ in returned] == list(range(5))
    assert all(torch.equal(d, wanted) for (_, d), wanted in zip(returned, expected))


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "call, message",
    [
        (lambda m: m.online(warm_iters=-1), r"warm_iters must be an integer >= 0 \(finest-scale iterations per push; 0: "),
        (lambda m: m.online(warm_iters=1.5), r"warm_iters must be an integer, got 1\.5"),
        (lambda m: m.online(warm_iters=2, carry_state=True), r"carry_state=True has no effect with warm_iters"),
        (lambda m: m.predict(*random_clip(2), warm_iters=2), r"warm_iters applies to the 'online' schedule only"),
        (lambda m: m.predict(*random_clip(2), schedule="official", window=2, warm_iters=2),
         r"warm_iters applies to the 'online' schedule only, got warm_iters=2 with 'official'"),
    ],
)
def test_bad_warm_settings_are_refused_before_any_work(call, message):
    with pytest.raises(InputError, match=message):
        call(tiny_model())
