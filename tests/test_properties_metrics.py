"""Contract properties of bidastereo.metrics over sizes (1-pixel sides), frame counts, dtypes and
containers: tensors and arrays, ``[T, H, W]`` and ``[T, 1, H, W]``, uint8 and float frames give
identical scores, and each score has the symmetries its definition implies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo import ShapeError
from bidastereo.metrics import (
    DIS_MIN_SIDE,
    METRIC_NAMES,
    PixelScore,
    aggregate_metrics,
    dis_flows,
    flow_consistency,
    flow_consistency_from_frames,
    photometric_error,
    sequence_metrics,
)

SHAPES = st.tuples(st.integers(1, 4), st.integers(1, 9), st.integers(1, 9))
SEEDS = st.integers(0, 2**32 - 1)


def quarter_pixels(seed: int, shape: tuple[int, ...]) -> np.ndarray:
    """Disparities in quarter pixels: every sum and difference below is exact in float64."""
    return np.random.default_rng(seed).integers(0, 256, shape) / 4


def variants(array: np.ndarray) -> list[object]:
    """The same values as float32/float64, arrays/tensors, ``[T, H, W]``/``[T, 1, H, W]``."""
    return [
        array.astype(np.float32),
        torch.from_numpy(array),
        torch.from_numpy(array[:, None].astype(np.float32)),
        array[:, None],
    ]


def same(first: dict[str, float], second: dict[str, float]) -> bool:
    return first.keys() == second.keys() and all(
        first[name] == second[name] or (math.isnan(first[name]) and math.isnan(second[name])) for name in first
    )


def same_score(first: PixelScore, second: PixelScore) -> bool:
    """Equal scores, a NaN mean (no pixel used) equal to a NaN mean."""
    return (first.pixels_used, first.pixels_total) == (second.pixels_used, second.pixels_total) and (
        first.mean == second.mean or (math.isnan(first.mean) and math.isnan(second.mean))
    )


@settings(max_examples=40, deadline=None)
@given(shape=SHAPES, seed=SEEDS, strict=st.booleans(), with_mask=st.booleans())
def test_sequence_metrics_are_container_invariant_and_symmetric(shape, seed, strict, with_mask):
    pred, gt = quarter_pixels(seed, shape), quarter_pixels(seed + 1, shape)
    valid = np.random.default_rng(seed + 2).random(shape) > 0.3 if with_mask else None
    metrics = sequence_metrics(pred, gt, valid, strict=strict)
    assert tuple(metrics) == METRIC_NAMES
    if shape[0] == 1:
        assert all(math.isnan(metrics[name]) for name in METRIC_NAMES if name.startswith("temp_"))
    for other_pred, other_gt in zip(variants(pred), variants(gt)[::-1]):  # layouts mixed on purpose
        assert same(sequence_metrics(other_pred, other_gt, valid, strict=strict), metrics)
    assert same(sequence_metrics(gt, pred, valid, strict=strict), metrics)  # |pred - gt| is symmetric
    flipped = None if valid is None else valid[::-1, ::-1]
    assert same(sequence_metrics(pred[::-1, ::-1], gt[::-1, ::-1], flipped, strict=strict), metrics)  # time, rows


@settings(max_examples=40, deadline=None)
@given(
    values=st.lists(st.lists(st.floats(0, 100), min_size=len(METRIC_NAMES), max_size=len(METRIC_NAMES)), min_size=1, max_size=5),
    weight=st.integers(1, 50),
    data=st.data(),
)
def test_aggregate_metrics_weights_are_relative_and_order_free(values, weight, data):
    sequences = [dict(zip(METRIC_NAMES, row)) for row in values]
    plain = aggregate_metrics(sequences)
    assert plain.keys() == set(METRIC_NAMES)
    for name in METRIC_NAMES:
        column = [row[name] for row in sequences]
        assert min(column) - 1e-9 <= plain[name] <= max(column) + 1e-9
        assert math.isclose(aggregate_metrics(sequences, [weight] * len(sequences))[name], plain[name], rel_tol=1e-12, abs_tol=1e-12)
    order = data.draw(st.permutations(range(len(sequences))))
    weights = data.draw(st.lists(st.integers(0, 9), min_size=len(sequences), max_size=len(sequences)).filter(any))
    shuffled = aggregate_metrics([sequences[k] for k in order], [weights[k] for k in order])
    weighted = aggregate_metrics(sequences, weights)
    assert all(math.isclose(shuffled[name], weighted[name], rel_tol=1e-12, abs_tol=1e-12) for name in METRIC_NAMES)


@settings(max_examples=40, deadline=None)
@given(shape=SHAPES.filter(lambda shape: shape[0] >= 2), seed=SEEDS)
def test_zero_flow_consistency_is_the_mean_change_of_disparity(shape, seed):
    disparity = quarter_pixels(seed, shape)
    frames, height, width = shape
    zero = np.zeros((frames - 1, 2, height, width))
    score = flow_consistency(disparity, zero, zero)
    assert (score.pixels_used, score.pixels_total) == ((frames - 1) * height * width,) * 2
    assert math.isclose(score.mean, float(np.abs(np.diff(disparity, axis=0)).mean()), rel_tol=1e-12, abs_tol=1e-12)
    for other in variants(disparity):
        for flows in (zero.astype(np.float32), torch.from_numpy(zero)):
            assert flow_consistency(other, flows, flows) == score


@settings(max_examples=30, deadline=None)
@given(shape=SHAPES, seed=SEEDS, shift=st.integers(-3, 3))
def test_photometric_error_is_container_invariant_and_zero_for_the_true_disparity(shape, seed, shift):
    frames, height, width = shape
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (frames, height, width, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (frames, height, width, 3), dtype=np.uint8)
    disparity = quarter_pixels(seed, shape)
    score = photometric_error(left, right, disparity)
    assert score.pixels_total == frames * height * width and 0 <= score.pixels_used <= score.pixels_total
    for dtype in (np.float32, np.float64):
        other = photometric_error(left.astype(dtype), torch.from_numpy(right.astype(dtype)), disparity[:, None])
        assert same_score(other, score)
    # right(x - d) == left(x) with a constant integer d: zero error wherever the sample is inside.
    shifted = np.roll(left, shift, axis=2)  # shifted[x] = left[x - shift]
    exact = photometric_error(left, shifted, np.full(shape, float(-shift)))
    assert exact.pixels_used == frames * height * (width - abs(shift) if abs(shift) < width else 0)
    assert exact.mean == 0 or (exact.pixels_used == 0 and math.isnan(exact.mean))


@settings(max_examples=8, deadline=None)
@given(frames=st.integers(2, 3), height=st.integers(DIS_MIN_SIDE, 40), width=st.integers(DIS_MIN_SIDE, 40), seed=SEEDS)
def test_dis_flows_and_the_one_call_score_agree_for_every_container(frames, height, width, seed):
    video = np.random.default_rng(seed).integers(0, 256, (frames, height, width, 3), dtype=np.uint8)
    flow_to_next, flow_to_previous = dis_flows(video)
    assert flow_to_next.shape == flow_to_previous.shape == (frames - 1, 2, height, width)
    assert flow_to_next.dtype == torch.float32 and torch.isfinite(flow_to_next).all()
    for other in (torch.from_numpy(video), video.astype(np.float64)):
        again = dis_flows(other)
        assert torch.equal(again[0], flow_to_next) and torch.equal(again[1], flow_to_previous)
    disparity = quarter_pixels(seed, (frames, height, width))
    whole = flow_consistency(disparity, flow_to_next, flow_to_previous)
    one_call = flow_consistency_from_frames(video, disparity)
    assert (one_call.pixels_used, one_call.pixels_total) == (whole.pixels_used, whole.pixels_total)
    assert math.isclose(one_call.mean, whole.mean, rel_tol=1e-9) or (math.isnan(one_call.mean) and math.isnan(whole.mean))


@settings(max_examples=10, deadline=None)
@given(frames=st.integers(2, 3), short=st.integers(1, DIS_MIN_SIDE - 1), long=st.integers(1, 64), transpose=st.booleans())
def test_frames_too_small_for_dis_get_a_clear_error(frames, short, long, transpose):
    shape = (frames, long, short) if transpose else (frames, short, long)
    with pytest.raises(ShapeError, match=f"DIS needs both sides of {DIS_MIN_SIDE} px or more"):
        dis_flows(np.zeros((*shape, 3), np.uint8))
