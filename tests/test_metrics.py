"""Tests of bidastereo.metrics: golden agreement with the authors' code, hand-computed
cases of both denominators, input handling, aggregation and a few properties."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bidastereo.errors import InputError, ShapeError
from bidastereo.metrics import (
    BAD_PIXEL_THRESHOLDS,
    ERROR_KINDS,
    METRIC_NAMES,
    aggregate_metrics,
    metric_name,
    sequence_metrics,
)


@pytest.mark.golden
def test_golden_metrics_match_the_authors_code(reference_dir: Path) -> None:
    from safetensors.torch import load_file

    golden = load_file(reference_dir / "golden_metrics.safetensors")
    metrics = sequence_metrics(golden["pred"], golden["gt"], golden["mask"])
    expected = {
        key.removeprefix("result."): float(value)
        for key, value in golden.items()
        if key.startswith("result.")
    }
    assert set(expected) == set(METRIC_NAMES)
    assert list(metrics) == list(METRIC_NAMES)
    for name, value in expected.items():
        assert metrics[name] == pytest.approx(value, rel=1e-4), name


@pytest.mark.golden
def test_golden_strict_variant_differs(reference_dir: Path) -> None:
    """The golden sequence has exact zeros, so the two denominators must disagree."""
    from safetensors.torch import load_file

    golden = load_file(reference_dir / "golden_metrics.safetensors")
    authors = sequence_metrics(golden["pred"], golden["gt"], golden["mask"])
    strict = sequence_metrics(golden["pred"], golden["gt"], golden["mask"], strict=True)
    for name in METRIC_NAMES:
        assert strict[name] < authors[name], name


# A hand-made sequence, T = 2 frames of 1 x 4 pixels; pixel 2 is invalid in frame 1.
HAND_PRED = np.array([[[1.0, 2.0, 5.0, 0.0]], [[2.0, 5.0, 9.0, 0.0]]])
HAND_GT = np.array([[[1.0, 3.0, 3.0, 0.0]], [[1.0, 4.0, 0.0, 0.0]]])
HAND_VALID = np.array([[[True, True, True, True]], [[True, True, False, True]]])


def test_strict_hand_computed() -> None:
    metrics = sequence_metrics(HAND_PRED, HAND_GT, HAND_VALID, strict=True)
    # Frame errors |pred - gt| at the 7 valid pixels: frame 0: 0, 1, 2, 0; frame 1: 1, 1, 0.
    # mean = (0+1+2+0+1+1+0) / 7 = 5/7; > 0.5: {1, 2, 1, 1} = 4/7; > 1: {2} = 1/7; > 2: none.
    assert metrics["epe_mean"] == pytest.approx(5 / 7)
    assert metrics["epe_bad_0.5px"] == pytest.approx(100 * 4 / 7)
    assert metrics["epe_bad_1px"] == pytest.approx(100 * 1 / 7)
    assert metrics["epe_bad_2px"] == 0.0
    assert metrics["epe_bad_3px"] == 0.0
    # Pixels 0, 1, 3 are valid in both frames:
    # pixel 0: (1-2) - (1-1) = -1 -> 1; pixel 1: (2-5) - (3-4) = -2 -> 2; pixel 3: 0.
    # mean = 3/3 = 1; > 0.5: 2/3; > 1: 1/3; > 2: none (2 is not greater than 2).
    assert metrics["temp_epe_mean"] == pytest.approx(1.0)
    assert metrics["temp_epe_bad_0.5px"] == pytest.approx(100 * 2 / 3)
    assert metrics["temp_epe_bad_1px"] == pytest.approx(100 * 1 / 3)
    assert metrics["temp_epe_bad_2px"] == 0.0
    assert metrics["temp_epe_bad_3px"] == 0.0


def test_authors_denominator_hand_computed() -> None:
    metrics = sequence_metrics(HAND_PRED, HAND_GT, HAND_VALID)
    # Same errors as above, divided by the count of non-zero errors instead:
    # frame errors 1, 2, 1, 1 -> mean 5/4, > 0.5: 4/4, > 1: 1/4.
    assert metrics["epe_mean"] == pytest.approx(5 / 4)
    assert metrics["epe_bad_0.5px"] == pytest.approx(100.0)
    assert metrics["epe_bad_1px"] == pytest.approx(25.0)
    assert metrics["epe_bad_2px"] == 0.0
    # temporal errors 1, 2 -> mean 3/2, > 0.5: 2/2, > 1: 1/2.
    assert metrics["temp_epe_mean"] == pytest.approx(1.5)
    assert metrics["temp_epe_bad_0.5px"] == pytest.approx(100.0)
    assert metrics["temp_epe_bad_1px"] == pytest.approx(50.0)
    assert metrics["temp_epe_bad_3px"] == 0.0


def test_metric_names() -> None:
    assert METRIC_NAMES == (
        "epe_mean", "epe_bad_0.5px", "epe_bad_1px", "epe_bad_2px", "epe_bad_3px",
        "temp_epe_mean", "temp_epe_bad_0.5px", "temp_epe_bad_1px", "temp_epe_bad_2px",
        "temp_epe_bad_3px",
    )  # fmt: skip
    with pytest.raises(InputError, match="unknown error kind 'tepe'"):
        metric_name("tepe")


def random_sequence(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quarter-pixel disparities, exactly representable in float16 and bfloat16."""
    generator = np.random.default_rng(seed)
    pred = generator.integers(0, 64, size=(3, 1, 5, 6)) / 4
    gt = generator.integers(0, 64, size=(3, 1, 5, 6)) / 4
    valid = generator.random((3, 1, 5, 6)) > 0.3
    return pred, gt, valid


@pytest.mark.parametrize("strict", [False, True])
def test_tensor_numpy_dtypes_and_layouts_agree(strict: bool) -> None:
    pred, gt, valid = random_sequence(0)
    expected = sequence_metrics(pred, gt, valid, strict=strict)
    variants = [
        (torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid)),
        (pred.astype(np.float32), gt.astype(np.float16), valid.astype(np.float32)),
        (
            torch.from_numpy(pred).to(torch.bfloat16),
            torch.from_numpy(gt).to(torch.float16),
            torch.from_numpy(valid).float(),
        ),
        (pred[:, 0], gt[:, 0], valid[:, 0]),
        (torch.from_numpy(pred[:, 0]), gt, valid[:, 0]),  # layouts may be mixed
    ]
    for variant_pred, variant_gt, variant_valid in variants:
        assert sequence_metrics(variant_pred, variant_gt, variant_valid, strict=strict) == expected


def test_float_valid_means_greater_than_one_half() -> None:
    pred, gt, valid = random_sequence(1)
    soft_valid = np.where(valid, 0.7, 0.3)
    soft_valid[0, 0, 0, 0] = 0.5  # 0.5 itself is invalid
    valid[0, 0, 0, 0] = False
    assert sequence_metrics(pred, gt, soft_valid) == sequence_metrics(pred, gt, valid)


def test_no_valid_pixel_is_nan() -> None:
    pred, gt, _ = random_sequence(2)
    metrics = sequence_metrics(pred, gt, np.zeros(pred.shape, dtype=bool))
    assert all(math.isnan(value) for value in metrics.values())


def test_single_frame_has_nan_temporal_metrics() -> None:
    pred, gt, valid = random_sequence(3)
    metrics = sequence_metrics(pred[:1], gt[:1], valid[:1])
    for name in METRIC_NAMES:
        assert math.isnan(metrics[name]) == name.startswith("temp_epe"), name


def test_perfect_prediction_is_zero_in_both_modes() -> None:
    _, gt, valid = random_sequence(4)
    for strict in (False, True):
        assert set(sequence_metrics(gt, gt, valid, strict=strict).values()) == {0.0}


def test_shape_mismatch_names_both_shapes() -> None:
    pred = torch.zeros(3, 1, 4, 5)
    message = "pred has shape (3, 1, 4, 5) but gt has shape (3, 1, 4, 6)"
    with pytest.raises(ShapeError, match=re.escape(message)):
        sequence_metrics(pred, torch.zeros(3, 1, 4, 6))
    message = "valid has shape (2, 4, 5) but pred has shape (3, 1, 4, 5)"
    with pytest.raises(ShapeError, match=re.escape(message)):
        sequence_metrics(pred, pred, torch.ones(2, 4, 5))
    message = "pred has shape (3, 2, 4, 5); expected [T, 1, H, W] or [T, H, W]"
    with pytest.raises(ShapeError, match=re.escape(message)):
        sequence_metrics(torch.zeros(3, 2, 4, 5), pred)
    with pytest.raises(ShapeError, match=re.escape("gt has shape (4, 5); expected")):
        sequence_metrics(pred, np.zeros((4, 5)))
    with pytest.raises(ShapeError, match="every dimension must be non-zero"):
        sequence_metrics(torch.zeros(0, 4, 5), torch.zeros(0, 4, 5))


def test_non_finite_values_are_rejected() -> None:
    pred, gt, valid = random_sequence(5)
    pred[1, 0, 2, 3] = np.nan
    with pytest.raises(InputError, match="pred contains 1 NaN or infinite values"):
        sequence_metrics(pred, gt, valid)
    pred[1, 0, 2, 3] = 1.0
    gt[0, 0, 0, 0] = np.nan
    valid[0, 0, 0, 0] = True
    with pytest.raises(InputError, match="gt contains 1 NaN or infinite values at valid pixels"):
        sequence_metrics(pred, gt, valid)
    # NaN ground truth at an invalid pixel is a placeholder and is ignored.
    valid[0, 0, 0, 0] = False
    gt_without_nan = gt.copy()
    gt_without_nan[0, 0, 0, 0] = 0.0
    assert sequence_metrics(pred, gt, valid) == sequence_metrics(pred, gt_without_nan, valid)


@pytest.mark.outside_annotations
def test_non_array_and_non_real_inputs_are_rejected() -> None:
    with pytest.raises(InputError, match="pred must be a torch.Tensor or numpy.ndarray, got list"):
        sequence_metrics([[[1.0]]], np.ones((1, 1, 1)))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="gt has dtype complex128; expected real numbers"):
        sequence_metrics(np.ones((1, 1, 1)), np.ones((1, 1, 1), dtype=complex))
    with pytest.raises(InputError, match="pred has dtype torch.bool; expected real numbers"):
        sequence_metrics(torch.ones(1, 1, 1, dtype=torch.bool), torch.ones(1, 1, 1))


def test_aggregate_plain_and_frame_weighted_mean() -> None:
    first = dict.fromkeys(METRIC_NAMES, 1.0)
    second = dict.fromkeys(METRIC_NAMES, 4.0)
    assert aggregate_metrics([first, second]) == dict.fromkeys(METRIC_NAMES, 2.5)
    # Frame counts 3 and 1: (3 * 1 + 1 * 4) / 4 = 1.75.
    assert aggregate_metrics([first, second], weights=[3, 1]) == dict.fromkeys(METRIC_NAMES, 1.75)


def test_aggregate_leaves_out_nan() -> None:
    pred, gt, valid = random_sequence(6)
    long_sequence = sequence_metrics(pred, gt, valid)
    one_frame = sequence_metrics(pred[:1], gt[:1], valid[:1])
    aggregate = aggregate_metrics([long_sequence, one_frame], weights=[3, 1])
    for name in METRIC_NAMES:
        if name.startswith("temp_epe"):
            assert aggregate[name] == pytest.approx(long_sequence[name])
        else:
            expected = (3 * long_sequence[name] + one_frame[name]) / 4
            assert aggregate[name] == pytest.approx(expected)
    only_nan = aggregate_metrics([one_frame])
    assert math.isnan(only_nan["temp_epe_mean"])


def test_aggregate_rejects_bad_input() -> None:
    metrics = dict.fromkeys(METRIC_NAMES, 1.0)
    with pytest.raises(InputError, match="at least one sequence"):
        aggregate_metrics([])
    with pytest.raises(InputError, match="sequence 1 has metrics"):
        aggregate_metrics([metrics, {"epe_mean": 1.0}])
    with pytest.raises(InputError, match="got 1 weights for 2 sequences"):
        aggregate_metrics([metrics, metrics], weights=[1.0])
    with pytest.raises(InputError, match="finite and non-negative"):
        aggregate_metrics([metrics, metrics], weights=[1.0, -1.0])


# Sequences of quarter-pixel values: every sum and difference below is exact in float64,
# so properties can be checked with equality.
shapes = st.tuples(st.integers(1, 4), st.integers(1, 4), st.integers(1, 4))
quarter_pixels = st.integers(-32, 32).map(lambda quarters: quarters / 4)


@st.composite
def sequences(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    shape = draw(shapes)
    pred = draw(arrays(np.float64, shape, elements=quarter_pixels))
    gt = draw(arrays(np.float64, shape, elements=quarter_pixels))
    valid = draw(arrays(np.bool_, shape))
    return pred, gt, valid


def same_metrics(first: dict[str, float], second: dict[str, float]) -> bool:
    return all(
        first[name] == second[name] or (math.isnan(first[name]) and math.isnan(second[name]))
        for name in METRIC_NAMES
    )


@settings(max_examples=60, deadline=None)
@given(sequences())
def test_property_perfect_prediction_has_zero_strict_error(
    sequence: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    _, gt, valid = sequence
    metrics = sequence_metrics(gt, gt, valid, strict=True)
    has_pairs = bool((valid[:-1] & valid[1:]).any())
    for name, value in metrics.items():
        defined = has_pairs if name.startswith("temp_epe") else bool(valid.any())
        assert value == 0.0 if defined else math.isnan(value), name


@settings(max_examples=60, deadline=None)
@given(sequences(), st.booleans())
def test_property_bad_pixels_do_not_increase_with_threshold(
    sequence: tuple[np.ndarray, np.ndarray, np.ndarray], strict: bool
) -> None:
    metrics = sequence_metrics(*sequence, strict=strict)
    for kind in ERROR_KINDS:
        percentages = [metrics[metric_name(kind, threshold)] for threshold in BAD_PIXEL_THRESHOLDS]
        if not math.isnan(percentages[0]):
            assert percentages == sorted(percentages, reverse=True)
            assert 0.0 <= percentages[-1] and percentages[0] <= 100.0


@settings(max_examples=60, deadline=None)
@given(sequences(), st.integers(-100, 100), st.booleans())
def test_property_common_offset_changes_nothing(
    sequence: tuple[np.ndarray, np.ndarray, np.ndarray], offset: int, strict: bool
) -> None:
    pred, gt, valid = sequence
    shifted = sequence_metrics(pred + offset, gt + offset, valid, strict=strict)
    assert same_metrics(shifted, sequence_metrics(pred, gt, valid, strict=strict))


@settings(max_examples=60, deadline=None)
@given(sequences())
def test_property_authors_denominator_never_below_strict(
    sequence: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> None:
    """Non-zero errors are a subset of the valid ones, so each quirk value is >= strict."""
    authors = sequence_metrics(*sequence)
    strict = sequence_metrics(*sequence, strict=True)
    for name in METRIC_NAMES:
        if not math.isnan(strict[name]):
            assert authors[name] >= strict[name] - 1e-12, name


# ----------------------------------------------------------------------------- depth edges
def test_edge_band_marks_both_sides_of_a_jump_out_to_the_radius():
    from bidastereo.metrics import edge_band

    disparity = torch.full((2, 6, 12), 10.0)
    disparity[:, :, 6:] = 20.0  # a vertical depth edge between columns 5 and 6
    for radius in (0, 1, 2):
        band = edge_band(disparity, radius=radius)
        assert band.dtype == torch.bool and band.shape == disparity.shape
        expected = torch.zeros(12, dtype=torch.bool)
        expected[5 - radius : 7 + radius] = True
        assert torch.equal(band, expected.expand(2, 6, 12)), radius
    assert not edge_band(torch.full((5, 7), 3.0)).any()  # no edge, no band
    assert not edge_band(disparity, jump=10.0).any()  # a jump of exactly 10 px is not above 10
    slope = torch.arange(12.0).expand(6, 12) * 0.9  # a slanted plane: steps of 0.9 px are no edges
    assert not edge_band(slope).any()


def test_edge_band_epe_counts_the_band_only():
    from bidastereo.metrics import edge_band_epe

    truth = np.full((1, 8, 16), 5.0)
    truth[:, 4:, :] = 30.0  # a horizontal edge between rows 3 and 4
    prediction = truth.copy()
    assert edge_band_epe(prediction, truth).mean == 0.0
    prediction[:, 0, :] += 7.0  # row 0 is outside the band (rows 3 and 4, grown by 2: rows 1..6)
    assert edge_band_epe(prediction, truth).mean == 0.0
    prediction[:, 3, :] += 4.0  # one of the band's six rows off by 4 px
    score = edge_band_epe(prediction, truth)
    assert score.pixels_used == 6 * 16 and score.mean == pytest.approx(4 / 6)
    valid = np.ones_like(truth, dtype=bool)
    valid[:, 3, :] = False
    assert edge_band_epe(prediction, truth, valid).mean == 0.0
    assert np.isnan(edge_band_epe(truth, np.full_like(truth, 2.0)).mean)  # no edge at all: NaN, 0 pixels


def test_edge_band_errors_name_the_problem():
    from bidastereo.metrics import edge_band, edge_band_epe

    with pytest.raises(ShapeError, match="disparity must be"):
        edge_band(torch.zeros(2, 2, 3, 4))
    with pytest.raises(InputError, match="jump > 0"):
        edge_band(torch.zeros(3, 4), jump=0)
    with pytest.raises(InputError, match="not finite|non-finite|NaN"):
        edge_band(torch.tensor([[1.0, float("nan")]]))
    with pytest.raises(ShapeError, match="prediction has shape"):
        edge_band_epe(np.zeros((1, 4, 4)), np.zeros((1, 4, 5)))
    with pytest.raises(ShapeError, match="valid has shape"):
        edge_band_epe(np.zeros((1, 4, 4)), np.zeros((1, 4, 4)), np.ones((1, 4, 5), bool))
