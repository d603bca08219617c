"""Tests of the scores without ground truth in bidastereo.metrics: the flow-consistency score
(with DIS flows and with hand-made flows) and the left-right photometric error."""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest
import torch

from bidastereo.errors import InputError, ShapeError
from bidastereo.metrics import (
    PixelScore,
    dis_flows,
    flow_consistency,
    flow_consistency_from_frames,
    photometric_error,
)

FRAMES, HEIGHT, WIDTH = 4, 48, 64


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB uint8 texture ``[height, width, 3]``."""
    generator = np.random.default_rng(seed)
    return cv2.GaussianBlur(generator.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)


def smooth_disparity(height: int, width: int) -> np.ndarray:
    """A smooth, non-constant disparity pattern ``[height, width]`` between 4 and 16 px."""
    ys, xs = np.mgrid[0:height, 0:width]
    return 10 + 4 * np.sin(xs / 7.0) + 2 * np.cos(ys / 9.0)


def static_frames() -> np.ndarray:
    return np.stack([texture(HEIGHT, WIDTH)] * FRAMES)


def translating_scene(speed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Frames and disparity of a textured scene moving left by ``speed`` px per frame, each
    scene point keeping its disparity: the flow-consistency score should be ~0."""
    canvas_width = WIDTH + speed * FRAMES
    canvas, pattern = texture(HEIGHT, canvas_width), smooth_disparity(HEIGHT, canvas_width)
    frames = np.stack([canvas[:, speed * t : speed * t + WIDTH] for t in range(FRAMES)])
    disparity = np.stack([pattern[:, speed * t : speed * t + WIDTH] for t in range(FRAMES)])
    return frames, disparity


# --------------------------------------------------------------------------------- flow consistency
def test_static_scene_of_constant_disparity_scores_exactly_zero():
    frames = static_frames()
    disparity = np.full((FRAMES, HEIGHT, WIDTH), 7.5, dtype=np.float32)
    score = flow_consistency_from_frames(frames, disparity)
    assert score.mean == 0.0
    assert score.pixels_total == (FRAMES - 1) * HEIGHT * WIDTH and score.used_fraction > 0.9
    flow_to_next, flow_to_previous = dis_flows(frames)
    assert flow_to_next.shape == flow_to_previous.shape == (FRAMES - 1, 2, HEIGHT, WIDTH)
    assert flow_consistency(disparity, flow_to_next, flow_to_previous) == score


def test_score_grows_with_per_frame_noise():
    frames = static_frames()
    noise = np.random.default_rng(1).normal(0, 1, (FRAMES, HEIGHT, WIDTH))
    base = np.stack([smooth_disparity(HEIGHT, WIDTH)] * FRAMES)
    scores = [flow_consistency_from_frames(frames, base + std * noise).mean for std in (0.5, 1.0, 2.0)]
    assert 0 < scores[0] < scores[1] < scores[2]
    # Static frames: the flow is zero, so the score is E|n1 - n0| = 2 std / sqrt(pi).
    assert scores[1] == pytest.approx(2 / math.sqrt(math.pi), rel=0.1)


def test_translating_scene_whose_points_keep_their_disparity_scores_about_zero():
    frames, disparity = translating_scene()
    score = flow_consistency_from_frames(frames, disparity)
    noise = np.random.default_rng(2).normal(0, 0.5, disparity.shape)
    noisy = flow_consistency_from_frames(static_frames(), disparity + noise)
    flow_to_next, flow_to_previous = dis_flows(frames)
    without_motion = flow_consistency(disparity, torch.zeros_like(flow_to_next), torch.zeros_like(flow_to_previous))
    assert score.mean < 0.05 and score.mean < noisy.mean / 10 and score.mean < without_motion.mean / 10
    # The 2 px that leave the frame on the left at each step are excluded.
    assert score.used_fraction <= 1 - 2 / WIDTH
    assert flow_to_next[:, 0, 8:-8, 8:-8].mean() == pytest.approx(-2, abs=0.05)


def test_pixels_failing_the_fb_check_or_leaving_the_frame_are_excluded():
    height, width = 6, 8
    xs = np.broadcast_to(np.arange(width, dtype=np.float64), (height, width))
    disparity = np.stack([np.zeros((height, width)), xs])  # d[1](x, y) = x
    flow_to_next = np.zeros((1, 2, height, width))
    flow_to_next[0, 0] = 1.5  # x + 1.5 is outside the frame for x = 6, 7
    flow_to_previous = np.zeros((1, 2, height, width))
    flow_to_previous[0, 0] = -1.5
    flow_to_previous[0, 0, 0] = 1.5  # row 0 disagrees: |1.5 + 1.5| = 3 > 1 + 0.05 * 3
    score = flow_consistency(disparity, flow_to_next, flow_to_previous)
    # Rows 1-5, columns 0-5: |d[1](x + 1.5) - 0| = x + 1.5, mean 4.
    assert score == PixelScore(mean=4.0, pixels_used=30, pixels_total=48)
    # The backward flow is read where the pixel lands: with y + 3, rows 0-2 land on rows 3-5,
    # where the flows agree, so row 0 is used now; rows 3-5 leave the frame.
    flow_to_next[0, 1] = 3.0
    flow_to_previous[0, 1] = -3.0
    assert flow_consistency(disparity, flow_to_next, flow_to_previous) == PixelScore(4.0, 18, 48)


def test_fb_threshold_grows_with_the_flow_length():
    height, width = 4, 40
    disparity = np.zeros((2, height, width))
    flow_to_next = np.zeros((1, 2, height, width))
    flow_to_next[0, 0] = 20.0
    flow_to_previous = np.zeros((1, 2, height, width))
    flow_to_previous[0, 0] = -20.0 + 1.5  # fb error 1.5 < 1 + 0.05 * (20 + 18.5)
    assert flow_consistency(disparity, flow_to_next, flow_to_previous).pixels_used == height * 20
    assert flow_consistency(disparity, flow_to_next, flow_to_previous, relative_fb_error=0).pixels_used == 0
    assert math.isnan(flow_consistency(disparity, flow_to_next, flow_to_previous, relative_fb_error=0).mean)
    absolute_only = flow_consistency(disparity, flow_to_next, flow_to_previous, max_fb_error=2, relative_fb_error=0)
    assert absolute_only.pixels_used == height * 20


def test_tensor_and_array_inputs_agree():
    frames, disparity = translating_scene()
    flows = dis_flows(frames)
    expected = flow_consistency(disparity, *flows)
    as_float32 = flow_consistency(torch.from_numpy(disparity).float()[:, None], *(flow.numpy() for flow in flows))
    assert as_float32.mean == pytest.approx(expected.mean, rel=1e-6)
    assert flow_consistency_from_frames(torch.from_numpy(frames), disparity) == expected


def test_bad_consistency_inputs_get_one_clear_error():
    disparity = np.zeros((3, 16, 20))
    flows = np.zeros((2, 2, 16, 20))
    message = "flow_to_next has shape (2, 2, 16, 21) but disparity of shape (3, 16, 20) needs [2, 2, 16, 20]"
    with pytest.raises(ShapeError, match=re.escape(message)):
        flow_consistency(disparity, np.zeros((2, 2, 16, 21)), flows)
    with pytest.raises(ShapeError, match=re.escape("flow_to_previous has shape (3, 2, 16, 20)")):
        flow_consistency(disparity, flows, np.zeros((3, 2, 16, 20)))
    with pytest.raises(ShapeError, match="flow_to_next has shape .* channels \\(x, y\\)"):
        flow_consistency(disparity, np.zeros((2, 16, 20, 2)), flows)
    with pytest.raises(InputError, match="disparity has 1 frame; the consistency score needs at least 2 frames"):
        flow_consistency(disparity[:1], flows[:0], flows[:0])
    with pytest.raises(InputError, match="disparity has 1 frame"):
        flow_consistency_from_frames(np.zeros((1, 16, 20, 3), np.uint8), disparity[:1])
    bad = disparity.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(InputError, match="disparity contains 1 NaN or infinite values"):
        flow_consistency(bad, flows, flows)
    bad_flows = flows.copy()
    bad_flows[0, 0, 0, 0] = np.inf
    with pytest.raises(InputError, match="flow_to_previous contains 1 NaN or infinite values"):
        flow_consistency(disparity, flows, bad_flows)
    with pytest.raises(InputError, match="must be finite and >= 0"):
        flow_consistency(disparity, flows, flows, max_fb_error=-1)
    message = "frames has shape (3, 16, 21, 3) but disparity has shape (3, 16, 20)"
    with pytest.raises(ShapeError, match=re.escape(message)):
        flow_consistency_from_frames(np.zeros((3, 16, 21, 3), np.uint8), disparity)
    with pytest.raises(ShapeError, match="DIS needs both sides of 16 px or more"):
        flow_consistency_from_frames(np.zeros((3, 8, 8)), np.zeros((3, 8, 8)))
    frames = np.zeros((3, 16, 20, 3))
    frames[2, 0, 0, 1] = np.nan
    with pytest.raises(InputError, match="frames frame 2 contains 1 NaN"):
        flow_consistency_from_frames(frames, disparity)


# --------------------------------------------------------------------------------- photometric error
def shifted_stereo(shift: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Left and right views ``[FRAMES, H, W, 3]`` with ``right(x - shift) == left(x)``."""
    canvas = texture(HEIGHT, WIDTH + shift + FRAMES, seed=3)
    left = np.stack([canvas[:, t : t + WIDTH] for t in range(FRAMES)])
    right = np.stack([canvas[:, t + shift : t + shift + WIDTH] for t in range(FRAMES)])
    return left, right


def test_exact_disparity_gives_zero_and_a_wrong_one_more():
    left, right = shifted_stereo(5)
    disparity = np.full((FRAMES, HEIGHT, WIDTH), 5.0)
    score = photometric_error(left, right, disparity)
    # Columns x < 5 sample outside the right image and are excluded.
    assert score == PixelScore(0.0, FRAMES * HEIGHT * (WIDTH - 5), FRAMES * HEIGHT * WIDTH)
    assert photometric_error(left, right, disparity + 1).mean > 1.0
    assert photometric_error(left, right, disparity - 0.5).mean > 0.5
    as_floats = photometric_error(
        torch.from_numpy(left).double(), right.astype(np.float32), torch.from_numpy(disparity)[:, None]
    )
    assert as_floats == score


def test_mask_restricts_the_photometric_error():
    left, right = shifted_stereo(5)
    disparity = np.full((FRAMES, HEIGHT, WIDTH), 6.0)
    mask = np.zeros((FRAMES, HEIGHT, WIDTH), dtype=bool)
    mask[:, :10, 20:30] = True
    score = photometric_error(left, right, disparity, mask)
    expected = np.abs(
        right[:, :10, 14:24].astype(np.float64) - left[:, :10, 20:30].astype(np.float64)
    ).mean()
    assert score.pixels_used == FRAMES * 10 * 10
    assert score.mean == pytest.approx(expected, rel=1e-12)
    assert photometric_error(left, right, disparity, mask.astype(np.float32)) == score
    assert math.isnan(photometric_error(left, right, disparity, np.zeros_like(mask)).mean)


@pytest.mark.outside_annotations
def test_bad_photometric_inputs_get_one_clear_error():
    left, right = shifted_stereo(5)
    disparity = np.full((FRAMES, HEIGHT, WIDTH), 5.0)
    message = f"right has shape {(FRAMES, HEIGHT, WIDTH - 1, 3)} but disparity has shape"
    with pytest.raises(ShapeError, match=re.escape(message)):
        photometric_error(left, right[:, :, 1:], disparity)
    message = "left has shape (4, 3, 48, 64); expected RGB frames [T, H, W, 3] (a [T, 3, H, W]"
    with pytest.raises(ShapeError, match=re.escape(message)):
        photometric_error(torch.from_numpy(left).permute(0, 3, 1, 2), right, disparity)
    message = "left has shape (4, 48, 64, 3) but disparity has shape (3, 48, 64)"
    with pytest.raises(ShapeError, match=re.escape(message)):
        photometric_error(left, right, disparity[:3])
    with pytest.raises(ShapeError, match="mask has shape"):
        photometric_error(left, right, disparity, np.ones((FRAMES, HEIGHT, 3), dtype=bool))
    bad = disparity.copy()
    bad[2, 1, 3] = np.nan
    with pytest.raises(InputError, match="disparity contains 1 NaN"):
        photometric_error(left, right, bad)
    with pytest.raises(InputError, match="right must be a torch.Tensor or numpy.ndarray, got list"):
        photometric_error(left, [right], disparity)


def test_pooled_scores_weight_by_pixels_used():
    pooled = PixelScore.pooled([PixelScore(1.0, 10, 20), PixelScore(math.nan, 0, 20), PixelScore(4.0, 30, 40)])
    assert pooled == PixelScore(3.25, 40, 80) and pooled.used_fraction == 0.5
    assert math.isnan(PixelScore.pooled([]).mean) and math.isnan(PixelScore.pooled([]).used_fraction)


def test_consistency_mask_keeps_only_pixels_defined_in_both_frames():
    frames = static_frames()
    disparity = np.full((FRAMES, HEIGHT, WIDTH), 8.0)
    disparity[1:, :, : WIDTH // 2] = 20.0  # a change, but only where the mask leaves pixels out
    mask = np.ones((FRAMES, HEIGHT, WIDTH), bool)
    mask[:, :, : WIDTH // 2] = False
    everywhere = flow_consistency_from_frames(frames, disparity)
    masked = flow_consistency_from_frames(frames, disparity, mask=mask)
    assert everywhere.mean > 1.0
    assert masked.mean == pytest.approx(0.0, abs=1e-9)
    assert masked.pixels_used < everywhere.pixels_used
    with pytest.raises(ShapeError, match="mask has shape"):
        flow_consistency_from_frames(frames, disparity, mask=mask[:, :-1])
