"""The user's footage held for adaptation, and the random crops each step trains on.

The frames are read once (at most ``max_frames``), kept as 8-bit RGB, and given their labels
before the first step: the proxy labels of :mod:`.proxy` and the starting model's own disparity
(the anchor). A step's clip is ``frames`` consecutive frames cut to the crop size at a place
drawn from ``(seed, step)``, so a resumed run sees the clips a run that never stopped saw.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError

__all__ = ["AdaptBatch", "Footage", "FootageCrops"]

logger = logging.getLogger(__name__)

#: The smallest frame side adaptation accepts (the networks pad smaller frames; training on them teaches little).
MIN_SIDE = 64


@dataclass(frozen=True)
class Footage:
    """Stereo frames ``uint8 [T, H, W, 3]`` RGB, both views the same size."""

    left: np.ndarray
    right: np.ndarray

    @classmethod
    def from_pairs(cls, pairs: Iterable[tuple[Tensor, Tensor]], *, max_frames: int) -> Footage:
        """Read checked ``(left, right)`` float ``[3, H, W]`` frames in [0, 255] (what
        :func:`bidastereo.inputs.stereo_pairs` yields), the first ``max_frames`` of them."""
        left, right = [], []
        for index, (left_frame, right_frame) in enumerate(pairs):
            if index == max_frames:
                logger.warning("adapting on the first %d frames of the footage (max_frames)", max_frames)
                break
            left.append(_to_uint8(left_frame))
            right.append(_to_uint8(right_frame))
        if not left:
            raise InputError("the footage has no frames")
        return cls(np.stack(left), np.stack(right))

    @property
    def frames(self) -> int:
        return self.left.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self.left.shape[1], self.left.shape[2]

    def sha256(self) -> str:
        """The frames' hash: a card names the footage by it, never by its pixels."""
        digest = hashlib.sha256(f"{self.left.shape}".encode())
        digest.update(self.left.tobytes())
        digest.update(self.right.tobytes())
        return digest.hexdigest()

    def check(self, frames: int, crop: tuple[int, int]) -> None:
        """One clear error if the footage is too short or too small to cut training clips from."""
        height, width = self.size
        if min(height, width) < MIN_SIDE:
            raise InputError(f"the footage's frames are {width}x{height}; adaptation needs at least {MIN_SIDE}x{MIN_SIDE}")
        if self.frames < frames:
            raise InputError(f"the footage has {self.frames} frames; adaptation trains on clips of {frames} (options.frames)")
        if crop[0] > height or crop[1] > width:
            raise InputError(f"the crop {crop[1]}x{crop[0]} is larger than the footage's frames ({width}x{height})")


def _to_uint8(frame: Tensor) -> np.ndarray:
    return frame.detach().to("cpu").round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


@dataclass(frozen=True)
class AdaptBatch:
    """One step's clips: views ``[B, T, 3, h, w]`` float in [0, 255]; proxy labels, where they are
    confident, and the anchor disparity ``[B, T, h, w]``."""

    left: Tensor
    right: Tensor
    proxy: Tensor
    confident: Tensor
    anchor: Tensor

    def to(self, device: torch.device) -> AdaptBatch:
        return AdaptBatch(*(t.to(device) for t in (self.left, self.right, self.proxy, self.confident, self.anchor)))


class FootageCrops:
    """The training data of an adaptation run: ``batch(step)`` cuts one clip of ``frames``
    consecutive frames and ``crop`` ``(height, width)`` pixels at a place drawn from ``(seed, step)``."""

    def __init__(
        self,
        footage: Footage,
        proxy: np.ndarray,
        confident: np.ndarray,
        anchor: np.ndarray,
        *,
        frames: int,
        crop: tuple[int, int],
        seed: int,
    ) -> None:
        footage.check(frames, crop)
        expected = (footage.frames, *footage.size)
        for name, labels in (("proxy", proxy), ("confident", confident), ("anchor", anchor)):
            if labels.shape != expected:
                raise InputError(f"{name} labels have shape {labels.shape}, the footage {expected}")
        self.footage, self.frames, self.crop, self.seed = footage, frames, crop, seed
        self.proxy = np.nan_to_num(proxy.astype(np.float32), nan=0.0)
        self.confident = confident.astype(bool)
        self.anchor = anchor.astype(np.float32)

    def batch(self, step: int) -> AdaptBatch:
        rng = np.random.default_rng([self.seed, step])
        (height, width), (crop_height, crop_width) = self.footage.size, self.crop
        t = int(rng.integers(0, self.footage.frames - self.frames + 1))
        y = int(rng.integers(0, height - crop_height + 1))
        x = int(rng.integers(0, width - crop_width + 1))
        window = (slice(t, t + self.frames), slice(y, y + crop_height), slice(x, x + crop_width))

        def views(images: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(images[window])).permute(0, 3, 1, 2).float()[None]

        def maps(labels: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(labels[window]))[None]

        return AdaptBatch(
            views(self.footage.left), views(self.footage.right), maps(self.proxy), maps(self.confident), maps(self.anchor)
        )
