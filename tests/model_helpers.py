"""Small models and clips for tests that exercise behaviour rather than the authors' numerics."""

from __future__ import annotations

import torch

from bidastereo import StereoVideoModel
from bidastereo.config import BiDAStereoConfig, EncoderConfig, RAFTConfig, StereoConfig
from bidastereo.flow import FlowBackend
from bidastereo.network import RAFT, BiDAStereoNet


def tiny_config() -> BiDAStereoConfig:
    """A narrow BiDAStereo (about 1% of the width): same computation, milliseconds per window."""
    encoder = EncoderConfig(widths=(8, 8, 8), output_dim=32)
    raft = RAFTConfig(
        encoder=encoder, hidden_dim=16, context_dim=16, motion_corr_dims=(16, 16), motion_flow_dims=(8, 8),
        head_dim=16, motion_dim=16, iters=2,
    )
    stereo = StereoConfig(
        encoder=encoder, hidden_dim=16, context_dim=16, motion_state_dim=4, motion_dim=16, corr_group_dim=8,
        motion_corr_dim=16, motion_flow_dims=(8, 8), head_dim=16,
    )
    return BiDAStereoConfig(raft=raft, stereo=stereo)


def tiny_model(seed: int = 0, **options) -> StereoVideoModel:
    torch.manual_seed(seed)
    config = tiny_config()
    return StereoVideoModel(BiDAStereoNet(config), RAFT(config.raft), device="cpu", **options)


def random_clip(frames: int = 3, height: int = 40, width: int = 48, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    shape = (frames, 3, height, width)
    return (
        torch.randint(0, 256, shape, generator=generator, dtype=torch.uint8),
        torch.randint(0, 256, shape, generator=generator, dtype=torch.uint8),
    )


class CountingFlow(FlowBackend):
    """Wraps a backend and records every pair it is asked for, by frame ids."""

    name = "counting"

    def __init__(self, inner: FlowBackend) -> None:
        self.inner, self.pairs = inner, []

    def compute(self, frames, pairs, *, frame_ids=None):
        self.pairs += [(frame_ids[p], frame_ids[p + 1]) for p in pairs]
        return self.inner.compute(frames, pairs, frame_ids=frame_ids)

    def reset(self):
        self.inner.reset()
