"""Disparity accuracy and temporal-consistency metrics of the BiDAStereo paper.

The paper (Sec. 4, "Temporal Consistency", and Tables 1-3) reports the end-point error
(EPE) of each frame's disparity and the temporal end-point error (TEPE) of the change of
disparity between consecutive frames, each as a mean and as the percentage of "bad"
pixels above 0.5, 1, 2 and 3 px. This module computes them for one sequence with the
semantics of the authors' evaluation code, so that a number computed here can be put
next to a number in the paper, and offers a ``strict`` variant with the usual
denominators. See ``docs/metrics.md`` for the definitions and the authors' quirk.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TypeAlias

import numpy as np
import torch

from .errors import InputError, ShapeError

ArrayLike: TypeAlias = torch.Tensor | np.ndarray

BAD_PIXEL_THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
"""Thresholds in pixels of the bad-pixel percentages (the paper's delta_{n px})."""

ERROR_KINDS: tuple[str, ...] = ("epe", "temp_epe")
"""The two per-pixel errors: per-frame end-point error and temporal end-point error."""

VALID_THRESHOLD = 0.5
"""A pixel is valid where its mask is greater than this (the authors' ``mask_thr``)."""


def metric_name(kind: str, threshold: float | None = None) -> str:
    """Key of one metric: ``"<kind>_mean"``, or ``"<kind>_bad_<threshold>px"`` for a threshold.

    >>> metric_name("temp_epe", 0.5)
    'temp_epe_bad_0.5px'
    """
    if kind not in ERROR_KINDS:
        raise InputError(f"unknown error kind {kind!r}; expected one of {ERROR_KINDS}")
    if threshold is None:
        return f"{kind}_mean"
    return f"{kind}_bad_{threshold:g}px"


METRIC_NAMES: tuple[str, ...] = tuple(
    metric_name(kind, threshold)
    for kind in ERROR_KINDS
    for threshold in (None, *BAD_PIXEL_THRESHOLDS)
)
"""Every key returned by :func:`sequence_metrics`, in order."""


def sequence_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    valid: ArrayLike | None = None,
    *,
    strict: bool = False,
) -> dict[str, float]:
    """EPE and temporal EPE of one predicted disparity sequence against its ground truth.

    ``pred`` and ``gt`` are ``[T, 1, H, W]`` or ``[T, H, W]`` tensors or arrays of real
    numbers (the two layouts may be mixed); ``valid`` has the same shape, is boolean or
    numeric (valid where ``> 0.5``), and ``None`` means every pixel is valid.

    The per-pixel errors are ``|pred - gt|`` over valid pixels and, for each pair of
    consecutive frames, ``|(pred[t] - pred[t+1]) - (gt[t] - gt[t+1])|`` over pixels
    valid in both frames. By default (``strict=False``) every mean and percentage is
    divided by the number of those errors that are non-zero, as in the authors' code;
    ``strict=True`` divides by the number of valid pixels (or valid pairs) instead.

    Returns a float for every key of :data:`METRIC_NAMES`; percentages are in percent.
    A metric with no valid pixel (the temporal ones when ``T == 1``) is NaN. In the
    default mode, valid pixels whose errors are all exactly zero give 0.
    Computation is in float64 on the CPU.

    Raises :class:`ShapeError` for a bad or mismatched shape and :class:`InputError`
    for NaN or infinite values in ``pred``, or in ``gt`` at valid pixels.
    """
    prediction = _as_frames(pred, "pred")
    truth = _as_frames(gt, "gt")
    if prediction.shape != truth.shape:
        raise ShapeError(
            f"pred has shape {tuple(pred.shape)} but gt has shape {tuple(gt.shape)}; "
            "they must describe the same frames"
        )
    if valid is None:
        mask = torch.ones(prediction.shape, dtype=torch.bool)
    else:
        mask = _as_mask(valid)
        if mask.shape != prediction.shape:
            raise ShapeError(
                f"valid has shape {tuple(valid.shape)} but pred has shape "
                f"{tuple(pred.shape)}; they must describe the same frames"
            )

    non_finite_predictions = int((~torch.isfinite(prediction)).sum())
    if non_finite_predictions:
        raise InputError(
            f"pred contains {non_finite_predictions} NaN or infinite values; "
            "a disparity prediction must be finite everywhere"
        )
    non_finite_truths = int((~torch.isfinite(truth) & mask).sum())
    if non_finite_truths:
        raise InputError(
            f"gt contains {non_finite_truths} NaN or infinite values at valid pixels; "
            "mark those pixels invalid in `valid`"
        )
    # Invalid ground truth is zeroed, as in the authors' code, so that NaN placeholders
    # there cannot reach the arithmetic below.
    truth = torch.where(mask, truth, torch.zeros_like(truth))

    frame_errors = (prediction - truth).abs()[mask]
    pair_mask = mask[:-1] & mask[1:]
    temporal_errors = (
        (prediction[:-1] - prediction[1:]) - (truth[:-1] - truth[1:])
    ).abs()[pair_mask]

    metrics: dict[str, float] = {}
    for kind, errors in zip(ERROR_KINDS, (frame_errors, temporal_errors)):
        metrics.update(_summarise(kind, errors, strict=strict))
    return metrics


def aggregate_metrics(
    per_sequence: Sequence[Mapping[str, float]],
    weights: Sequence[float] | None = None,
) -> dict[str, float]:
    """Mean of per-sequence metrics over sequences, optionally weighted.

    Weighting each sequence by its frame count reproduces the authors' dataset numbers
    (their ``evaluate.py`` sums ``value * frame_count`` and divides by the total frame
    count). For each key, sequences whose value is NaN (e.g. temporal metrics of a
    one-frame sequence) are left out and the remaining weights renormalised; a key that
    is NaN in every sequence, or whose remaining weights sum to zero, is NaN.
    """
    if len(per_sequence) == 0:
        raise InputError("aggregate_metrics needs at least one sequence's metrics")
    names = list(per_sequence[0].keys())
    for index, metrics in enumerate(per_sequence):
        if set(metrics.keys()) != set(names):
            raise InputError(
                f"sequence {index} has metrics {sorted(metrics.keys())} but sequence 0 "
                f"has {sorted(names)}; every sequence must have the same keys"
            )
    if weights is None:
        sequence_weights = [1.0] * len(per_sequence)
    else:
        sequence_weights = [float(weight) for weight in weights]
        if len(sequence_weights) != len(per_sequence):
            raise InputError(
                f"got {len(sequence_weights)} weights for {len(per_sequence)} sequences"
            )
        if not all(math.isfinite(weight) and weight >= 0 for weight in sequence_weights):
            raise InputError(f"weights must be finite and non-negative, got {sequence_weights}")

    aggregate: dict[str, float] = {}
    for name in names:
        pairs = [
            (float(metrics[name]), weight)
            for metrics, weight in zip(per_sequence, sequence_weights)
            if not math.isnan(metrics[name])
        ]
        total_weight = sum(weight for _, weight in pairs)
        if total_weight == 0:
            aggregate[name] = math.nan
        else:
            aggregate[name] = sum(value * weight for value, weight in pairs) / total_weight
    return aggregate


def _summarise(kind: str, errors: torch.Tensor, *, strict: bool) -> dict[str, float]:
    """Mean and bad-pixel percentages of a 1-D tensor of per-pixel errors."""
    names = [metric_name(kind, threshold) for threshold in (None, *BAD_PIXEL_THRESHOLDS)]
    if errors.numel() == 0:
        return dict.fromkeys(names, math.nan)
    # The authors divide by count_nonzero(error), clamped to 1e-5, so that exact zeros
    # (pixels predicted perfectly) do not count (README "golden_metrics.safetensors").
    denominator = errors.numel() if strict else int(torch.count_nonzero(errors))
    if denominator == 0:
        # Only reachable in the default mode: every error is exactly 0, and the
        # authors' clamped division then gives 0 for every metric.
        return dict.fromkeys(names, 0.0)
    values = [float(errors.sum()) / denominator] + [
        100.0 * int((errors > threshold).sum()) / denominator
        for threshold in BAD_PIXEL_THRESHOLDS
    ]
    return dict(zip(names, values))


def _as_frames(array: ArrayLike, name: str) -> torch.Tensor:
    """A disparity sequence as a float64 CPU tensor of shape ``[T, H, W]``."""
    frames = _to_tensor(array, name, allow_bool=False).to(torch.float64)
    if frames.dim() == 4 and frames.shape[1] == 1:
        frames = frames[:, 0]
    if frames.dim() != 3:
        raise ShapeError(
            f"{name} has shape {tuple(array.shape)}; expected [T, 1, H, W] or [T, H, W]"
        )
    if frames.numel() == 0:
        raise ShapeError(
            f"{name} has shape {tuple(array.shape)}; every dimension must be non-zero"
        )
    return frames


def _as_mask(valid: ArrayLike) -> torch.Tensor:
    """The validity mask as a boolean CPU tensor of shape ``[T, H, W]``."""
    mask = _to_tensor(valid, "valid", allow_bool=True)
    if mask.dtype != torch.bool:
        mask = mask.to(torch.float64) > VALID_THRESHOLD
    if mask.dim() == 4 and mask.shape[1] == 1:
        mask = mask[:, 0]
    return mask


def _to_tensor(array: ArrayLike, name: str, *, allow_bool: bool) -> torch.Tensor:
    """A detached CPU tensor holding ``array``, which must be real-valued."""
    if isinstance(array, np.ndarray):
        kinds = "fiub" if allow_bool else "fiu"
        if array.dtype.kind not in kinds:
            raise InputError(f"{name} has dtype {array.dtype}; expected real numbers")
        # astype copies, so the tensor never shares a read-only or non-native buffer.
        target = np.bool_ if array.dtype.kind == "b" else np.float64
        return torch.from_numpy(array.astype(target))
    if isinstance(array, torch.Tensor):
        if array.is_complex() or (array.dtype == torch.bool and not allow_bool):
            raise InputError(f"{name} has dtype {array.dtype}; expected real numbers")
        return array.detach().cpu()
    raise InputError(
        f"{name} must be a torch.Tensor or numpy.ndarray, got {type(array).__name__}"
    )
