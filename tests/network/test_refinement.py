"""The image-guided edge refinement: off in the paper's networks, the identity when fresh, cheap."""

from __future__ import annotations

import pytest
import torch
from model_helpers import random_clip, tiny_config
from torch.utils.flop_counter import FlopCounterMode

from bidastereo import StereoVideoModel
from bidastereo.config import BiDAStereoConfig, RefinementConfig
from bidastereo.network import BiDAStereoNet
from bidastereo.network.refinement import EdgeRefinement, _photometric_error
from bidastereo.weights import save_trained_weights


def _window(frames: int = 3, size: tuple[int, int] = (16, 16), channels: int = 32, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    features = [torch.randn(frames, channels, *size, generator=generator) for _ in range(2)]
    flows = [torch.randn(frames - 1, 2, *size, generator=generator) for _ in range(2)]
    images = tuple(torch.rand(frames, 3, 4 * size[0], 4 * size[1], generator=generator) * 255 for _ in range(2))
    return features, flows, images


def test_the_paper_configurations_have_no_refinement():
    for config in (BiDAStereoConfig(), BiDAStereoConfig.compact(), BiDAStereoConfig.fast()):
        assert config.stereo.refinement is None
        assert BiDAStereoNet(config).refinement is None
        assert not any(key.startswith("refinement.") for key in BiDAStereoNet(config).state_dict())


@torch.inference_mode()
def test_a_fresh_refinement_is_the_identity_on_the_network_it_is_added_to():
    torch.manual_seed(0)
    plain = BiDAStereoNet(tiny_config()).eval()
    refined = BiDAStereoNet(tiny_config().with_refinement()).eval()
    refined.load_state_dict({**refined.state_dict(), **plain.state_dict()})
    (left, right), (forward, backward), images = _window()
    before = plain.refine(left, right, forward, backward, 3, iters=2, all_predictions=True)
    after = refined.refine(left, right, forward, backward, 3, iters=2, all_predictions=True, images=images)
    assert torch.equal(before.x_flow, after.x_flow)
    assert len(after.predictions) == len(before.predictions) + 1  # the refined one is supervised too
    assert torch.equal(after.predictions[-1], after.x_flow)


@torch.inference_mode()
def test_a_trained_residual_changes_the_disparity_and_images_are_required():
    torch.manual_seed(1)
    network = BiDAStereoNet(tiny_config().with_refinement()).eval()
    (left, right), (forward, backward), images = _window()
    fresh = network.refine(left, right, forward, backward, 3, iters=2, images=images).x_flow
    torch.nn.init.normal_(network.refinement.residual.weight, std=0.1)
    trained = network.refine(left, right, forward, backward, 3, iters=2, images=images).x_flow
    assert trained.shape == fresh.shape and not torch.allclose(trained, fresh)
    with pytest.raises(ValueError, match="needs images"):
        network.refine(left, right, forward, backward, 3, iters=2)


def test_gradients_reach_every_refinement_parameter():
    torch.manual_seed(2)
    refinement = EdgeRefinement(RefinementConfig())
    disparity = (torch.rand(2, 1, 32, 48) * 10).requires_grad_()
    left, right = torch.rand(2, 3, 32, 48) * 255, torch.rand(2, 3, 32, 48) * 255
    refinement(disparity, left, right).square().mean().backward()
    assert refinement.residual.weight.grad.abs().sum() > 0  # the zero layer learns first
    torch.nn.init.normal_(refinement.residual.weight, std=0.1)
    refinement.zero_grad()
    refinement(disparity, left, right).square().mean().backward()
    for name, parameter in refinement.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


@pytest.mark.parametrize("resolution", [1, 2])
def test_both_resolutions_keep_the_frame_size(resolution):
    refinement = EdgeRefinement(RefinementConfig(resolution=resolution, dilations=(1, 2)))
    torch.nn.init.normal_(refinement.residual.weight, std=0.1)
    disparity = torch.rand(1, 1, 24, 40) * 5
    out = refinement(disparity, torch.rand(1, 3, 24, 40) * 255, torch.rand(1, 3, 24, 40) * 255)
    assert out.shape == disparity.shape and out.dtype == torch.float32


def test_the_photometric_error_is_zero_at_the_true_disparity_and_not_elsewhere():
    """A right view that is the left one shifted by 3 px matches at disparity 3 (inside the frame)."""
    torch.manual_seed(3)
    left = torch.rand(1, 3, 16, 32) * 255
    right = torch.roll(left, -3, dims=-1)  # right(x) = left(x + 3): right(x - 3) = left(x)
    inside = (slice(None), slice(None), slice(None), slice(4, -4))
    right_error = _photometric_error(torch.full((1, 1, 16, 32), 3.0), left, right)
    wrong_error = _photometric_error(torch.full((1, 1, 16, 32), 5.0), left, right)
    assert right_error[inside].abs().max() < 1e-4
    assert wrong_error[inside].mean() > 0.1


def test_the_config_round_trips_and_old_configs_load_without_one():
    config = BiDAStereoConfig.fast().with_refinement(RefinementConfig(channels=8, dilations=(1, 3)))
    assert BiDAStereoConfig.from_dict(config.to_dict()) == config
    old = BiDAStereoConfig.fast().to_dict()
    del old["stereo"]["refinement"]  # a file saved before the field existed
    assert BiDAStereoConfig.from_dict(old) == BiDAStereoConfig.fast()


@pytest.mark.parametrize(
    "fields, message",
    [({"resolution": 4}, "resolution must be 1 or 2"), ({"dilations": (1, 0)}, "dilations must be >= 1"),
     ({"channels": 0}, "widths must be positive"), ({"disparity_scale": 0.0}, "disparity_scale must be > 0")],
)
def test_bad_refinement_configs_are_one_clear_error(fields, message):
    with pytest.raises(ValueError, match=message):
        RefinementConfig(**fields)


@pytest.mark.slow
@torch.inference_mode()
def test_the_fast_network_with_refinement_stays_within_15_gflop_a_frame_at_256x320():
    """Issue 33's budget, counted with torch's FLOP counter over encoder, cascade and refinement."""
    network = BiDAStereoNet(BiDAStereoConfig.fast().with_refinement()).eval()
    frames = 3
    images = tuple(torch.rand(frames, 3, 256, 320) * 255 for _ in range(2))
    flows = [torch.zeros(frames - 1, 2, 64, 80) for _ in range(2)]
    with FlopCounterMode(display=False) as counter:
        features = network.encode(torch.cat(images))
        network.refine(features[:frames], features[frames:], *flows, frames, iters=8, images=images)
    with FlopCounterMode(display=False) as refinement_only:
        network.refinement(torch.rand(frames, 1, 256, 320), *images)
    per_frame = counter.get_total_flops() / frames / 1e9
    assert per_frame < 15.0
    assert refinement_only.get_total_flops() / frames / 1e9 < 1.0  # the stage itself: about 0.67


def test_a_refined_checkpoint_round_trips_through_from_pretrained_and_predict(tmp_path):
    """The file records the refinement; predict runs it (padded frames in, cropped disparity out)."""
    torch.manual_seed(4)
    network = BiDAStereoNet(BiDAStereoConfig.fast().with_refinement()).eval()
    torch.nn.init.normal_(network.refinement.residual.weight, std=0.05)
    path = save_trained_weights(tmp_path / "refined.safetensors", network, flow="dis", recommended={"iters": 2})
    model = StereoVideoModel.from_pretrained(path)
    assert model.config.stereo.refinement == RefinementConfig()
    left, right = random_clip(3, 60, 90)  # padded to 64x96 inside
    refined = model.predict(left, right, window=3).disparity
    assert refined.shape == (3, 60, 90) and torch.isfinite(refined).all()
    torch.nn.init.zeros_(model.network.refinement.residual.weight)
    torch.nn.init.zeros_(model.network.refinement.residual.bias)
    identity = model.predict(left, right, window=3).disparity
    plain = BiDAStereoNet(BiDAStereoConfig.fast()).eval()
    plain.load_state_dict({k: v for k, v in model.network.state_dict().items() if not k.startswith("refinement.")})
    unrefined = StereoVideoModel(plain, None, flow="dis", device="cpu").predict(left, right, window=3, iters=2).disparity
    assert torch.equal(identity, unrefined)
    assert not torch.allclose(refined, unrefined)
