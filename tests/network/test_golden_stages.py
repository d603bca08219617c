"""Every stage of the network against the authors' implementation (golden_forward.safetensors).

Tolerances from ../shared/reference/README.md: flows, features and update outputs to 1e-4;
predictions to 1e-3 px max abs and 1e-4 px mean abs.
"""

from __future__ import annotations

import pytest
import torch

from bidastereo.flow import RAFTFlow

pytestmark = pytest.mark.golden
STAGE_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def networks(reference_model):
    return reference_model.network, reference_model.raft


@pytest.fixture(scope="module")
def coarse_scale(networks, golden_forward):
    network, _ = networks
    g = golden_forward
    return network.build_scales(g["fmap_left"], g["fmap_right"], g["flow_forward"], g["flow_backward"], frames=4)[0]


def assert_close(actual, expected, tolerance=STAGE_TOLERANCE):
    error = (actual - expected).abs().max().item()
    assert actual.shape == expected.shape
    assert error <= tolerance, f"max abs error {error:.3g} > {tolerance}"


@torch.inference_mode()
def test_raft_flows(networks, golden_forward):
    _, raft = networks
    forward, backward = RAFTFlow(raft).compute(golden_forward["right"].float(), [0, 1, 2])
    assert_close(forward, golden_forward["flow_forward"])
    assert_close(backward, golden_forward["flow_backward"])


@torch.inference_mode()
def test_feature_maps(networks, golden_forward):
    network, _ = networks
    assert_close(network.encode(golden_forward["left"].float()), golden_forward["fmap_left"])
    assert_close(network.encode(golden_forward["right"].float()), golden_forward["fmap_right"])


@pytest.mark.parametrize("call, window", [("update0_1_16", (1, 9)), ("update1_1_16", (3, 3))])
@torch.inference_mode()
def test_triple_frame_correlation(coarse_scale, golden_forward, call, window):
    """Even iterations use the 1x9 window, odd ones 3x3 (spec section 4)."""
    corr = coarse_scale.correlation(golden_forward[f"{call}.flow_in"], window)
    assert_close(corr, golden_forward[f"{call}.corr"])


@pytest.fixture(scope="module")
def update_calls(networks, golden_forward):
    """The arguments and results of the package's first two update calls (1/16) in ``refine``."""
    network, _ = networks
    g = golden_forward
    calls = []
    original = network.update_block.forward

    def spy(hidden, context, corr, disparity, *rest, **options):
        result = original(hidden, context, corr, disparity, *rest, **options)
        calls.append({"net_in": hidden, "corr": corr, "flow_in": disparity, "net_out": result[0]})
        return result

    network.update_block.forward = spy
    try:
        with torch.inference_mode():
            network.refine(g["fmap_left"], g["fmap_right"], g["flow_forward"], g["flow_backward"], 4, 4)
    finally:
        del network.update_block.forward
    return calls[:2]


def test_disparity_input_has_zero_y(update_calls, golden_forward):
    """The package's update block sees the disparity with its y component zeroed (spec section 4),
    as the authors' did."""
    for index, call in enumerate(update_calls):
        assert call["flow_in"][:, 1].abs().max() == 0, f"call {index}"
        assert_close(call["flow_in"], golden_forward[f"update{index}_1_16.flow_in"])


@pytest.mark.parametrize("call, previous", [("update0_1_16", None), ("update1_1_16", "update0_1_16")])
@torch.inference_mode()
def test_update_module(networks, coarse_scale, golden_forward, call, previous):
    network, _ = networks
    g = golden_forward
    state = None if previous is None else g[f"{previous}.mhs_out"]  # None: the learned initial state
    hidden, mask, delta, new_state = network.update_block(
        g[f"{call}.net_in"], coarse_scale.context, g[f"{call}.corr"], g[f"{call}.flow_in"], state,
        coarse_scale.flow_forward, coarse_scale.flow_backward, 4,
    )
    assert_close(hidden, g[f"{call}.net_out"])
    assert_close(mask, g[f"{call}.mask"])
    assert_close(delta, g[f"{call}.delta"])
    assert_close(new_state, g[f"{call}.mhs_out"])


def test_update_input_of_the_first_call_is_the_pooled_context(coarse_scale, update_calls, golden_forward):
    """The first call starts from the pooled context; each next call from the previous one's output."""
    assert_close(coarse_scale.hidden, golden_forward["update0_1_16.net_in"])
    first, second = update_calls
    assert_close(first["net_in"], golden_forward["update0_1_16.net_in"])
    assert_close(second["net_in"], first["net_out"], 0)
    assert_close(second["net_in"], golden_forward["update1_1_16.net_in"])


@torch.inference_mode()
def test_every_prediction_and_the_final_disparity(networks, golden_forward):
    network, _ = networks
    g = golden_forward
    output = network.refine(
        g["fmap_left"], g["fmap_right"], g["flow_forward"], g["flow_backward"], 4, 4, all_predictions=True
    )
    predictions = torch.stack([p[:, 0] for p in output.predictions])
    assert predictions.shape == g["predictions"].shape  # 2 + 2 + 4 iterations
    error = (predictions - g["predictions"]).abs()
    assert error.max() <= 1e-3 and error.mean() <= 1e-4, (error.max().item(), error.mean().item())
    final = (output.x_flow[:, 0] - g["disparity"]).abs()
    assert final.max() <= 1e-3 and final.mean() <= 1e-4
    assert torch.equal(output.x_flow, output.predictions[-1])


@torch.inference_mode()
def test_end_to_end_from_images(networks, golden_forward):
    """Images -> flows -> features -> cascade, without golden intermediates."""
    network, raft = networks
    g = golden_forward
    left, right = g["left"].float(), g["right"].float()
    forward, backward = RAFTFlow(raft).compute(right, [0, 1, 2])
    output = network.refine(network.encode(left), network.encode(right), forward, backward, 4, 4)
    error = (output.x_flow[:, 0] - g["disparity"]).abs()
    assert error.max() <= 1e-3 and error.mean() <= 1e-4
