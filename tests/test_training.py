"""Training: the paper's loss, learning, exact resume, stream training and clear errors on bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from model_helpers import tiny_config

from bidastereo.errors import CheckpointError, InputError, ShapeError
from bidastereo.network import BiDAStereoNet
from bidastereo.training.synthetic import SceneOptions, generate_clip
from bidastereo.training import (
    CHECKPOINT_NAME,
    LOG_NAME,
    Recipe,
    Trainer,
    clips_to_batch,
    sequence_loss,
)


@pytest.fixture()
def tiny_recipe(tmp_path) -> Recipe:
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(tiny_config().to_dict()))
    return Recipe(
        config=str(path), steps=4, frames=3, height=64, width=64, iters=2, precision="fp32",
        validation_clips=1, validate_every=2, checkpoint_every=2, scene={"disparity_range": [1.0, 12.0]},
    )


def test_sequence_loss_weights_later_predictions_more():
    target = torch.full((2, 4, 4), 3.0)
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    exact = -target.unsqueeze(1)
    off_by_one = exact - 1.0  # disparity 4 instead of 3
    # N = 3 predictions; only prediction i is wrong (by 1 px): the loss is 0.9 ** (2 - i).
    for i, weight in enumerate((0.81, 0.9, 1.0)):
        predictions = [off_by_one if j == i else exact for j in range(3)]
        assert sequence_loss(predictions, target, valid) == pytest.approx(weight)


def test_sequence_loss_ignores_unsupervised_pixels():
    target = torch.zeros(1, 2, 2)
    valid = torch.tensor([[[True, False], [False, False]]])
    prediction = torch.tensor([[[[-1.0, -100.0], [-100.0, -100.0]]]])
    assert sequence_loss([prediction], target, valid) == pytest.approx(1.0)


def test_temporal_loss_is_zero_for_a_steady_error_and_counts_flicker():
    """The temporal term sees only an error that changes between frames: a constant 1 px offset
    adds nothing, an offset alternating 0, 1, 0 adds 1 px per pair (times the weight)."""
    target = torch.arange(6.0).repeat_interleave(4).reshape(6, 2, 2)  # 2 clips of 3 frames, moving
    valid = torch.ones(6, 2, 2, dtype=torch.bool)
    steady = -(target + 1.0).unsqueeze(1)
    plain = sequence_loss([steady], target, valid)
    assert sequence_loss([steady], target, valid, frames=3, temporal_weight=2.0) == pytest.approx(float(plain))
    flicker = -(target + torch.tensor([0.0, 1.0, 0.0]).repeat(2).reshape(6, 1, 1)).unsqueeze(1)
    per_frame = float(sequence_loss([flicker], target, valid))
    assert per_frame == pytest.approx(1 / 3)
    assert sequence_loss([flicker], target, valid, frames=3, temporal_weight=2.0) == pytest.approx(per_frame + 2.0)


def test_temporal_loss_skips_pairs_with_an_unsupervised_frame_and_needs_whole_clips():
    target = torch.zeros(2, 1, 2)
    valid = torch.tensor([[[True, True]], [[True, False]]])
    prediction = torch.tensor([[[[0.0, 0.0]]], [[[-1.0, -50.0]]]])  # frame 1 is 1 px off, 50 where unsupervised
    loss = sequence_loss([prediction], target, valid, frames=2, temporal_weight=1.0)
    assert loss == pytest.approx(1 / 3 + 1.0)  # per-frame: 1 px over 3 pixels; temporal: the one valid pair
    # Unsupervised ground truth is any finite number (nan_to_num of -inf and inf): no overflow leaks in.
    big = torch.finfo(torch.float32).max
    extreme = torch.tensor([[[-big, 0.0]], [[big, 0.0]]])
    supervised = torch.tensor([[[False, True]], [[False, True]]])
    assert sequence_loss([torch.zeros(2, 1, 1, 2)], extreme, supervised, frames=2, temporal_weight=1.0) == 0.0
    with pytest.raises(ShapeError, match="whole clips of 3"):
        sequence_loss([prediction], target, valid, frames=3, temporal_weight=1.0)
    with pytest.raises(InputError, match="temporal_weight"):
        Recipe(temporal_weight=-1.0)


class _FixedData:
    """The same clip every step: a tiny network must be able to fit it. Seed 3 has varied
    disparity (1.9 to 11.5 px): the best constant disparity is 3.3 px off on average."""

    def __init__(self, recipe: Recipe) -> None:
        options = SceneOptions(height=recipe.height, width=recipe.width, frames=recipe.clip_frames, disparity_range=(2.0, 10.0))
        self.fixed = clips_to_batch([generate_clip(3, options)], recipe.max_disparity)

    def batch(self, step: int):
        return self.fixed


@pytest.mark.slow
def test_a_few_dozen_steps_lower_the_loss_and_beat_a_constant_disparity(tiny_recipe, tmp_path):
    """Learning per-pixel disparity, not an offset: a network that can only learn a constant
    (the best one for an L1 error is the median) does not pass. Measured: EPE 7.7 px at the first
    step, 1.6 px over the last five, against 3.3 px of the median."""
    recipe = Recipe(**{**tiny_recipe.__dict__, "steps": 40, "learning_rate": 2e-3, "validate_every": 1000})
    data = _FixedData(recipe)
    supervised = data.fixed.disparity[data.fixed.valid]
    constant_epe = float((supervised - supervised.median()).abs().mean())
    assert constant_epe > 3.0  # the clip's disparity is varied, so an offset cannot pass
    trainer = Trainer(recipe, tmp_path / "run", data=data)
    records = [trainer.step() for _ in range(40)]
    losses, errors = [r["loss"] for r in records], [r["epe"] for r in records]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    assert np.mean(errors[-5:]) < 0.75 * constant_epe, (np.mean(errors[-5:]), constant_epe)


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted_run(tiny_recipe, tmp_path):
    whole = Trainer(tiny_recipe, tmp_path / "whole")
    whole.run(progress=False)
    first = Trainer(tiny_recipe, tmp_path / "split")
    first.run(progress=False, until=lambda: first.state.step >= 2)
    assert first.state.step == 2 and (tmp_path / "split" / CHECKPOINT_NAME).exists()
    resumed = Trainer(tiny_recipe, tmp_path / "split")  # a new process would do the same
    assert resumed.state.step == 2
    resumed.run(progress=False)
    expected, actual = whole.state.network.state_dict(), resumed.state.network.state_dict()
    assert all(torch.equal(expected[k], actual[k]) for k in expected)
    log = [json.loads(line) for line in (tmp_path / "split" / LOG_NAME).read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert "validation_epe" in log[1] and np.isfinite(log[1]["validation_epe"])


def test_resume_with_another_recipe_is_refused(tiny_recipe, tmp_path):
    trainer = Trainer(tiny_recipe, tmp_path)
    trainer.run(progress=False, until=lambda: trainer.state.step >= 2)
    changed = Recipe(**{**tiny_recipe.__dict__, "learning_rate": 1e-5})
    with pytest.raises(CheckpointError, match="learning_rate"):
        Trainer(changed, tmp_path)


@pytest.mark.slow
def test_stream_training_carries_the_first_windows_state(tiny_recipe, tmp_path, monkeypatch):
    recipe = Recipe(**{**tiny_recipe.__dict__, "stream_training": True, "overlap": 1})
    assert recipe.clip_frames == 5
    trainer = Trainer(recipe, tmp_path)
    seen = []
    original = BiDAStereoNet.refine

    def spy(self, *args, initial_motion_state=None, **kwargs):
        seen.append(initial_motion_state)
        output = original(self, *args, initial_motion_state=initial_motion_state, **kwargs)
        seen.append(output.coarsest_motion_state)
        return output

    monkeypatch.setattr(BiDAStereoNet, "refine", spy)
    fresh = trainer.state.network.initial_motion_state(1, 1, 1)[0, :, 0, 0].detach().clone()  # before the step updates it
    record = trainer.step()
    assert np.isfinite(record["loss"])
    first_initial, first_state, second_initial, _ = seen
    assert first_initial is None
    # The shared frame (first window's last) enters the second window with the carried state.
    assert torch.equal(second_initial[0], first_state[-1].detach())
    assert torch.equal(second_initial[1], fresh[:, None, None].expand_as(second_initial[1]))


@pytest.mark.slow
def test_bf16_autocast_trains_on_cpu(tiny_recipe, tmp_path):
    # Windows of 5 frames: oneDNN's bf16 backward of the temporal 5-tap convolutions gives NaN
    # weight gradients on shorter windows (the step is then skipped, see the next test).
    recipe = Recipe(**{**tiny_recipe.__dict__, "precision": "bf16", "frames": 5})
    trainer = Trainer(recipe, tmp_path)
    before = {k: v.clone() for k, v in trainer.state.network.state_dict().items()}
    record = trainer.step()
    assert np.isfinite(record["loss"]) and "skipped" not in record
    # The network that trained keeps float32 weights (autocast computes in bf16, the update is float32).
    parameters = dict(trainer.state.network.named_parameters())
    assert all(p.dtype == torch.float32 for p in parameters.values())
    assert any(not torch.equal(before[k], p) for k, p in parameters.items())  # the step did update them


def test_fp16_on_cpu_is_refused_before_any_step(tiny_recipe, tmp_path):
    recipe = Recipe(**{**tiny_recipe.__dict__, "precision": "fp16"})
    with pytest.raises(InputError, match="fp16.*CUDA"):
        Trainer(recipe, tmp_path)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(height=60), "multiples of 32"),
        (dict(frames=1), "at least 2 frames"),
        (dict(iters=3), "even"),
        (dict(precision="int8"), "precision"),
        (dict(scene={"colour": 1}), "unknown scene options"),
        (dict(steps=0), "steps"),
    ],
)
def test_bad_recipes_are_clear_errors(tiny_recipe, change, message):
    with pytest.raises(InputError, match=message):
        Recipe(**{**tiny_recipe.__dict__, **change})


def test_fine_tuning_from_a_checkpoint_of_another_config_is_refused(tiny_recipe, tmp_path):
    from bidastereo import BiDAStereoConfig
    from bidastereo.weights import save_checkpoint

    other = BiDAStereoNet(BiDAStereoConfig.compact())
    save_checkpoint(other.state_dict(), tmp_path / "other.safetensors")
    recipe = Recipe(**{**tiny_recipe.__dict__, "init": str(tmp_path / "other.safetensors")})
    with pytest.raises(CheckpointError):
        Trainer(recipe, tmp_path / "run")


@pytest.mark.slow
def test_fine_tuning_starts_from_the_given_weights(tiny_recipe, tmp_path):
    from bidastereo.weights import save_checkpoint

    torch.manual_seed(123)
    start = BiDAStereoNet(tiny_config())
    save_checkpoint(start.state_dict(), tmp_path / "start.safetensors")
    recipe = Recipe(**{**tiny_recipe.__dict__, "init": str(tmp_path / "start.safetensors")})
    network = Trainer(recipe, tmp_path / "run").state.network
    assert all(torch.equal(v, network.state_dict()[k]) for k, v in start.state_dict().items())


# ----------------------------------------------------------------------------- the user's own data
def _write_sequence(folder, frames=4, height=64, width=64, disparity_size=None, maps=None):
    from bidastereo.training.synthetic import save_clip

    clip = generate_clip(3, SceneOptions(height=height, width=width, frames=frames))
    save_clip(clip, folder)
    if disparity_size is not None:
        for path in sorted((folder / "disparity").iterdir()):
            np.save(path, np.zeros(disparity_size, np.float32))
    if maps is not None:
        for path in sorted((folder / "disparity").iterdir())[maps:]:
            path.unlink()
    return clip


@pytest.mark.slow
def test_folder_data_trains_on_the_users_sequences(tiny_recipe, tmp_path):
    clip = _write_sequence(tmp_path / "data" / "seq0")
    recipe = Recipe(**{**tiny_recipe.__dict__, "data": str(tmp_path / "data")})
    trainer = Trainer(recipe, tmp_path / "run")
    batch = trainer.data.batch(0)
    assert batch.left.shape == (1, 3, 3, 64, 64) and batch.disparity.shape == (1, 3, 64, 64)
    # The 64x64 sequence has 4 frames: a 3-frame clip starts at frame 0 or 1; it is the user's data.
    starts = [t for t in range(2) if torch.equal(batch.disparity[0], torch.from_numpy(clip.disparity[t : t + 3]))]
    assert len(starts) == 1
    start = starts[0]
    assert torch.equal(batch.left[0], torch.from_numpy(clip.left[start : start + 3]).permute(0, 3, 1, 2).float())
    assert torch.equal(batch.right[0], torch.from_numpy(clip.right[start : start + 3]).permute(0, 3, 1, 2).float())
    assert np.isfinite(trainer.step()["loss"])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(disparity_size=(32, 32)), "disparity maps are 32x32"),
        (dict(maps=2), "4 frames but 2 disparity maps"),
        (dict(frames=2), "smaller than a training clip"),
    ],
)
def test_bad_folder_data_fails_before_any_step(tiny_recipe, tmp_path, kwargs, message):
    _write_sequence(tmp_path / "data" / "seq0", **kwargs)
    recipe = Recipe(**{**tiny_recipe.__dict__, "data": str(tmp_path / "data")})
    with pytest.raises(InputError, match=message):
        Trainer(recipe, tmp_path / "run")


def test_unreadable_ground_truth_is_a_clear_error(tiny_recipe, tmp_path):
    from bidastereo.errors import ReadError

    _write_sequence(tmp_path / "data" / "seq0")
    (tmp_path / "data" / "seq0" / "disparity" / "frame_000001.npy").write_bytes(b"not numpy")
    recipe = Recipe(**{**tiny_recipe.__dict__, "data": str(tmp_path / "data")})
    with pytest.raises(ReadError, match="frame_000001"):
        Trainer(recipe, tmp_path / "run")


def test_a_non_finite_gradient_skips_the_update(tiny_recipe, tmp_path, monkeypatch):
    trainer = Trainer(tiny_recipe, tmp_path)
    before = {k: v.clone() for k, v in trainer.state.network.state_dict().items()}
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda *a, **k: torch.tensor(float("nan")))
    record = trainer.step()
    assert record["skipped"] and trainer.state.step == 1
    assert all(torch.equal(before[k], v) for k, v in trainer.state.network.state_dict().items())


@pytest.mark.slow
def test_a_second_stage_starts_from_a_finished_runs_folder(tiny_recipe, tmp_path):
    first = Trainer(tiny_recipe, tmp_path / "stage1")
    first.run(progress=False)
    second = Recipe(**{**tiny_recipe.__dict__, "init": str(tmp_path / "stage1"), "stream_training": True, "overlap": 1})
    network = Trainer(second, tmp_path / "stage2").state.network
    assert all(torch.equal(v, network.state_dict()[k]) for k, v in first.state.network.state_dict().items())


def test_an_unfinished_run_cannot_start_a_second_stage(tiny_recipe, tmp_path):
    first = Trainer(tiny_recipe, tmp_path / "stage1")
    first.run(progress=False, until=lambda: first.state.step >= 2)
    second = Recipe(**{**tiny_recipe.__dict__, "init": str(tmp_path / "stage1")})
    with pytest.raises(CheckpointError, match="not finished"):
        Trainer(second, tmp_path / "stage2")


@pytest.mark.slow
def test_raft_flow_is_frozen_and_loaded_from_the_initial_checkpoint(tmp_path):
    from bidastereo.network import RAFT
    from bidastereo.weights import join_checkpoint, save_checkpoint

    config = tiny_config()
    (tmp_path / "tiny.json").write_text(json.dumps(config.to_dict()))
    torch.manual_seed(5)
    raft, stereo = RAFT(config.raft), BiDAStereoNet(config)
    save_checkpoint(join_checkpoint({"raft": raft.state_dict(), "stereo": stereo.state_dict()}), tmp_path / "full.safetensors")
    recipe = Recipe(config=str(tmp_path / "tiny.json"), steps=2, frames=2, height=64, width=64, iters=2, precision="fp32",
                    flow="raft", init=str(tmp_path / "full.safetensors"), validation_clips=1)
    trainer = Trainer(recipe, tmp_path / "run")
    loaded = trainer.backend.network
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in raft.state_dict().items())
    assert not any(p.requires_grad for p in loaded.parameters())
    assert np.isfinite(trainer.step()["loss"])
    with pytest.raises(InputError, match="needs init"):
        Trainer(Recipe(**{**recipe.__dict__, "init": None}), tmp_path / "run2")


# ----------------------------------------------------------------------------- devices other than the CPU
@pytest.mark.filterwarnings("ignore:for .*copying from a non-meta parameter:UserWarning")
def test_a_run_resumes_on_a_device_other_than_the_cpu(tiny_recipe, tmp_path):
    """The checkpoint is read onto the CPU: read onto the training device, its RNG state would be a
    GPU tensor, which torch.set_rng_state refuses. The meta device stands in for a GPU here."""
    first = Trainer(tiny_recipe, tmp_path)
    first.run(progress=False, until=lambda: first.state.step >= 2)
    resumed = Trainer(tiny_recipe, tmp_path, device="meta")
    assert resumed.state.step == 2
    assert next(resumed.state.network.parameters()).device.type == "meta"


def test_a_checkpoint_on_cuda_saves_and_restores_the_gpus_generator(monkeypatch):
    from bidastereo.training import loop as training

    generators = {0: torch.tensor([1, 2], dtype=torch.uint8), 1: torch.tensor([3], dtype=torch.uint8)}
    restored = {}
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device: generators[device.index].clone())
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: restored.update({device.index: state}))
    saved = training._rng_states(torch.device("cuda:1"))
    assert torch.equal(saved["cuda_rng"], generators[1]) and torch.equal(saved["torch_rng"], torch.get_rng_state())
    training._restore_rng_states(saved, torch.device("cuda:1"))
    assert list(restored) == [1] and torch.equal(restored[1], generators[1])
    assert "cuda_rng" not in training._rng_states(torch.device("cpu"))


def test_training_on_mps_is_refused_before_anything_runs(tiny_recipe, tmp_path):
    with pytest.raises(InputError, match="training on MPS is not supported: PyTorch has no MPS backward of grid_sampler_2d"):
        Trainer(tiny_recipe, tmp_path, device="mps")
    assert not (tmp_path / CHECKPOINT_NAME).exists()


@pytest.mark.filterwarnings("ignore:Detected call of `lr_scheduler.step\\(\\)` before `optimizer.step\\(\\)`")
def test_a_non_finite_loss_under_loss_scaling_skips_the_step_and_lowers_the_scale(tiny_recipe, tmp_path, monkeypatch):
    """fp16 (CUDA only) scales its loss; an overflow there is the scaler's to skip, as after it. A CPU
    scaler stands in for CUDA's."""
    from bidastereo.training import loop as training

    trainer = Trainer(tiny_recipe, tmp_path)
    trainer.scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    before = {k: v.clone() for k, v in trainer.state.network.state_dict().items()}
    real_loss = training.batch_loss

    def overflowing_loss(*arguments):
        loss, epe = real_loss(*arguments)
        return loss * float("inf"), epe

    monkeypatch.setattr(training, "batch_loss", overflowing_loss)
    record = trainer.step()
    assert record["skipped"] and trainer.state.step == 1 and not np.isfinite(record["loss"])
    assert trainer.scaler.get_scale() == 512.0
    assert all(torch.equal(before[k], v) for k, v in trainer.state.network.state_dict().items())
    trainer.scaler = torch.amp.GradScaler("cpu", enabled=False)  # without loss scaling it is an error
    with pytest.raises(FloatingPointError, match="training loss became inf at step 1"):
        trainer.step()
