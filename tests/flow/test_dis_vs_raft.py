"""DIS against a trained RAFT on real frames: same direction convention, similar magnitudes.

Needs a released checkpoint (trained RAFT weights), which cannot be downloaded in the test
environment: set ``BIDASTEREO_CHECKPOINT`` to ``bidastereo_sf.pth`` or ``bidastereo_sf_dr.pth``
to run it. The random reference weights cannot stand in: their RAFT computes no real flow.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from bidastereo import StereoVideoModel
from bidastereo.flow import DISFlow
from bidastereo.io import read_rgb_image
from bidastereo.ops import Padding

CHECKPOINT = os.environ.get("BIDASTEREO_CHECKPOINT")
DEMO = Path(__file__).resolve().parents[3] / "shared" / "real-demo" / "right"

pytestmark = pytest.mark.skipif(
    not CHECKPOINT or not DEMO.is_dir(),
    reason="needs trained RAFT weights: set BIDASTEREO_CHECKPOINT to a released checkpoint "
    "(and ../shared/real-demo for the frames)",
)


def test_dis_and_trained_raft_agree_on_real_frames():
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
            cosine = (raft * dis).sum(dim=1)[moving] / (raft.norm(dim=1)[moving] * dis.norm(dim=1)[moving] + 1e-6)
            assert cosine.median() > 0.8
