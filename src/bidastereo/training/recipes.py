"""Training recipes: what decides a run's result (:class:`Recipe`), and the named recipes of the
shipped models' stretches (``bidastereo train --recipe NAME``; docs/training.md has their history).

A recipe is saved with its run (``recipe.json``) and compared on resume; :mod:`.loop` runs it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import get_args

from ..config import BiDAStereoConfig
from ..errors import InputError
from ..io.ground_truth import DisparityFormat
from ..precision import PRECISIONS
from .augmentation import AugmentOptions
from .synthetic import SceneOptions

#: The learning-rate schedules of a recipe.
SCHEDULES = ("one-cycle", "constant")


def _tuples(options: dict) -> dict:
    """JSON lists (a recipe read back from recipe.json) as the tuples the option dataclasses hold."""
    return {name: tuple(value) if isinstance(value, list) else value for name, value in options.items()}


@dataclass(frozen=True)
class Recipe:
    """Everything that decides a training run's result (saved with it, checked on resume)."""

    config: str = "compact"  # "compact", "fast", "official", or a path to a JSON of BiDAStereoConfig.to_dict() (a note for a Trainer handed its network)
    steps: int = 3000
    batch_size: int = 1
    frames: int = 5
    height: int = 128
    width: int = 160
    iters: int = 6  # refinement iterations at the finest scale (half at each coarser one), as at inference
    learning_rate: float = 4e-4
    weight_decay: float = 1e-5
    warmup: float = 0.05  # fraction of the steps the one-cycle schedule spends rising
    schedule: str = "one-cycle"  # the learning rate: "one-cycle" (rise, then linear decay) or "constant" (steps then only say where to stop)
    clip_grad: float = 1.0
    loss_gamma: float = 0.9
    edge_weight: float = 0.0  # extra loss weight of pixels within 2 px of a ground-truth disparity jump of > 1 px
    temporal_weight: float = 0.0  # weight of the temporal term: L1 of the frame-to-frame change against the ground truth's
    max_disparity: float = 192.0  # ground truth above this (or non-finite) is not supervised
    flow: str = "dis"
    precision: str = "bf16"  # autocast type: "bf16" (CPU or CUDA), "fp16" (CUDA), "fp32"
    stream_training: bool = False  # two windows per clip, the second carrying the first's state
    overlap: int = 2  # frames the two windows share (stream training)
    seed: int = 0
    data: str = "synthetic"  # "synthetic" or a folder of sequences with ground truth (FolderClips)
    data_format: str = "npy"  # disparity files of folder data: npy, png16, pfm or sintel
    scene: dict = field(default_factory=dict)  # SceneOptions overrides for synthetic data
    augment: dict = field(default_factory=dict)  # AugmentOptions of the training clips (none by default)
    validation_clips: int = 8
    validate_every: int = 250
    checkpoint_every: int = 50
    init: str | None = None  # a checkpoint to fine-tune from (any that from_pretrained reads)
    objective: dict = field(default_factory=dict)  # options of a non-default objective (adaptation's)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "frames", "height", "width", "validation_clips", "validate_every", "checkpoint_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InputError(f"recipe {name} must be a positive integer, got {value!r}")
        if self.iters < 2 or self.iters % 2:
            raise InputError(f"recipe iters must be an even integer >= 2, got {self.iters}")
        if self.height % 32 or self.width % 32:
            raise InputError(f"training crops must be multiples of 32 pixels, got {self.height}x{self.width}")
        if self.frames < 2:
            raise InputError(f"training clips need at least 2 frames (the network aligns neighbours), got {self.frames}")
        if self.precision not in PRECISIONS:
            raise InputError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.stream_training and not 1 <= self.overlap < self.frames:
            raise InputError(f"stream training needs 1 <= overlap < frames, got overlap {self.overlap}")
        if self.data_format not in get_args(DisparityFormat):
            raise InputError(f"data_format must be one of {get_args(DisparityFormat)}, got {self.data_format!r}")
        for name in ("edge_weight", "temporal_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value < float("inf")):
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.warmup < 1:
            raise InputError(f"warmup must be a fraction in (0, 1), got {self.warmup}")
        if self.schedule not in SCHEDULES:
            raise InputError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        unknown = set(self.scene) - set(SceneOptions.__dataclass_fields__)
        if unknown:
            raise InputError(f"unknown scene options {sorted(unknown)}; known: {sorted(SceneOptions.__dataclass_fields__)}")
        unknown = set(self.augment) - set(AugmentOptions.__dataclass_fields__)
        if unknown:
            raise InputError(f"unknown augment options {sorted(unknown)}; known: {sorted(AugmentOptions.__dataclass_fields__)}")
        self.augment_options()  # invalid values fail now

    def augment_options(self) -> AugmentOptions:
        return AugmentOptions(**_tuples(self.augment))

    def scene_options(self, frames: int) -> SceneOptions:
        """The generator's options for clips of ``frames`` frames of this recipe's crops and scenes."""
        return SceneOptions(height=self.height, width=self.width, frames=frames, **_tuples(self.scene))

    @property
    def clip_frames(self) -> int:
        """Frames a training clip holds: one window, or two sharing ``overlap`` frames."""
        return 2 * self.frames - self.overlap if self.stream_training else self.frames

    def model_config(self) -> BiDAStereoConfig:
        """The architecture ``config`` names; a ``+refinement`` suffix adds the edge refinement."""
        base, plus, extra = self.config.partition("+")
        if plus and extra == "refinement" and base in ("compact", "fast", "official"):
            return replace(self, config=base).model_config().with_refinement()
        if self.config == "compact":
            return BiDAStereoConfig.compact()
        if self.config == "official":
            return BiDAStereoConfig()
        if self.config == "fast":
            return BiDAStereoConfig.fast()
        path = Path(self.config)
        try:
            return BiDAStereoConfig.from_dict(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError, ValueError) as error:
            raise InputError(f"recipe config {self.config!r} is neither 'compact', 'fast', 'official' (each optionally with '+refinement') nor a readable config JSON: {error}") from None


#: 0.2.0's ``bidastereo-compact`` (its only stage), from scratch: ``bidastereo train runs/compact``.
COMPACT_RECIPE = Recipe(config="compact", steps=1500, frames=5, height=128, width=160, iters=6, learning_rate=3e-4)
#: Stream training from a finished ``runs/compact`` (not run for any shipped checkpoint yet),
#: ``bidastereo train runs/compact-stream --recipe compact-stream``.
COMPACT_STREAM_RECIPE = Recipe(
    config="compact", steps=300, frames=5, height=128, width=160, iters=6, learning_rate=1e-4, warmup=0.1,
    stream_training=True, overlap=2, seed=500_000, init="runs/compact",
)
#: Fine-tuning of 0.2.0's ``bidastereo-compact`` on data built to generalize: textures with edges
#: inside surfaces, objects wearing the background's texture, disparities up to 56 px at 160 px
#: wide, scenes rendered up to twice the crop size, and asymmetric camera augmentations.
#: ``bidastereo train runs/compact-general --recipe compact-general`` (docs/training.md).
COMPACT_GENERAL_RECIPE = Recipe(
    config="compact", steps=500, batch_size=2, frames=5, height=128, width=160, iters=6, learning_rate=2e-4,
    warmup=0.05, precision="fp32", seed=100_000, init="runs/compact-0.2.0.safetensors", checkpoint_every=25,
    validate_every=100,
    scene={"rich_textures": True, "shared_texture": 0.3, "disparity_range": (1.0, 56.0), "textureless": 0.1},
    augment={"render_scale": (1.0, 2.0), "blur": 0.3, "noise": 0.3, "jpeg": 0.3, "max_vertical": 1.0, "eraser": 0.3},
)
#: Stream training of the ``compact-general`` step-500 weights (155c21d's packaged file; this
#: stage's first run is the shipped ``bidastereo-compact``) on the same data: two 5-frame windows
#: per clip sharing 2 frames, the second carrying the first's motion state, so that carried state
#: and window boundaries are trained. fp32, batch 1 (two windows cost what batch 2 of one window
#: did). ``bidastereo train runs/compact-general-stream --recipe compact-general-stream``
#: (docs/training.md).
COMPACT_GENERAL_STREAM_RECIPE = replace(
    COMPACT_GENERAL_RECIPE, steps=250, batch_size=1, learning_rate=1e-4, stream_training=True, overlap=2, seed=600_000,
    init="runs/compact-general-500.safetensors",
)
#: A second stream-training stretch, a warm restart with its own one-cycle schedule from the first
#: stretch's committed weights (``weights/compact-general-stream-step250.safetensors``) on fresh
#: clips (seeds from 700,000) in which half the surfaces are curved (domes and cylinders).
#: ``bidastereo train runs/compact-general-stream-2 --recipe compact-general-stream-2`` (docs/training.md).
COMPACT_GENERAL_STREAM_2_RECIPE = replace(
    COMPACT_GENERAL_STREAM_RECIPE, steps=260, seed=700_000, init="weights/compact-general-stream-step250.safetensors",
    scene={**COMPACT_GENERAL_STREAM_RECIPE.scene, "curved": 0.5},
)
#: A third stretch, back from the first stretch's weights: stretch 2 (half the surfaces curved)
#: lowered the real-frame photometric error and the quick-start EPE but raised the held-out EPE, so
#: this one trains with a fifth of the surfaces curved, on fresh clips (seeds from 800,000).
#: ``bidastereo train runs/compact-general-stream-3 --recipe compact-general-stream-3`` (docs/training.md).
COMPACT_GENERAL_STREAM_3_RECIPE = replace(
    COMPACT_GENERAL_STREAM_2_RECIPE, steps=270, seed=800_000,
    scene={**COMPACT_GENERAL_STREAM_RECIPE.scene, "curved": 0.2},
)
#: The fast compact model (``BiDAStereoConfig.fast()``, issue 24), first stretch: from scratch on
#: ``compact-general``'s data and crops (a first try at 192x256 with disparities up to 96 px still
#: predicted a constant after 160 steps, docs/training.md), a fifth of the surfaces curved, 8
#: iterations (8 at 1/8, 4 at 1/16) and the loss doubled near depth edges. fp32 (the CPUs it was
#: trained on have no bf16 arithmetic). ``bidastereo train runs/fast --recipe fast`` (docs/training.md).
FAST_RECIPE = Recipe(
    config="fast", steps=450, batch_size=2, frames=5, height=128, width=160, iters=8, learning_rate=4e-4,
    warmup=0.05, precision="fp32", seed=900_000, checkpoint_every=25, validate_every=100, edge_weight=1.0,
    scene={**COMPACT_GENERAL_RECIPE.scene, "curved": 0.2},
    augment=COMPACT_GENERAL_RECIPE.augment,
)
#: The fast model's second stretch: a warm restart from the first stretch's committed weights
#: (``weights/fast-step450.safetensors``) with its own one-cycle schedule, on the same data and
#: crops with fresh clips (seeds from 910,000), at a lower peak learning rate.
#: ``bidastereo train runs/fast-2 --recipe fast-2`` (docs/training.md).
FAST_2_RECIPE = replace(
    FAST_RECIPE, steps=1000, learning_rate=3e-4, seed=910_000, init="weights/fast-step450.safetensors",
)
#: The fast model's third stretch: from the second stretch's committed weights
#: (``weights/fast-2-step1000.safetensors``) on larger crops (160x224, 1.75x the pixels) with
#: disparities up to 72 px (the real demo's reach about 40 px at 640 wide by SGBM; closer objects
#: reach more), fresh clips (seeds from 920,000). ``bidastereo train runs/fast-3 --recipe fast-3``.
FAST_3_RECIPE = replace(
    FAST_2_RECIPE, steps=200, height=160, width=224, learning_rate=2e-4, seed=920_000,
    init="weights/fast-2-step1000.safetensors", scene={**FAST_2_RECIPE.scene, "disparity_range": (1.0, 72.0)},
)
#: The fast model's fourth stretch: from the third stretch's committed weights
#: (``weights/fast-3-step200.safetensors``) on its data and crops (160x224, disparities up to
#: 72 px), fresh clips (seeds from 930,000), with the temporal loss (``temporal_weight``: the
#: paper's TEPE as a loss beside the per-frame one), since flicker is where the model trails most.
#: ``bidastereo train runs/fast-4 --recipe fast-4`` (docs/training.md).
FAST_4_RECIPE = replace(
    FAST_3_RECIPE, steps=1800, learning_rate=2e-4, seed=930_000, init="weights/fast-3-step200.safetensors",
    temporal_weight=1.0,
)
#: The fast model's fifth stretch: stream training (two 5-frame windows per clip sharing 2, the
#: second carrying the first's motion state, batch 1) from the fourth stretch's committed weights
#: (``weights/fast-4-step1800.safetensors``), with the temporal loss, fresh clips (seeds from
#: 940,000): stream training cut the compact model's flicker on real frames by a quarter, and the
#: real frames' consistency is where stretch 4 got worse. Its run is the packaged
#: ``bidastereo-fast``. ``bidastereo train runs/fast-5 --recipe fast-5`` (docs/training.md).
FAST_5_RECIPE = replace(
    FAST_4_RECIPE, steps=1800, batch_size=1, learning_rate=1.5e-4, stream_training=True, overlap=2, seed=940_000,
    init="weights/fast-4-step1800.safetensors",
)
#: The data of issue 33: ``fast-5``'s scenes with a third of the textures cut from real photographs
#: (:mod:`bidastereo.photos`, the training set), lit untextured regions, and what real cameras
#: add (defocus, motion blur, vignetting, exposure changes over time) beside the blur, noise and
#: JPEG that the augmentation already had.
PHOTO_SCENE = {**FAST_5_RECIPE.scene, "photo_textures": 0.35, "shading": 0.5}
PHOTO_AUGMENT = {**FAST_5_RECIPE.augment, "defocus": 0.15, "motion_blur": 0.15, "vignetting": 0.3, "exposure": 0.02}
#: The fast model's sixth stretch (issue 33): ``fast-5``'s recipe from its committed weights
#: (``weights/fast-5-step1800.safetensors``) with the edge refinement added (it starts as the
#: identity) on the photographic data, fresh clips (seeds from 950,000), in bf16 (first trained on
#: a Xeon with AMX, where a step took 0.7x fp32's time).
#: ``bidastereo train runs/fast-6 --recipe fast-6`` (docs/training.md).
FAST_6_RECIPE = replace(
    FAST_5_RECIPE, config="fast+refinement", steps=900, seed=950_000, init="weights/fast-5-step1800.safetensors",
    scene=PHOTO_SCENE, augment=PHOTO_AUGMENT, precision="bf16",
)
#: Its ablation: three short stretches from the same weights on the same clip seeds (960,000),
#: with both levers, the photographic data alone (no refinement), and the refinement alone
#: (``fast-5``'s procedural data), so that a benchmark can say which lever paid.
FAST_6_ABLATION_BOTH_RECIPE = replace(FAST_6_RECIPE, steps=100, seed=960_000)
FAST_6_ABLATION_TEXTURES_RECIPE = replace(FAST_6_ABLATION_BOTH_RECIPE, config="fast")
FAST_6_ABLATION_REFINEMENT_RECIPE = replace(
    FAST_6_ABLATION_BOTH_RECIPE, scene=FAST_5_RECIPE.scene, augment=FAST_5_RECIPE.augment,
)
#: The fast model's seventh stretch (issue 33): more hours on the photographic data, ``fast-6``'s
#: recipe from its committed weights (``weights/fast-6-step900.safetensors``), fresh clips (seeds
#: from 970,000), with a lower peak learning rate for a continuing stretch.
#: ``bidastereo train runs/fast-7 --recipe fast-7`` (docs/training.md).
FAST_7_RECIPE = replace(
    FAST_6_RECIPE, steps=1200, learning_rate=1e-4, seed=970_000, init="weights/fast-6-step900.safetensors",
)
#: The fast model's eighth stretch (issue 33): more hours on the photographic data, ``fast-7``'s
#: recipe from its committed weights (``weights/fast-7-step1200.safetensors``), fresh clips (seeds
#: from 990,000), 2400 steps at the same 1e-4 peak.
#: ``bidastereo train runs/fast-8 --recipe fast-8`` (docs/training.md).
FAST_8_RECIPE = replace(FAST_7_RECIPE, steps=2400, seed=990_000, init="weights/fast-7-step1200.safetensors")
#: The fast model's ninth stretch (issue 33): stretch 8's recipe from its committed weights
#: (``weights/fast-8-step2400.safetensors``), fresh clips (seeds from 993,000, below the validation
#: seeds), 2400 steps at the same 1e-4 peak.
#: ``bidastereo train runs/fast-9 --recipe fast-9`` (docs/training.md).
FAST_9_RECIPE = replace(FAST_8_RECIPE, seed=993_000, init="weights/fast-8-step2400.safetensors")
#: The fast model's tenth stretch (issue 33), the loss's edge lever: stretch 9's recipe from
#: its committed weights (``weights/fast-9-step2400.safetensors``) with the loss of the pixels near
#: depth edges weighted 1 + 4 instead of 1 + 1 (``edge_weight``), fresh clips (seeds from 996,000),
#: 1100 steps at the same 1e-4 peak: more steps alone moved the sets with ground truth but not the
#: blurred edges of the real frames. The shipped ``bidastereo-fast``.
#: ``bidastereo train runs/fast-10 --recipe fast-10`` (docs/training.md).
FAST_10_RECIPE = replace(
    FAST_9_RECIPE, steps=1100, seed=996_000, edge_weight=4.0, init="weights/fast-9-step2400.safetensors",
)
#: The compact model's fine-tune of issue 33: the shipped ``bidastereo-compact`` (stream stretch 1,
#: ``weights/compact-general-stream-step250.safetensors``) with the edge refinement added (it starts
#: as the identity) on its own crops and disparities with the photographic data, stream-trained with
#: the edge and temporal losses the fast model has, fresh clips (seeds from 980,000), in bf16.
#: ``bidastereo train runs/compact-photo --recipe compact-photo`` (docs/training.md).
COMPACT_PHOTO_RECIPE = replace(
    COMPACT_GENERAL_STREAM_RECIPE, config="compact+refinement", steps=1200, seed=980_000, precision="bf16",
    init="weights/compact-general-stream-step250.safetensors", edge_weight=1.0, temporal_weight=1.0,
    scene={**COMPACT_GENERAL_STREAM_3_RECIPE.scene, "photo_textures": 0.35, "shading": 0.5}, augment=PHOTO_AUGMENT,
    validate_every=200,
)
#: The named recipes of ``bidastereo train --recipe``.
RECIPES = {
    "compact": COMPACT_RECIPE, "compact-stream": COMPACT_STREAM_RECIPE, "compact-general": COMPACT_GENERAL_RECIPE,
    "compact-general-stream": COMPACT_GENERAL_STREAM_RECIPE,
    "compact-general-stream-2": COMPACT_GENERAL_STREAM_2_RECIPE,
    "compact-general-stream-3": COMPACT_GENERAL_STREAM_3_RECIPE, "fast": FAST_RECIPE,
    "fast-2": FAST_2_RECIPE, "fast-3": FAST_3_RECIPE, "fast-4": FAST_4_RECIPE,
    "fast-5": FAST_5_RECIPE, "fast-6": FAST_6_RECIPE, "fast-6-ablation-both": FAST_6_ABLATION_BOTH_RECIPE,
    "fast-6-ablation-textures": FAST_6_ABLATION_TEXTURES_RECIPE,
    "fast-6-ablation-refinement": FAST_6_ABLATION_REFINEMENT_RECIPE, "fast-7": FAST_7_RECIPE, "fast-8": FAST_8_RECIPE,
    "fast-9": FAST_9_RECIPE, "fast-10": FAST_10_RECIPE,
    "compact-photo": COMPACT_PHOTO_RECIPE, "default": Recipe(),
}
