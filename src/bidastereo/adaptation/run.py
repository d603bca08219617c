"""An adaptation run: its options, its objective, and the fine-tuning itself.

:func:`prepare_footage` reads the frames once and labels them (the proxy labels of
:mod:`.proxy`, the starting model's own disparity as the anchor); :func:`adapt_network` then
fine-tunes a copy of the network on random crops of them with :class:`AdaptationObjective`,
through :class:`bidastereo.training.Trainer`: the optimizer, checkpoints and exact resume of
training, with a constant learning rate (a short run from good weights needs no warm-up, and
then steps only say where to stop, so a run resumes to more of them).
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..flow import FlowBackend
from ..network import BiDAStereoNet
from ..ops import resize_flow
from ..precision import PRECISIONS
from ..weights import network_sha256
from ..training import LOG_NAME, Recipe, Trainer, clip_flows, window_predictions
from .footage import AdaptBatch, Footage, FootageCrops
from .losses import anchor_loss, masked_mean, photometric_loss, proxy_loss, smoothness_loss, temporal_loss
from .proxy import disparity_range, proxy_labels

__all__ = ["AdaptOptions", "AdaptationObjective", "Adaptation", "LabelledFootage", "adapt_network", "prepare_footage"]

#: The loss terms, in the order the options weigh them and the log records them.
TERMS = ("photometric", "proxy", "smoothness", "temporal", "anchor")
#: The crop of a checkpoint that does not record its training size.
DEFAULT_CROP = (256, 320)
#: Where a run given only ``minutes`` stops at the latest.
MAX_STEPS = 1_000_000
#: Entries of the card's losses over time (steps thinned evenly, the last one kept).
CARD_LOSSES = 100
#: How far apart (px) SGBM's confident label and the starting model's disparity must be to disagree.
DISAGREEMENT_PX = 3.0


@dataclass(frozen=True)
class AdaptOptions:
    """How an adaptation trains; the weights of the loss terms first (docs/adaptation.md).

    * ``photometric``: SSIM + L1 of the left frame against the right one warped by the disparity,
      where the pixel is visible (Godard et al., CVPR 2017);
    * ``proxy``: smooth L1 against OpenCV SGBM's disparities where they pass its left-right
      check and uniqueness test (Tonioni et al., ICCV 2017);
    * ``smoothness``: edge-aware smoothness of the mean-normalised disparity (Godard et al.);
    * ``temporal``: a frame's disparity against the next frame's, warped by the left view's
      optical flow where forward and backward flows agree;
    * ``anchor``: smooth L1 against the starting model's own disparity (distillation), so that a
      short adaptation cannot drift far.

    ``frames``: clip length of a step; ``iters``: refinement iterations (``None``: the
    checkpoint's recommendation, else 8); ``crop``: ``(height, width)`` of the training crops,
    multiples of 32 (``None``: the checkpoint's training size, else 256x320, cut to the frames);
    ``max_frames``: frames read from the footage; ``min_proxy_share``: the share of pixels with a
    confident proxy label below which the footage is refused as too poor in texture (unless
    ``proxy`` is 0); ``max_disagreement``: the share of SGBM's confident pixels where it and the
    starting model differ by more than :data:`DISAGREEMENT_PX` above which the footage is refused
    as ambiguous to a photometric matcher (repeating patterns: adapting harmed there, measured in
    docs/adaptation.md); 1 turns the guard off.
    """

    photometric: float = 1.0
    proxy: float = 0.1
    smoothness: float = 0.05
    temporal: float = 0.05
    anchor: float = 0.05
    learning_rate: float = 1e-4
    frames: int = 5
    iters: int | None = None
    crop: tuple[int, int] | None = None
    seed: int = 0
    precision: str = "fp32"
    max_frames: int = 300
    min_proxy_share: float = 0.05
    max_disagreement: float = 0.3

    def __post_init__(self) -> None:
        for name in (*TERMS, "min_proxy_share", "max_disagreement"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
                raise InputError(f"adaptation option {name} must be a finite number >= 0, got {value!r}")
        if not any(getattr(self, name) for name in TERMS):
            raise InputError("every loss weight of the adaptation options is 0: nothing to train on")
        if not (isinstance(self.learning_rate, (int, float)) and 0 < self.learning_rate < math.inf):
            raise InputError(f"adaptation option learning_rate must be a positive number, got {self.learning_rate!r}")
        for name in ("frames", "max_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 2:
                raise InputError(f"adaptation option {name} must be an integer >= 2, got {value!r}")
        if self.iters is not None and (isinstance(self.iters, bool) or not isinstance(self.iters, int) or self.iters < 2 or self.iters % 2):
            raise InputError(f"adaptation option iters must be an even integer >= 2 or None, got {self.iters!r}")
        if self.crop is not None:
            if not (isinstance(self.crop, (tuple, list)) and len(self.crop) == 2 and all(isinstance(v, int) and v >= 64 and v % 32 == 0 for v in self.crop)):
                raise InputError(f"adaptation option crop must be (height, width), multiples of 32 and at least 64, got {self.crop!r}")
            object.__setattr__(self, "crop", tuple(self.crop))
        if self.precision not in PRECISIONS:
            raise InputError(f"adaptation option precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.max_frames < self.frames:
            raise InputError(f"adaptation option max_frames ({self.max_frames}) is below frames ({self.frames})")


class AdaptationObjective:
    """The loss of one adaptation step, for :class:`~bidastereo.training.Trainer`.

    Every term is applied to each prediction of the cascade, weighted by ``recipe.loss_gamma``
    to the power of its distance from the last, as the supervised loss is. The measures logged
    are the final prediction's terms and ``epe``, its error against the confident proxy labels.
    """

    def __init__(self, options: AdaptOptions) -> None:
        self.options = options

    def __call__(self, network: BiDAStereoNet, backend: FlowBackend, batch: AdaptBatch, recipe: Recipe) -> tuple[Tensor, dict[str, float]]:
        options = self.options
        frames = batch.left.shape[1]
        output = window_predictions(network, backend, batch.left, batch.right, recipe.iters)
        left, right = batch.left.flatten(0, 1), batch.right.flatten(0, 1)
        proxy, confident, anchor = (labels.flatten(0, 1) for labels in (batch.proxy, batch.confident, batch.anchor))
        flows = None
        if options.temporal:
            with torch.no_grad():
                to_previous, to_next = clip_flows(backend, batch.left)  # the backends' (forward, backward)
            size = left.shape[-2:]
            flows = resize_flow(to_next, size, 4.0), resize_flow(to_previous, size, 4.0)
        count = len(output.predictions)
        loss = left.new_zeros(())
        for index, prediction in enumerate(output.predictions):
            disparity = -prediction.float()[:, 0]
            terms: dict[str, Tensor] = {}
            if options.photometric:
                terms["photometric"] = photometric_loss(left, right, disparity)
            if options.proxy:
                terms["proxy"] = proxy_loss(disparity, proxy, confident)
            if options.smoothness:
                terms["smoothness"] = smoothness_loss(disparity, left)
            if flows is not None:
                terms["temporal"] = temporal_loss(disparity, *flows, frames)
            if options.anchor:
                terms["anchor"] = anchor_loss(disparity, anchor)
            weighted = sum(getattr(options, name) * value for name, value in terms.items())
            loss = loss + recipe.loss_gamma ** (count - 1 - index) * weighted
        measures = {name: float(value.detach()) for name, value in terms.items()}
        measures["epe"] = float(masked_mean((disparity.detach() - proxy).abs(), confident))
        return loss, measures


@dataclass(frozen=True)
class LabelledFootage:
    """The training data of a run and what the card says of the footage (never its pixels)."""

    crops: FootageCrops
    card: dict


def training_crop(options: AdaptOptions, training_size: tuple[int, int] | None, frame_size: tuple[int, int]) -> tuple[int, int]:
    """The crop: the options', else the checkpoint's training size (else 256x320) cut to the
    largest multiple of 32 that fits the frames."""
    if options.crop is not None:
        return options.crop
    height, width = training_size or DEFAULT_CROP
    return min(height, frame_size[0] // 32 * 32), min(width, frame_size[1] // 32 * 32)


def prepare_footage(
    pairs: Iterable[tuple[Tensor, Tensor]],
    predict: Callable[[np.ndarray, np.ndarray], Tensor],
    options: AdaptOptions,
    *,
    training_size: tuple[int, int] | None = None,
) -> LabelledFootage:
    """Read checked frame pairs (:func:`bidastereo.inputs.stereo_pairs`), check them, and label them.

    ``predict(left, right)`` is the starting model's disparity ``[T, H, W]`` of ``uint8 [T, H, W,
    3]`` views: the anchor, and the disparity range SGBM searches. One :class:`InputError` each
    for footage too short or too small, disparities too large for the crop, and frames too poor
    in texture for proxy labels.
    """
    footage = Footage.from_pairs(pairs, max_frames=options.max_frames)
    crop = training_crop(options, training_size, footage.size)
    footage.check(options.frames, crop)
    anchor = predict(footage.left, footage.right).detach().to("cpu", torch.float32).numpy()
    largest = float(np.percentile(anchor, 99))
    search = disparity_range(largest, footage.size[1])
    labels = [proxy_labels(left, right, search) for left, right in zip(footage.left, footage.right)]
    proxy = np.stack([label.disparity for label in labels])
    confident = np.stack([label.confident for label in labels])
    share = float(confident.mean())
    if options.proxy and share < options.min_proxy_share:
        raise InputError(
            f"the frames have too little texture for proxy labels: SGBM is confident on {share:.1%} of the pixels, "
            f"below min_proxy_share {options.min_proxy_share:.0%} (adapt with proxy=0 to rely on the photometric loss alone)"
        )
    disagreement = float(np.mean(np.abs(proxy - anchor)[confident] > DISAGREEMENT_PX)) if confident.any() else 0.0
    if disagreement > options.max_disagreement:
        raise InputError(
            f"SGBM and the starting model disagree by more than {DISAGREEMENT_PX:.0f} px on {disagreement:.0%} of the "
            f"pixels where SGBM is confident (max_disagreement {options.max_disagreement:.0%}): the footage looks "
            "ambiguous to a photometric matcher (repeating patterns), where adapting made the model worse "
            "(docs/adaptation.md); pass max_disagreement=1 to adapt anyway"
        )
    if largest > crop[1] / 2:
        raise InputError(
            f"the footage's disparities reach {largest:.0f} px (the starting model's 99th percentile), more than half "
            f"the crop width ({crop[1]} px): crops that narrow would see little of what the right view shows; give a "
            "wider crop or downscale the footage"
        )
    crops = FootageCrops(footage, proxy, confident, anchor, frames=options.frames, crop=crop, seed=options.seed)
    height, width = footage.size
    card = {
        "sha256": footage.sha256(),
        "frames": footage.frames,
        "height": height,
        "width": width,
        "proxy_share": round(share, 4),
        "sgbm_disagreement": round(disagreement, 4),
        "disparity_p99": round(largest, 2),
        "sgbm_disparities": search,
    }
    return LabelledFootage(crops, card)


@dataclass(frozen=True)
class Adaptation:
    """What :func:`adapt_network` gives back: the adapted network (a copy), the card for the
    checkpoint's metadata, and the training time of every session of the run."""

    network: BiDAStereoNet
    card: dict
    seconds: float


def adapt_network(
    network: BiDAStereoNet,
    backend: FlowBackend,
    footage: LabelledFootage,
    options: AdaptOptions,
    *,
    iters: int,
    steps: int | None = None,
    minutes: float | None = None,
    folder: str | Path | None = None,
    device: torch.device | str = "cpu",
    on_step: Callable[[dict], None] | None = None,
) -> Adaptation:
    """Fine-tune a copy of ``network`` on ``footage`` for ``steps`` or ``minutes`` of training.

    ``folder`` holds the run (checkpoints every 25 steps and at the end, ``train.log``); a folder
    with a checkpoint of the same run resumes it exactly, to more steps if asked. ``None``: a
    temporary folder. ``minutes`` counts training time over every session of the run; with both,
    the first limit reached ends it.
    """
    crops = footage.crops
    fingerprint = network_sha256(network)
    resolved = replace(options, crop=crops.crop, iters=iters)
    recipe = Recipe(
        config="the network given (adaptation)",
        steps=steps or MAX_STEPS,
        batch_size=1,
        frames=options.frames,
        height=crops.crop[0],
        width=crops.crop[1],
        iters=iters,
        learning_rate=options.learning_rate,
        weight_decay=0.0,  # AdamW's decay pulls towards zero, not towards the start: the anchor term holds it
        schedule="constant",
        precision=options.precision,
        flow=backend.name,
        seed=options.seed,
        data=f"footage sha256:{footage.card['sha256']}",
        objective={**asdict(resolved), "base_network_sha256": fingerprint},
        validate_every=MAX_STEPS,  # footage has no ground truth to validate on
        checkpoint_every=25,
    )
    with tempfile.TemporaryDirectory(prefix="bidastereo-adapt-") as scratch:
        run_folder = Path(folder) if folder is not None else Path(scratch)
        trainer = Trainer(
            recipe, run_folder, device=device, data=crops, objective=AdaptationObjective(resolved), network=network, backend=backend
        )
        deadline = None if minutes is None else minutes * 60

        def out_of_time() -> bool:
            return deadline is not None and trainer.state.elapsed_seconds >= deadline

        trainer.run(progress=False, until=out_of_time, on_step=on_step)
        trainer.save()
        losses = _losses_over_time(run_folder / LOG_NAME)
    state = trainer.state
    card = {
        "base_network_sha256": fingerprint,
        "footage": footage.card,
        "options": asdict(resolved),
        "steps": state.step,
        "losses": losses,
    }
    return Adaptation(state.network.eval(), card, state.elapsed_seconds)


def _losses_over_time(log: Path) -> list[dict[str, float]]:
    """The run's loss, terms and proxy EPE at up to :data:`CARD_LOSSES` evenly spaced steps."""
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.exists() else []
    if not records:
        return []
    stride = max(1, math.ceil(len(records) / CARD_LOSSES))
    kept = records[::stride]
    if kept[-1] is not records[-1]:
        kept.append(records[-1])
    keys = ("step", "loss", *TERMS, "epe")
    return [{key: _rounded(record[key]) for key in keys if key in record} for record in kept]


def _rounded(value: float | int) -> float | int:
    return value if isinstance(value, int) else float(f"{value:.5g}")
