"""Training and fine-tuning of the stereo network, with a frozen optical-flow backend.

The recipe is the paper's (sec. 3.4): an L1 loss on every prediction of the cascade, weighted
``0.9 ** (N - 1 - i)`` for prediction ``i`` of ``N``, AdamW with a one-cycle learning rate and
gradient clipping. Flows come from a :class:`~bidastereo.flow.FlowBackend` held frozen (DIS by
default: no weights), exactly as at inference, so a model is trained on the flows it will see.

A run lives in one folder: ``checkpoint.pt`` (model, optimiser, schedule, step; written
atomically every ``checkpoint_every`` steps), ``train.log`` (one JSON object per line) and
``recipe.json``. Clip ``k`` of step ``s`` is a pure function of the recipe's seed, ``s`` and
``k``, so a run stopped at any checkpoint and resumed gives the same weights as one that never
stopped. Data: procedural clips of :mod:`bidastereo.synthetic` (held-out validation seeds never
used in training) or the user's own folders with ground truth (:class:`FolderClips`).

Optional *stream training* runs two consecutive windows of a clip, the second starting its
shared frames from the first window's carried 1/16 motion state, so the network learns to use
what ``carry_state=True`` gives it at inference.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..errors import CheckpointError, InputError, ShapeError
from .augmentation import augment_views, crop_clip, render_size
from ..flow import FlowBackend, create_flow_backend
from ..flow.base import check_flow_output
from ..atomic import AtomicFile, write_bytes_atomically
from ..machine import describe_machine
from ..metrics import edge_band
from ..network import BiDAStereoNet
from ..precision import autocast
from .recipes import Recipe
from .synthetic import generate_clip

logger = logging.getLogger(__name__)

#: Synthetic seeds at or above this are never drawn for training: validation and test clips.
HELD_OUT_SEEDS = 1_000_000
#: The validation set of a run: ``validation_clips`` seeds from here.
VALIDATION_SEED = HELD_OUT_SEEDS
#: Test sets (benchmarks/quality.py, the quality regression test) draw from here.
TEST_SEED = 2 * HELD_OUT_SEEDS

CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "train.log"
RECIPE_NAME = "recipe.json"
BEST_NAME = "best.pt"
REFINEMENT_PREFIX = "refinement."  # the edge refinement's keys in a stereo state dict


@dataclass(frozen=True)
class Batch:
    """Clips of one step: frames ``[B, T, 3, H, W]`` float in [0, 255], ground truth ``[B, T, H, W]``."""

    left: Tensor
    right: Tensor
    disparity: Tensor
    valid: Tensor  # bool, where the ground truth is supervised

    def to(self, device: torch.device) -> Batch:
        return Batch(*(t.to(device) for t in (self.left, self.right, self.disparity, self.valid)))


# ----------------------------------------------------------------------------- data
class SyntheticClips:
    """Procedural clips: clip ``k`` of step ``s`` is seed ``recipe.seed + s * batch + k``, rendered
    (at a random larger size, then cropped, if the recipe says so) and augmented by a generator
    seeded with ``(recipe.seed, s, k)``."""

    def __init__(self, recipe: Recipe) -> None:
        self.recipe = recipe
        self.options = recipe.scene_options(recipe.clip_frames)
        self.augment = recipe.augment_options()
        if recipe.seed + recipe.steps * recipe.batch_size >= HELD_OUT_SEEDS:
            raise InputError(f"training seeds would reach the held-out seeds ({HELD_OUT_SEEDS} and above)")

    def batch(self, step: int) -> Batch:
        return clips_to_batch([self.clip(step, k) for k in range(self.recipe.batch_size)], self.recipe.max_disparity)

    def clip(self, step: int, k: int):
        """Clip ``k`` of step ``step``."""
        seed = self.recipe.seed + step * self.recipe.batch_size + k
        rng = np.random.default_rng([self.recipe.seed, step, k])
        height, width = self.recipe.height, self.recipe.width
        rendered_height, rendered_width = render_size(self.augment, height, width, rng)
        clip = generate_clip(seed, replace(self.options, height=rendered_height, width=rendered_width))
        left, right, disparity = crop_clip(clip.left, clip.right, clip.disparity, height, width, rng)
        left, right = augment_views(left, right, self.augment, rng)
        return _Crop(left, right, disparity)


def validation_batches(recipe: Recipe) -> list[Batch]:
    """The run's fixed held-out clips (seeds from :data:`VALIDATION_SEED`), one per batch."""
    options = recipe.scene_options(recipe.frames)
    return [
        clips_to_batch([generate_clip(VALIDATION_SEED + k, options)], recipe.max_disparity)
        for k in range(recipe.validation_clips)
    ]


def clips_to_batch(clips: Sequence, max_disparity: float) -> Batch:
    """Stack :class:`~bidastereo.synthetic.SyntheticClip` s (or anything with left/right/disparity)."""
    left = torch.stack([torch.from_numpy(c.left).permute(0, 3, 1, 2).float() for c in clips])
    right = torch.stack([torch.from_numpy(c.right).permute(0, 3, 1, 2).float() for c in clips])
    disparity = torch.stack([torch.from_numpy(np.asarray(c.disparity, np.float32)) for c in clips])
    valid = torch.isfinite(disparity) & (disparity > 0) & (disparity < max_disparity)
    return Batch(left, right, torch.nan_to_num(disparity), valid)


class FolderClips:
    """Random crops of the user's sequences with ground truth, for fine-tuning.

    ``root`` holds one folder per sequence, each with ``left/``, ``right/`` (frames) and
    ``disparity/`` (one map per left frame, in ``disparity_format``: npy, png16, pfm or
    sintel). Clip ``k`` of step ``s`` is a crop chosen by ``(seed, s, k)``. Every sequence is
    read and checked when this is built, so bad data fails before any step.
    """

    def __init__(self, recipe: Recipe, root: str | os.PathLike[str], disparity_format: str = "npy") -> None:
        from ..io import open_stereo, read_disparity

        self.recipe = recipe
        self.augment = recipe.augment_options()
        root = Path(root)
        folders = sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        if (root / "left").is_dir():
            folders = [root]
        if not folders:
            raise InputError(f"training data {str(root)!r}: no sequence folders with left/, right/ and disparity/")
        self.sequences = []
        for folder in folders:
            for part in ("left", "right", "disparity"):
                if not (folder / part).is_dir():
                    raise InputError(f"training sequence {str(folder)!r} has no {part}/ folder")
            frames = list(open_stereo(folder / "left", folder / "right"))
            maps = sorted(p for p in (folder / "disparity").iterdir() if not p.name.startswith("."))
            if len(maps) != len(frames):
                raise InputError(f"training sequence {str(folder)!r}: {len(frames)} frames but {len(maps)} disparity maps")
            disparity = np.stack([read_disparity(p, disparity_format) for p in maps])
            height, width = frames[0][0].shape[:2]
            if disparity.shape[1:] != (height, width):
                raise InputError(
                    f"training sequence {str(folder)!r}: disparity maps are {disparity.shape[2]}x{disparity.shape[1]}, "
                    f"frames are {width}x{height}"
                )
            if len(frames) < recipe.clip_frames or height < recipe.height or width < recipe.width:
                raise InputError(
                    f"training sequence {str(folder)!r} ({len(frames)} frames of {width}x{height}) is smaller than a "
                    f"training clip ({recipe.clip_frames} frames of {recipe.width}x{recipe.height})"
                )
            left = np.stack([pair[0] for pair in frames])
            right = np.stack([pair[1] for pair in frames])
            self.sequences.append((left, right, disparity))

    def batch(self, step: int) -> Batch:
        rng = np.random.default_rng([self.recipe.seed, step])
        clips = []
        for _ in range(self.recipe.batch_size):
            left, right, disparity = self.sequences[int(rng.integers(len(self.sequences)))]
            t = int(rng.integers(0, left.shape[0] - self.recipe.clip_frames + 1))
            y = int(rng.integers(0, left.shape[1] - self.recipe.height + 1))
            x = int(rng.integers(0, left.shape[2] - self.recipe.width + 1))
            window = (slice(t, t + self.recipe.clip_frames), slice(y, y + self.recipe.height), slice(x, x + self.recipe.width))
            views = augment_views(left[window], right[window], self.augment, rng)
            clips.append(_Crop(*views, disparity[window]))
        return clips_to_batch(clips, self.recipe.max_disparity)


@dataclass(frozen=True)
class _Crop:
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray


# ----------------------------------------------------------------------------- loss and forward
def sequence_loss(
    predictions: Sequence[Tensor],
    disparity: Tensor,
    valid: Tensor,
    gamma: float = 0.9,
    edge_weight: float = 0.0,
    *,
    frames: int = 1,
    temporal_weight: float = 0.0,
) -> Tensor:
    """The paper's loss: ``sum_i gamma ** (N - 1 - i) * mean |d_i - d_gt|`` over supervised pixels.

    ``predictions`` are the cascade's ``[bT, 1, H, W]`` signed x flows (disparity is their
    negation), ``disparity``/``valid`` ``[bT, H, W]``. ``edge_weight > 0`` weighs the pixels
    near depth edges (:func:`~bidastereo.metrics.edge_band` of the ground truth) by
    ``1 + edge_weight``: a weighted mean, so the loss keeps its scale.

    ``temporal_weight > 0`` adds, for each prediction with the same ``gamma`` weight,
    ``temporal_weight`` times the mean of ``|(d[t+1] - d[t]) - (d_gt[t+1] - d_gt[t])|`` over the
    pixels supervised in both frames: the paper's TEPE as a loss, where the batch holds clips of
    ``frames`` consecutive frames each. It penalises flicker, an error that changes from frame
    to frame, which the per-frame term cannot tell from a steady one.
    """
    count = len(predictions)
    supervised = torch.where(valid, disparity, torch.zeros_like(disparity)).detach()  # finite where unsupervised
    mask = valid.float()
    if edge_weight:
        mask = mask * (1 + edge_weight * edge_band(supervised).to(mask.device).float())
    total = mask.sum().clamp_min(1.0)
    temporal = temporal_weight > 0 and frames > 1
    if temporal:
        if disparity.shape[0] % frames:
            raise ShapeError(f"{disparity.shape[0]} frames are not whole clips of {frames}")
        clips = supervised.unflatten(0, (-1, frames))
        truth_change = clips[:, 1:] - clips[:, :-1]
        clip_valid = valid.unflatten(0, (-1, frames))
        pair_mask = (clip_valid[:, 1:] & clip_valid[:, :-1]).float()
        pair_total = pair_mask.sum().clamp_min(1.0)
    loss = disparity.new_zeros(())
    for i, prediction in enumerate(predictions):
        weight = gamma ** (count - 1 - i)
        estimate = -prediction.float()[:, 0]
        loss = loss + weight * ((estimate - disparity).abs() * mask).sum() / total
        if temporal:
            clip_estimate = estimate.unflatten(0, (-1, frames))
            change_error = ((clip_estimate[:, 1:] - clip_estimate[:, :-1]) - truth_change).abs()
            loss = loss + weight * temporal_weight * (change_error * pair_mask).sum() / pair_total
    return loss


def clip_flows(backend: FlowBackend, frames: Tensor) -> tuple[Tensor, Tensor]:
    """``(forward, backward)`` flows (:mod:`bidastereo.flow`'s convention) of every consecutive
    pair of each clip of ``frames`` ``[B, T, 3, H, W]``: ``[B * (T - 1), 2, H/4, W/4]`` each."""
    forwards, backwards = [], []
    for clip in frames:
        pairs = list(range(clip.shape[0] - 1))
        result = backend.compute(clip, pairs)
        forward, backward = check_flow_output(backend, result, len(pairs), *clip.shape[-2:], clip.device)
        forwards.append(forward)
        backwards.append(backward)
    return torch.cat(forwards), torch.cat(backwards)


def window_predictions(
    network: BiDAStereoNet,
    backend: FlowBackend,
    left: Tensor,
    right: Tensor,
    iters: int,
    *,
    initial_motion_state: Tensor | None = None,
    all_predictions: bool = True,
):
    """Run the network on clips ``[B, T, 3, H, W]`` (flows from the frozen backend)."""
    frames = left.shape[1]
    with torch.no_grad():
        forward, backward = clip_flows(backend, right)
    features = network.encode(torch.cat([left.flatten(0, 1), right.flatten(0, 1)]))
    left_features, right_features = features.chunk(2)
    return network.refine(
        left_features,
        right_features,
        forward,
        backward,
        frames,
        iters,
        initial_motion_state=initial_motion_state,
        all_predictions=all_predictions,
        images=(left.flatten(0, 1), right.flatten(0, 1)) if network.refinement is not None else None,
    )


def batch_loss(network: BiDAStereoNet, backend: FlowBackend, batch: Batch, recipe: Recipe) -> tuple[Tensor, float]:
    """Training loss of one batch and the EPE of its (last window's) final predictions, for the log."""
    if not recipe.stream_training:
        loss, output, epe = _window_loss(network, backend, batch, slice(None), recipe)
        return loss, epe
    first, output, _ = _window_loss(network, backend, batch, slice(0, recipe.frames), recipe)
    # The second window's shared frames start from the first's 1/16 motion state, as with carry_state.
    state = output.coarsest_motion_state.unflatten(0, (batch.left.shape[0], recipe.frames))
    carried = state[:, recipe.frames - recipe.overlap :].detach()
    fresh = network.initial_motion_state(recipe.frames - recipe.overlap, *state.shape[-2:])
    initial = torch.cat([carried, fresh.unsqueeze(0).expand(state.shape[0], -1, -1, -1, -1)], dim=1).flatten(0, 1)
    second_window = slice(recipe.frames - recipe.overlap, recipe.clip_frames)
    second, _, epe = _window_loss(network, backend, batch, second_window, recipe, initial_motion_state=initial)
    return (first + second) / 2, epe


def supervised_objective(
    network: BiDAStereoNet, backend: FlowBackend, batch: Batch, recipe: Recipe
) -> tuple[Tensor, dict[str, float]]:
    """The default objective of a :class:`Trainer`: :func:`batch_loss`, and the EPE it logs."""
    loss, epe = batch_loss(network, backend, batch, recipe)
    return loss, {"epe": epe}


#: What a :class:`Trainer` minimises: ``(network, backend, batch, recipe) -> (loss, measures to log)``.
Objective = Callable[[BiDAStereoNet, FlowBackend, object, Recipe], tuple[Tensor, dict[str, float]]]


def _window_loss(network, backend, batch: Batch, frames: slice, recipe: Recipe, *, initial_motion_state=None):
    """``(loss, network output, EPE)`` of the window ``frames`` of every clip of ``batch``."""
    left, right = batch.left[:, frames], batch.right[:, frames]
    disparity, valid = batch.disparity[:, frames], batch.valid[:, frames]
    output = window_predictions(network, backend, left, right, recipe.iters, initial_motion_state=initial_motion_state)
    loss = sequence_loss(
        output.predictions, disparity.flatten(0, 1), valid.flatten(0, 1), recipe.loss_gamma, recipe.edge_weight,
        frames=disparity.shape[1], temporal_weight=recipe.temporal_weight,
    )
    return loss, output, _epe(output.predictions[-1], disparity, valid)


def _epe(prediction: Tensor, disparity: Tensor, valid: Tensor) -> float:
    error = (-prediction.detach().float()[:, 0] - disparity.flatten(0, 1)).abs()
    mask = valid.flatten(0, 1)
    return float(error[mask].mean()) if mask.any() else float("nan")


# ----------------------------------------------------------------------------- the run
@dataclass
class TrainingState:
    step: int
    network: BiDAStereoNet
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    best_validation_epe: float = math.inf
    elapsed_seconds: float = 0.0  # training time of every session of the run so far


class Trainer:
    """One training run in ``folder``: builds or resumes it, then steps, validates and checkpoints.

    The defaults train on the recipe's data with the supervised loss. Fine-tuning without ground
    truth (:mod:`bidastereo.adaptation`) gives its own ``data`` (anything with ``batch(step)``
    returning a batch with ``to(device)``), ``objective``, starting ``network`` (copied: the one
    given is not changed) and flow ``backend``.
    """

    def __init__(
        self,
        recipe: Recipe,
        folder: str | os.PathLike[str],
        *,
        device: torch.device | str = "cpu",
        data=None,
        objective: Objective = supervised_objective,
        network: BiDAStereoNet | None = None,
        backend: FlowBackend | None = None,
    ) -> None:
        self.recipe = recipe
        self.objective = objective
        self._initial_network = network
        self.folder = Path(folder)
        self.device = torch.device(device)
        if self.device.type == "mps":
            raise InputError(
                "training on MPS is not supported: PyTorch has no MPS backward of grid_sampler_2d (the warps and "
                "the correlation sampling); train on CUDA or the CPU"
            )
        if recipe.precision == "fp16" and self.device.type != "cuda":  # its loss scaler is CUDA's
            raise InputError(f"training in precision 'fp16' needs a CUDA device (got {self.device.type}); use 'bf16' or 'fp32'")
        autocast(recipe.precision, self.device)  # fail now, not at the first step
        self.config = network.config if network is not None else recipe.model_config()
        if recipe.precision == "bf16" and self.device.type == "cpu" and recipe.frames < self.config.stereo.gru_kernel:
            logger.warning(
                "bf16 on CPU with %d-frame windows: oneDNN's backward of the %d-tap temporal convolutions gives "
                "non-finite gradients on windows shorter than the kernel; such steps are skipped (use --frames %d or fp32)",
                recipe.frames, self.config.stereo.gru_kernel, self.config.stereo.gru_kernel,
            )
        if backend is None:
            raft = self._frozen_raft() if recipe.flow == "raft" else None
            backend = create_flow_backend(recipe.flow, raft=raft, device=self.device)
        self.backend = backend
        self.data = data if data is not None else self._data()
        self.validation = validation_batches(recipe) if recipe.data == "synthetic" else []
        # fp16 needs loss scaling (its range is narrow); bf16 and fp32 do not.
        self.scaler = torch.amp.GradScaler("cuda", enabled=recipe.precision == "fp16")
        self.state = self._resume_or_start()

    def _frozen_raft(self):
        """RAFT with the ``init`` checkpoint's weights (``raft.model.*``), frozen, for ``flow="raft"``."""
        from ..network import RAFT
        from ..weights import RAFT_PREFIX, load_into, read_checkpoint

        if not self.recipe.init or Path(self.recipe.init).is_dir():
            raise InputError("flow 'raft' needs init: a checkpoint file with RAFT weights (raft.model.*), e.g. the authors'")
        state = read_checkpoint(self.recipe.init)
        raft = RAFT(self.config.raft)
        load_into({"raft": raft}, {k: v for k, v in state.items() if k.startswith(RAFT_PREFIX)}, f"RAFT of {self.recipe.init!r}")
        raft.to(self.device).eval().requires_grad_(False)
        return raft

    def _data(self):
        if self.recipe.data == "synthetic":
            return SyntheticClips(self.recipe)
        return FolderClips(self.recipe, self.recipe.data, self.recipe.data_format)

    def _new_state(self) -> TrainingState:
        torch.manual_seed(self.recipe.seed)
        if self._initial_network is not None:
            network = copy.deepcopy(self._initial_network)
        else:
            network = BiDAStereoNet(self.config)
            if self.recipe.init:
                _load_initial_weights(network, self.recipe.init)
        network.to(self.device).train()
        optimizer = torch.optim.AdamW(network.parameters(), lr=self.recipe.learning_rate, weight_decay=self.recipe.weight_decay, eps=1e-8)
        if self.recipe.schedule == "constant":
            scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
        else:
            scheduler = torch.optim.lr_scheduler.OneCycleLR(
                optimizer,
                self.recipe.learning_rate,
                total_steps=self.recipe.steps + 1,
                pct_start=self.recipe.warmup,
                cycle_momentum=False,
                anneal_strategy="linear",
            )
        return TrainingState(0, network, optimizer, scheduler)

    def _resume_or_start(self) -> TrainingState:
        state = self._new_state()
        path = self.folder / CHECKPOINT_NAME
        if not path.exists():
            return state
        try:
            # Onto the CPU (the RNG setters take CPU tensors); load_state_dict copies the rest to the device.
            saved = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as error:  # a truncated file from a killed writer cannot exist (atomic), but a foreign one can
            raise CheckpointError(f"cannot read training checkpoint {str(path)!r}: {error}") from None
        saved_recipe = saved.get("recipe") if isinstance(saved, dict) else None
        changed = _recipe_changes(saved_recipe, self.recipe)
        if changed is None or changed:
            raise CheckpointError(
                f"{str(path)!r} belongs to a run with another recipe (differs in: {', '.join(changed or ['everything'])}); "
                "use a new folder, or the same recipe to resume"
            )
        state.network.load_state_dict(saved["network"])
        state.optimizer.load_state_dict(saved["optimizer"])
        state.scheduler.load_state_dict(saved["scheduler"])
        if saved.get("scaler"):
            self.scaler.load_state_dict(saved["scaler"])
        state.step = saved["step"]
        state.best_validation_epe = saved["best_validation_epe"]
        state.elapsed_seconds = saved.get("elapsed_seconds", 0.0)
        _restore_rng_states(saved, self.device)
        _truncate_log(self.folder / LOG_NAME, state.step)
        logger.info("resumed %s at step %d", path, state.step)
        return state

    def save(self) -> Path:
        """Write the checkpoint atomically (a temporary file, then a rename)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        state = self.state
        with AtomicFile(self.folder / CHECKPOINT_NAME, overwrite=True) as output:
            torch.save(
            {
                "recipe": _comparable(self.recipe),
                "step": state.step,
                "network": state.network.state_dict(),
                "optimizer": state.optimizer.state_dict(),
                "scheduler": state.scheduler.state_dict(),
                "scaler": self.scaler.state_dict(),
                "best_validation_epe": state.best_validation_epe,
                "elapsed_seconds": state.elapsed_seconds,
                **_rng_states(self.device),
            },
            output.temporary_path,
            )
        return output.path

    def step(self) -> dict[str, float]:
        """One optimisation step on the batch of the current step number."""
        state, recipe = self.state, self.recipe
        batch = self.data.batch(state.step).to(self.device)
        state.network.train()
        with autocast(recipe.precision, self.device):
            loss, measures = self.objective(state.network, self.backend, batch, recipe)
        if not torch.isfinite(loss) and not self.scaler.is_enabled():  # fp16's scaler skips such a step itself
            raise FloatingPointError(f"training loss became {float(loss.detach())} at step {state.step}; lower the learning rate")
        state.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(state.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(state.network.parameters(), recipe.clip_grad)
        # A non-finite gradient (an fp16 overflow, in the loss or after it, or a backend fault such as
        # oneDNN's bf16 temporal convolutions on windows shorter than their kernel) is skipped, not applied.
        finite = bool(torch.isfinite(grad_norm))
        if finite or self.scaler.is_enabled():
            self.scaler.step(state.optimizer)  # the fp16 scaler skips non-finite steps itself
        self.scaler.update()
        state.scheduler.step()
        state.step += 1
        record = {"loss": float(loss.detach()), **measures, "grad_norm": float(grad_norm), "lr": state.scheduler.get_last_lr()[0]}
        if not finite:
            record["skipped"] = True
            logger.warning("step %d: non-finite gradient, update skipped", state.step)
        return record

    @torch.no_grad()
    def validate(self) -> float:
        """Mean EPE over the fixed held-out clips (final prediction, the recipe's iterations)."""
        if not self.validation:
            return float("nan")
        network = self.state.network.eval()
        errors = []
        with autocast(self.recipe.precision, self.device):
            for batch in self.validation:
                output = window_predictions(
                    network, self.backend, batch.left.to(self.device), batch.right.to(self.device), self.recipe.iters, all_predictions=False
                )
                errors.append(_epe(output.x_flow, batch.disparity.to(self.device), batch.valid.to(self.device)))
        return float(np.mean(errors))

    def run(
        self,
        *,
        progress: bool = True,
        until: Callable[[], bool] | None = None,
        on_step: Callable[[dict], None] | None = None,
    ) -> TrainingState:
        """Train to ``recipe.steps`` (or until ``until()`` is true), checkpointing as it goes;
        ``on_step(record)`` sees each step's log record once it is written."""
        self.folder.mkdir(parents=True, exist_ok=True)
        recipe_text = json.dumps(asdict(self.recipe), indent=2) + "\n"
        write_bytes_atomically(self.folder / RECIPE_NAME, recipe_text.encode(), overwrite=True)
        state, recipe = self.state, self.recipe
        bar = _progress_bar(progress, recipe.steps, state.step)
        last_validation = float("nan")
        try:
            with (self.folder / LOG_NAME).open("a") as log:
                while state.step < recipe.steps and not (until and until()):
                    started = time.perf_counter()
                    record = self.step()
                    state.elapsed_seconds += time.perf_counter() - started
                    record.update(step=state.step, seconds=round(state.elapsed_seconds, 1))
                    if state.step % recipe.validate_every == 0 or state.step == recipe.steps:
                        last_validation = record["validation_epe"] = self.validate()
                        if last_validation < state.best_validation_epe:
                            state.best_validation_epe = last_validation
                            with AtomicFile(self.folder / BEST_NAME, overwrite=True) as best:
                                torch.save(state.network.state_dict(), best.temporary_path)
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    if on_step is not None:
                        on_step(record)
                    if state.step % recipe.checkpoint_every == 0 or state.step == recipe.steps:
                        self.save()
                    bar.update(1)
                    bar.set_postfix(loss=f"{record['loss']:.3f}", epe=f"{record.get('epe', math.nan):.2f}", val=f"{last_validation:.2f}")
        finally:
            bar.close()
        return state


def _rng_states(device: torch.device) -> dict[str, Tensor]:
    """The random number generators a checkpoint saves: the CPU's, and on CUDA the training GPU's."""
    states = {"torch_rng": torch.get_rng_state()}
    if device.type == "cuda":
        states["cuda_rng"] = torch.cuda.get_rng_state(device)
    return states


def _restore_rng_states(saved: dict, device: torch.device) -> None:
    """Set the generators :func:`_rng_states` saved (read onto the CPU: the setters take CPU tensors)."""
    torch.set_rng_state(saved["torch_rng"])
    if device.type == "cuda" and "cuda_rng" in saved:
        torch.cuda.set_rng_state(saved["cuda_rng"], device)


def _truncate_log(path: Path, step: int) -> None:
    """Drop log records of steps after ``step`` (done after the last checkpoint, so about to be
    redone), and any line a kill cut short."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill during its write
            continue
        if record.get("step", 0) <= step:
            kept.append(line)
    write_bytes_atomically(path, "".join(line + "\n" for line in kept).encode(), overwrite=True)


def _progress_bar(enabled: bool, total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="step", desc="training", disable=not enabled, dynamic_ncols=True)


def _comparable(recipe: Recipe) -> dict:
    """The recipe fields that decide the result (how often to log or checkpoint does not, nor,
    with a constant learning rate, the step to stop at: such a run resumes to more steps)."""
    fields = asdict(recipe)
    fields.pop("checkpoint_every")
    if recipe.schedule == "constant":
        fields.pop("steps")
    return fields


def _earlier_stages(recipe: Recipe) -> dict:
    """What this run started from: a run folder's recipe and training time, or a file's SHA-256
    and the provenance recorded in its metadata (a checkpoint trained by this library)."""
    if not recipe.init:
        return {}
    if Path(recipe.init).is_file():
        from ..weights import read_trained_metadata

        digest = hashlib.sha256(Path(recipe.init).read_bytes()).hexdigest()
        trained = read_trained_metadata(recipe.init)  # None for weights not trained here: the hash says which
        earlier = trained.metadata if trained is not None else None
        return {"init_file": {"path": recipe.init, "sha256": digest, "metadata": earlier}}
    if not Path(recipe.init).is_dir():
        return {}
    saved = _finished_run(recipe.init)
    return {"init_run": {"recipe": saved["recipe"], "steps_done": saved["step"], "training_seconds": round(saved.get("elapsed_seconds", 0))}}


def _finished_run(folder: str) -> dict:
    """The checkpoint of a finished run folder (a stage to start another from)."""
    checkpoint = Path(folder) / CHECKPOINT_NAME
    if not checkpoint.is_file():
        raise CheckpointError(f"initial run folder {folder!r} has no {CHECKPOINT_NAME}")
    saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if saved["step"] != saved["recipe"]["steps"]:
        raise CheckpointError(f"initial run {folder!r} is not finished (step {saved['step']} of {saved['recipe']['steps']})")
    return saved


def _recipe_changes(saved: object, recipe: Recipe) -> list[str] | None:
    """Fields where ``recipe`` differs from a checkpoint's saved one (``None``: not a recipe at all).

    A field added to :class:`Recipe` after the checkpoint was written counts as its default.
    """
    if not isinstance(saved, dict):
        return None
    defaults = _comparable(Recipe())
    current = _comparable(recipe)
    return sorted(k for k, v in current.items() if saved.get(k, defaults[k]) != v)


def _load_initial_weights(network: BiDAStereoNet, init: str) -> None:
    """Fine-tuning start: the stereo part of a checkpoint of the same configuration, or the
    float32 weights of a finished run's folder (its ``checkpoint.pt``). A network with an edge
    refinement may start from one without: the stage keeps its fresh weights, which start as the
    identity (its last layer is zero)."""
    from ..weights import RAFT_PREFIX, load_into, read_checkpoint

    state = _finished_run(init)["network"] if Path(init).is_dir() else read_checkpoint(init)
    stereo = {k: v for k, v in state.items() if not k.startswith(RAFT_PREFIX)}
    if network.refinement is not None and not any(k.startswith(REFINEMENT_PREFIX) for k in stereo):
        fresh = network.state_dict()
        stereo.update({k: v for k, v in fresh.items() if k.startswith(REFINEMENT_PREFIX)})
    load_into({"stereo": network}, stereo, f"initial checkpoint {init!r}")


def export_weights(
    trainer: Trainer,
    path: str | os.PathLike[str],
    *,
    recommended: dict | None = None,
    metadata: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Save the run's network as fp16 ``.safetensors`` that ``from_pretrained`` loads, with its recipe.

    ``recommended`` inference settings default to the recipe's iterations with the stream
    schedule and independent windows (window 10, overlap 2); ``metadata`` is merged into the
    recipe, steps, training time and device recorded here.
    """
    from ..weights import save_trained_weights

    recipe, state = trainer.recipe, trainer.state
    settings = {"iters": recipe.iters, "window": 10, "overlap": 2, "carry_state": False, "schedule": "stream"}
    settings.update(recommended or {})
    record = {
        "recipe": asdict(recipe),
        "steps_done": state.step,
        "training_seconds": round(state.elapsed_seconds),
        "device": str(trainer.device),
        "torch": torch.__version__,
        "machine": describe_machine(),
        "data": "bidastereo.synthetic procedural clips" if recipe.data == "synthetic" else f"folder {recipe.data}",
        "best_validation_epe": state.best_validation_epe,
        **_earlier_stages(recipe),
        **(metadata or {}),
    }
    return save_trained_weights(path, state.network, flow=recipe.flow, recommended=settings, metadata=record, overwrite=overwrite)
