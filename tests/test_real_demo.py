"""Smoke test on the real stereo clip in ../shared/real-demo (used in place, never copied).

Like the golden tests (conftest.py), it is skipped where the frames are missing, except when
``BIDASTEREO_REQUIRE_REFERENCE=1`` (set by ``.ci/run``): then it fails.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from requirements import skip_unless_required

from bidastereo.io import open_stereo

DEMO = Path(__file__).resolve().parents[2] / "shared" / "real-demo"


@pytest.fixture(scope="module")
def demo() -> Path:
    if not (DEMO / "left").is_dir():
        skip_unless_required(f"real demo frames not found at {DEMO}", "BIDASTEREO_REQUIRE_REFERENCE")
    return DEMO


@pytest.mark.golden
@pytest.mark.slow
def test_real_frames_stream_end_to_end(demo, reference_model):
    """Ten 640x360 pairs read lazily, resized, streamed: finite, non-negative, one output each."""
    frames = open_stereo(demo / "left", demo / "right", resize=(90, 160))
    assert len(frames) == 10
    outputs = list(reference_model.stream(frames, iters=2, window=4, overlap=1, flow="dis"))
    assert [index for index, _ in outputs] == list(range(10))
    for _, disparity in outputs:
        assert disparity.shape == (90, 160) and torch.isfinite(disparity).all() and (disparity >= 0).all()
