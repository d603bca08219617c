"""The cascade beyond the golden clip: several videos per batch, narrower configurations."""

from __future__ import annotations

import pytest
import torch
from model_helpers import tiny_config

from bidastereo.config import BiDAStereoConfig, EncoderConfig, StereoConfig
from bidastereo.errors import InputError
from bidastereo.network import RAFT, BiDAStereoNet


@torch.inference_mode()
def test_each_video_of_a_batch_uses_its_own_right_bank():
    """The authors' bank flattening is right only for one video; here b videos = b separate calls."""
    torch.manual_seed(0)
    network = BiDAStereoNet(tiny_config()).eval()
    frames, size = 3, (8, 8)
    left, right = torch.randn(2 * frames, 32, *size), torch.randn(2 * frames, 32, *size)
    forward, backward = torch.randn(2 * (frames - 1), 2, *size), torch.randn(2 * (frames - 1), 2, *size)
    batched = network.refine(left, right, forward, backward, frames, iters=2).x_flow
    for video in range(2):
        f, p = slice(video * frames, (video + 1) * frames), slice(video * (frames - 1), (video + 1) * (frames - 1))
        alone = network.refine(left[f], right[f], forward[p], backward[p], frames, iters=2).x_flow
        torch.testing.assert_close(batched[f], alone, atol=1e-5, rtol=1e-5)


@torch.inference_mode()
def test_a_narrower_configuration_needs_no_code_change():
    config = tiny_config()
    network, raft = BiDAStereoNet(config).eval(), RAFT(config.raft).eval()
    assert sum(p.numel() for p in network.parameters()) < 0.05 * sum(p.numel() for p in BiDAStereoNet().parameters())
    images = torch.rand(2, 3, 128, 128) * 255
    flow = raft(images[:1], images[1:])
    assert flow.shape == (1, 2, 128, 128)
    features = network.encode(images)
    assert features.shape == (2, 32, 32, 32)
    zero = torch.zeros(1, 2, 32, 32)
    output = network.refine(features, features, zero, zero, 2, iters=2, all_predictions=True)
    assert output.x_flow.shape == (2, 1, 128, 128) and len(output.predictions) == 4
    assert output.coarsest_motion_state.shape == (2, config.stereo.motion_state_dim, 8, 8)


def test_configs_are_frozen_and_validated():
    config = BiDAStereoConfig()
    with pytest.raises(AttributeError):
        config.iters = 4  # type: ignore[misc]
    with pytest.raises(ValueError, match="hidden_dim \\+ context_dim must equal"):
        StereoConfig(encoder=EncoderConfig(output_dim=128))
    with pytest.raises(ValueError, match="same number of offsets"):
        StereoConfig(correlation_windows=((1, 9), (3, 5)))


def test_defaults_are_the_official_architecture():
    config = BiDAStereoConfig()
    assert config.iters == 20 and config.raft.iters == 10
    assert config.stereo.correlation_windows == ((1, 9), (3, 3)) and config.stereo.motion_state_dim == 48
    assert sum(p.numel() for p in RAFT(config.raft).parameters()) == 5_257_536  # spec section 8


def test_the_upsampling_rate_follows_from_the_finest_scale():
    assert StereoConfig().upsample_rate == 4 and StereoConfig(scales=(16, 8)).upsample_rate == 8
    assert BiDAStereoConfig.fast().to_dict()["stereo"]["upsample_rate"] == 8  # saved configs keep the value
    assert StereoConfig(scales=(16, 8), upsample_rate=8) == StereoConfig(scales=(16, 8))
    with pytest.raises(InputError, match=r"upsample_rate \(4\) must equal the finest scale \(8\)"):
        StereoConfig(scales=(16, 8), upsample_rate=4)
