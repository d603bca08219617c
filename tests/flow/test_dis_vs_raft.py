"""DIS against flows known to be right: the exact flow of a synthetic clip (runs everywhere) and a
trained RAFT on real frames (needs a released checkpoint): same direction convention, similar
magnitudes.

The trained-RAFT test needs a released checkpoint (trained RAFT weights), which cannot be
downloaded in the test environment: set ``BIDASTEREO_CHECKPOINT`` to ``bidastereo_sf.pth`` or
``bidastereo_sf_dr.pth`` to run it; with ``BIDASTEREO_REQUIRE_CHECKPOINT=1`` a missing checkpoint
(or ``../shared/real-demo``) fails instead of skipping. The random reference weights cannot stand
in: their RAFT computes no real flow; the synthetic clip's ground truth does, so CI checks DIS's
convention against it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from requirements import skip_unless_required

from bidastereo import StereoVideoModel
from bidastereo.flow import DISFlow
from bidastereo.io import read_rgb_image
from bidastereo.ops import Padding
from bidastereo.training.synthetic import SceneOptions, generate_clip

CHECKPOINT = os.environ.get("BIDASTEREO_CHECKPOINT")
DEMO = Path(__file__).resolve().parents[3] / "shared" / "real-demo" / "right"


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=1) / (a.norm(dim=1) * b.norm(dim=1) + 1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_dis_agrees_with_the_exact_flow_of_a_synthetic_clip(seed):
    """The clip's ``flow[t]`` is the right view's flow from frame t to t + 1: DIS's backward flow.
    Measured (1/4-resolution pixels): median disagreement 0.14 and 0.12 px (zero flow: 0.83 and
    1.05), median cosine 0.996 and 1.000."""
    clip = generate_clip(seed, SceneOptions(height=128, width=160, frames=3))
    frames = torch.from_numpy(clip.right).permute(0, 3, 1, 2).float()
    forward, backward = DISFlow().compute(frames, [0, 1])
    truth = torch.from_numpy(clip.flow).permute(0, 3, 1, 2).float()
    truth = 0.25 * F.interpolate(truth, size=(32, 40), mode="bilinear", align_corners=True)  # the contract's units
    assert (backward - truth).norm(dim=1).median() < 0.4
    moving = truth.norm(dim=1) > 0.25
    assert moving.float().mean() > 0.5
    assert cosine(backward, truth)[moving].median() > 0.95
    assert cosine(forward, truth)[moving].median() < -0.95  # the forward flow points back


def _require_checkpoint() -> None:
    if CHECKPOINT and DEMO.is_dir():
        return
    skip_unless_required(
        "needs trained RAFT weights: set BIDASTEREO_CHECKPOINT to a released checkpoint (and ../shared/real-demo)",
        "BIDASTEREO_REQUIRE_CHECKPOINT",
    )


def test_dis_and_trained_raft_agree_on_real_frames():
    _require_checkpoint()
    model = StereoVideoModel.from_pretrained(CHECKPOINT, device="cpu")
    paths = sorted(DEMO.glob("*.png"))[:2]
    frames = torch.from_numpy(np.stack([read_rgb_image(p) for p in paths])).permute(0, 3, 1, 2).float()
    frames = Padding.for_size(*frames.shape[-2:], 32, 128).pad(frames)
    raft_forward, raft_backward = model.flow.compute(frames, [0])
    dis_forward, dis_backward = DISFlow().compute(frames, [0])
    for raft, dis in ((raft_forward, dis_forward), (raft_backward, dis_backward)):
        difference = (raft - dis).norm(dim=1)
        assert difference.median() < 0.5, f"median disagreement {difference.median():.2f} px at 1/4 resolution"
        moving = raft.norm(dim=1) > 0.5  # where RAFT sees motion, DIS points the same way
        if moving.any():
            assert cosine(raft, dis)[moving].median() > 0.8
