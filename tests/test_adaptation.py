"""Adaptation without ground truth: the losses' properties, the proxy labels, the options, and
``StereoVideoModel.adapt`` / ``bidastereo adapt`` end to end on a tiny synthetic clip (the
original model untouched, the same seed giving the same weights, exact resume, one clear
error for each bad input)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from bidastereo import StereoVideoModel
from bidastereo.adaptation import AdaptOptions, Footage, FootageCrops, prepare_footage
from bidastereo.adaptation.losses import (
    masked_mean,
    photometric_loss,
    smoothness_loss,
    ssim,
    temporal_loss,
    visible,
    warp_right_to_left,
)
from bidastereo.adaptation.proxy import disparity_range, left_right_consistent, proxy_labels
from bidastereo.apps.cli import main
from bidastereo.errors import CheckpointError, InputError
from bidastereo.training.synthetic import SceneOptions, generate_clip
from bidastereo.weights import read_trained_metadata


def noise_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random texture, RGB uint8: every pixel distinguishable from its neighbours."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (height // 2 + 1, width // 2 + 1, 3)).astype(np.float32)
    import cv2

    return np.clip(cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR), 0, 255).astype(np.uint8)


def shifted_pair(shift: int, height: int = 64, width: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """``(left, right)`` with ``right(x) = left(x + shift)``: disparity ``shift`` everywhere."""
    scene = noise_image(height, width + shift)
    return scene[:, :width], scene[:, shift : shift + width]


def as_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(image).permute(2, 0, 1)[None].float()


# ----------------------------------------------------------------------------- losses
def test_zero_disparity_warps_the_right_view_unchanged():
    right = as_tensor(noise_image(32, 48))
    torch.testing.assert_close(warp_right_to_left(right, torch.zeros(1, 32, 48)), right, rtol=1e-5, atol=1e-3)  # grid_sample rounds


def test_identical_views_have_zero_photometric_loss_at_zero_disparity():
    view = as_tensor(noise_image(32, 48))
    assert float(photometric_loss(view, view, torch.zeros(1, 32, 48))) == pytest.approx(0.0, abs=1e-6)


def test_ssim_of_an_image_with_itself_is_one():
    image = as_tensor(noise_image(24, 24)) / 255
    torch.testing.assert_close(ssim(image, image), torch.ones_like(image))


@pytest.mark.parametrize("shift", [3, 7])
def test_the_photometric_loss_is_lowest_at_the_true_shift(shift: int):
    left, right = (as_tensor(view) for view in shifted_pair(shift))
    losses = [float(photometric_loss(left, right, torch.full((1, 64, 128), float(d)))) for d in range(2 * shift + 1)]
    assert int(np.argmin(losses)) == shift


def test_visible_hides_the_background_a_nearer_surface_covers():
    disparity = torch.full((1, 4, 64), 2.0)
    disparity[..., 20:40] = 8.0  # a near surface: its pixel 20 lands on 12 in the right view
    seen = visible(disparity)[0, 0]
    assert not seen[:2].any()  # lands outside the right image
    assert seen[2:16].all()  # background left of the covered strip (within the 1 px tolerance)
    assert not seen[16:20].any()  # background whose right-view place the surface covers
    assert seen[20:].all()


def test_smoothness_is_zero_for_a_constant_disparity_and_ignores_the_scale():
    image = as_tensor(noise_image(32, 48))
    assert float(smoothness_loss(torch.full((1, 32, 48), 5.0), image)) == 0.0
    ramp = torch.linspace(1, 9, 48).expand(1, 32, 48)
    torch.testing.assert_close(smoothness_loss(ramp, image), smoothness_loss(3 * ramp, image))


def test_the_temporal_loss_is_zero_for_a_still_scene_and_counts_a_change():
    frames = torch.full((3, 16, 16), 4.0)
    still = torch.zeros(2, 2, 16, 16)
    assert float(temporal_loss(frames, still, still, 3)) == 0.0
    frames[2] += 1.0
    assert float(temporal_loss(frames, still, still, 3)) == pytest.approx(0.5)


def test_masked_mean_of_an_empty_mask_is_zero():
    assert float(masked_mean(torch.ones(3, 3), torch.zeros(3, 3, dtype=torch.bool))) == 0.0


# ----------------------------------------------------------------------------- proxy labels
def test_sgbm_proxy_labels_find_the_shift_where_they_are_confident():
    left, right = shifted_pair(6)
    labels = proxy_labels(left, right, disparity_range(6, 128))
    assert labels.share > 0.5
    np.testing.assert_allclose(labels.disparity[labels.confident], 6.0, atol=0.5)


def test_the_left_right_check_rejects_what_the_right_view_does_not_confirm():
    left_disparity = np.full((1, 10), 2.0, dtype=np.float32)
    right_disparity = np.full((1, 10), 2.0, dtype=np.float32)
    right_disparity[0, 5] = 6.0  # pixel 7 of the left view lands on 5
    consistent = left_right_consistent(left_disparity, right_disparity)
    assert not consistent[0, 7] and not consistent[0, :2].any() and consistent[0, 2:7].all()


def test_disparity_range_is_a_multiple_of_16_within_half_the_width():
    assert disparity_range(10, 640) == 16
    assert disparity_range(40, 640) == 64
    assert disparity_range(400, 320) == 160


# ----------------------------------------------------------------------------- options and footage
@pytest.mark.parametrize(
    "changes, message",
    [
        ({"photometric": -1.0}, "photometric"),
        ({"proxy": float("nan")}, "proxy"),
        ({"photometric": 0, "proxy": 0, "smoothness": 0, "temporal": 0, "anchor": 0}, "nothing to train"),
        ({"crop": (100, 128)}, "multiples of 32"),
        ({"iters": 3}, "even"),
        ({"frames": 1}, "frames"),
        ({"precision": "fp8"}, "precision"),
        ({"learning_rate": 0}, "learning_rate"),
        ({"max_disagreement": -0.1}, "max_disagreement"),
    ],
)
def test_bad_options_are_refused_with_their_name(changes: dict, message: str):
    with pytest.raises(InputError, match=message):
        AdaptOptions(**changes)


def test_crops_are_the_same_for_the_same_step_and_seed():
    clip = generate_clip(1, SceneOptions(height=64, width=96, frames=6))
    footage = Footage(clip.left, clip.right)
    labels = np.zeros((6, 64, 96), np.float32)
    crops = FootageCrops(footage, labels, labels > 0, labels, frames=3, crop=(64, 64), seed=4)
    first, again, other = crops.batch(5), crops.batch(5), crops.batch(6)
    assert torch.equal(first.left, again.left) and first.left.shape == (1, 3, 3, 64, 64)
    assert not torch.equal(first.left, other.left) or not torch.equal(first.right, other.right)


def test_footage_where_sgbm_and_the_model_disagree_is_refused_unless_the_guard_is_off():
    """Where SGBM is confident and the starting model differs from it by more than 3 px on most
    pixels, a photometric matcher is confidently wrong (the repeating patterns where adapting
    harmed): refused, naming the share, unless max_disagreement allows it."""
    left, right = shifted_pair(6)
    pairs = [(as_tensor(left)[0], as_tensor(right)[0])] * 4

    def wrong(left_views: np.ndarray, right_views: np.ndarray) -> torch.Tensor:
        return torch.full(left_views.shape[:3], 20.0)  # the truth is 6 px everywhere

    def right_answer(left_views: np.ndarray, right_views: np.ndarray) -> torch.Tensor:
        return torch.full(left_views.shape[:3], 6.0)

    options = AdaptOptions(frames=3, crop=(64, 64))
    with pytest.raises(InputError, match=r"disagree by more than 3 px on 100% of the pixels where SGBM is confident"):
        prepare_footage(pairs, wrong, options)
    allowed = prepare_footage(pairs, wrong, AdaptOptions(frames=3, crop=(64, 64), max_disagreement=1))
    assert allowed.card["sgbm_disagreement"] == 1.0
    assert prepare_footage(pairs, right_answer, options).card["sgbm_disagreement"] < 0.05


# ----------------------------------------------------------------------------- model.adapt
@pytest.fixture(scope="module")
def clip():
    return generate_clip(5, SceneOptions(height=64, width=128, frames=6))


@pytest.fixture(scope="module")
def fast_model() -> StereoVideoModel:
    return StereoVideoModel.from_pretrained("bidastereo-fast", device="cpu")


def state_of(model: StereoVideoModel) -> dict[str, torch.Tensor]:
    return {name: value.clone() for name, value in model.network.state_dict().items()}


TINY = {"crop": (64, 96), "options": AdaptOptions(frames=3)}


@pytest.mark.slow
def test_adapt_returns_a_new_model_and_leaves_the_original_as_it_was(clip, fast_model):
    before = state_of(fast_model)
    progress = []
    adapted = fast_model.adapt(clip.left, clip.right, steps=2, progress=lambda done, total: progress.append((done, total)), **TINY)
    assert all(torch.equal(before[name], value) for name, value in fast_model.network.state_dict().items())
    assert any(not torch.equal(before[name], value) for name, value in adapted.network.state_dict().items())
    assert progress == [(1, 2), (2, 2)]
    card = adapted.metadata["adaptation"]
    assert card["steps"] == 2 and card["footage"]["frames"] == 6 and card["options"]["crop"] == (64, 96)
    assert [entry["step"] for entry in card["losses"]] == [1, 2]
    assert {"photometric", "proxy", "smoothness", "temporal", "anchor", "epe"} <= card["losses"][0].keys()
    assert "adaptation" not in fast_model.metadata
    assert adapted.predict(clip.left, clip.right).disparity.shape == (6, 64, 128)


@pytest.mark.slow
def test_the_same_seed_gives_the_same_weights_and_a_resumed_run_the_same_as_one_that_never_stopped(clip, fast_model, tmp_path):
    straight = fast_model.adapt(clip.left, clip.right, steps=3, **TINY)
    again = fast_model.adapt(clip.left, clip.right, steps=3, **TINY)
    first_half = fast_model.adapt(clip.left, clip.right, steps=1, folder=tmp_path / "run", **TINY)
    resumed = fast_model.adapt(clip.left, clip.right, steps=3, folder=tmp_path / "run", **TINY)
    for name, value in straight.network.state_dict().items():
        assert torch.equal(value, again.network.state_dict()[name]), name
        assert torch.equal(value, resumed.network.state_dict()[name]), name
    assert first_half.metadata["adaptation"]["steps"] == 1
    assert resumed.metadata["adaptation"]["losses"] == straight.metadata["adaptation"]["losses"]


@pytest.mark.slow
def test_a_run_folder_of_other_footage_is_refused(clip, fast_model, tmp_path):
    fast_model.adapt(clip.left, clip.right, steps=1, folder=tmp_path / "run", **TINY)
    with pytest.raises(CheckpointError, match="another recipe"):
        fast_model.adapt(clip.left[::-1].copy(), clip.right[::-1].copy(), steps=2, folder=tmp_path / "run", **TINY)


def test_footage_too_short_too_small_or_without_texture_gets_one_clear_error(clip, fast_model):
    with pytest.raises(InputError, match="has 2 frames"):
        fast_model.adapt(clip.left[:2], clip.right[:2], steps=1, **TINY)
    with pytest.raises(InputError, match="at least 64x64"):
        fast_model.adapt(clip.left[:, :48], clip.right[:, :48], steps=1, **TINY)
    flat = np.full((4, 64, 128, 3), 128, np.uint8)
    with pytest.raises(InputError, match="too little texture"):
        fast_model.adapt(flat, flat, steps=1, **TINY)
    with pytest.raises(InputError, match="larger than the footage"):
        fast_model.adapt(clip.left, clip.right, steps=1, crop=(128, 128), options=AdaptOptions(frames=3))
    with pytest.raises(InputError, match="steps"):
        fast_model.adapt(clip.left, clip.right, steps=0, **TINY)


# ----------------------------------------------------------------------------- bidastereo adapt
@pytest.fixture(scope="module")
def clip_folders(tmp_path_factory, clip) -> Path:
    from bidastereo.training.synthetic import save_clip

    folder = tmp_path_factory.mktemp("footage")
    save_clip(clip, folder)
    return folder


def adapt_command(folder: Path, out: Path, *extra: str) -> int:
    return main([
        "adapt", str(folder / "left"), str(folder / "right"), "--checkpoint", "bidastereo-fast", "--out", str(out),
        "--steps", "2", "--crop", "64x96", "--frames", "3", "--threads", "1", "--no-progress", *extra,
    ])  # fmt: skip


def test_the_command_writes_weights_with_a_card_that_predict_loads(clip_folders, tmp_path, capsys):
    out = tmp_path / "adapted.safetensors"
    assert adapt_command(clip_folders, out) == 0
    assert "wrote" in capsys.readouterr().out
    assert not (tmp_path / "adapted.safetensors.run").exists()  # the default run folder goes once the file is written
    card = read_trained_metadata(out).metadata["adaptation"]
    assert card["base_checkpoint"] == "bidastereo-fast" and card["steps"] == 2
    assert card["footage"]["names"] == [str(clip_folders / "left"), str(clip_folders / "right")]
    assert len(card["footage"]["sha256"]) == 64 and card["losses"]
    assert main(["predict", str(clip_folders / "left"), str(clip_folders / "right"), "--checkpoint", str(out),
                 "--out", str(tmp_path / "prediction"), "--threads", "1"]) == 0  # fmt: skip
    assert len(list((tmp_path / "prediction" / "disparity").glob("*.npy"))) == 6
    assert adapt_command(clip_folders, out) == 2  # the file exists
    assert "--overwrite" in capsys.readouterr().err
    again = tmp_path / "again.safetensors"
    assert adapt_command(clip_folders, again, "--run-dir", str(tmp_path / "kept")) == 0
    assert (tmp_path / "kept" / "checkpoint.pt").exists()
    digest = [hashlib.sha256(path.read_bytes()).hexdigest() for path in (out, again)]
    assert digest[0] == digest[1]  # the same seed and threads give the same file


def test_the_command_writes_nothing_for_bad_footage(clip_folders, tmp_path, capsys):
    out = tmp_path / "adapted.safetensors"
    assert adapt_command(clip_folders, out, "--frames", "9") == 2
    assert "6 frames" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "adapted.safetensors.run").exists()
    assert adapt_command(tmp_path / "nothing", out) == 2
    assert not out.exists()
    assert adapt_command(clip_folders, tmp_path / "adapted.pt") == 2
    assert ".safetensors" in capsys.readouterr().err
