"""Disparity accuracy and temporal-consistency metrics of the BiDAStereo paper.

The paper (Sec. 4, "Temporal Consistency", and Tables 1-3) reports the end-point error
(EPE) of each frame's disparity and the temporal end-point error (TEPE) of the change of
disparity between consecutive frames, each as a mean and as the percentage of "bad"
pixels above 0.5, 1, 2 and 3 px. This module computes them for one sequence with the
semantics of the authors' evaluation code, so that a number computed here can be put
next to a number in the paper, and offers a ``strict`` variant with the usual
denominators. See ``docs/metrics.md`` for the definitions and the authors' quirk.

For real footage without ground truth it also offers two scores that need only the frames
(see :func:`flow_consistency` and :func:`photometric_error`): the change of disparity along
the left view's optical flow, and the left-right photometric error of the disparity.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeAlias

import cv2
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


# --------------------------------------------------------------------------------- without ground truth
DEFAULT_MAX_FB_ERROR = 1.0
"""Absolute part, in pixels, of the forward-backward threshold of :func:`flow_consistency`."""

DEFAULT_RELATIVE_FB_ERROR = 0.05
"""Part of the forward-backward threshold proportional to the two flows' lengths."""

DIS_MIN_SIDE = 16
"""Frames need both sides of at least this many pixels: OpenCV's DIS refuses or crashes on smaller ones
(13x40 and 16x2 crash the process with OpenCV 5.1)."""

_LUMA_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601, as OpenCV's COLOR_RGB2GRAY


@dataclass(frozen=True)
class PixelScore:
    """A mean over the pixels where a score without ground truth is defined, and their count.

    ``mean`` is NaN when no pixel could be used; ``pixels_used`` of ``pixels_total`` pixels
    (or pixel pairs) were. Scores of parts of a video combine exactly with :meth:`pooled`.
    """

    mean: float
    pixels_used: int
    pixels_total: int

    @property
    def used_fraction(self) -> float:
        """``pixels_used / pixels_total`` (NaN for no pixel at all)."""
        return self.pixels_used / self.pixels_total if self.pixels_total else math.nan

    @classmethod
    def pooled(cls, scores: Sequence[PixelScore]) -> PixelScore:
        """The mean over every pixel used by any of ``scores``, e.g. the frame pairs of a video."""
        used = sum(score.pixels_used for score in scores)
        total = sum(score.pixels_total for score in scores)
        error_sum = sum(score.mean * score.pixels_used for score in scores if score.pixels_used)
        return cls(error_sum / used if used else math.nan, used, total)


def flow_consistency(
    disparity: ArrayLike,
    flow_to_next: ArrayLike,
    flow_to_previous: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    max_fb_error: float = DEFAULT_MAX_FB_ERROR,
    relative_fb_error: float = DEFAULT_RELATIVE_FB_ERROR,
) -> PixelScore:
    """Mean change of disparity along the optical flow: a temporal-consistency score without ground truth.

    The score is the mean of ``|d[t+1](x + f_t(x)) - d[t](x)|`` in pixels over every pair of
    consecutive frames and every pixel ``x`` whose flow is trustworthy: ``x + f_t(x)`` lies
    inside the frame and the flows agree, ``|f_t(x) + b_t(x + f_t(x))| < max_fb_error +
    relative_fb_error * (|f_t(x)| + |b_t(x + f_t(x))|)`` (forward-backward check). ``d[t+1]``
    and ``b_t`` are sampled bilinearly.

    ``disparity`` is ``[T, H, W]`` (or ``[T, 1, H, W]``), ``T >= 2``, the LEFT view's. The flows
    are ``[T - 1, 2, H, W]``, full resolution, in pixels, channels ``(x, y)``, of the left view:
    ``flow_to_next[t]`` maps frame ``t`` onto ``t + 1`` (``frame[t](x) ~ frame[t+1](x + f)``)
    and ``flow_to_previous[t]`` maps ``t + 1`` back onto ``t``. (The flow backends of
    :mod:`bidastereo.flow` name these the other way round and work at 1/4 resolution.) The
    flow must be the left view's because the disparity at left pixel ``x`` belongs to the scene
    point that the left view's flow carries to ``x + f(x)``; the right view's flow at ``x``
    follows the point seen there in the right image, shown at ``x + d`` in the left one, and so
    would compare disparities of different points.
    :func:`dis_flows` computes suitable flows, :func:`flow_consistency_from_frames` does both.

    A scene moving in depth changes its disparity legitimately, so the score is for comparing
    methods on the same footage, not an error. ``mask`` (``[T, H, W]``, boolean or numeric
    ``> 0.5``) restricts the score to pixels where the disparity is defined in both frames
    (``mask[t]`` at ``x`` and ``mask[t+1]`` at the nearest pixel to ``x + f``), e.g. where a
    semi-dense method gives a value. Computed in float64 on the CPU.
    Raises :class:`ShapeError` for mismatched shapes, :class:`InputError` for ``T < 2``,
    non-finite values or bad thresholds.
    """
    maps = _as_frames(disparity, "disparity")
    _check_finite(maps, "disparity")
    if maps.shape[0] < 2:
        raise InputError(f"disparity has {maps.shape[0]} frame; the consistency score needs at least 2 frames")
    expected = (maps.shape[0] - 1, 2, *maps.shape[1:])
    forward = _as_flows(flow_to_next, "flow_to_next", expected, tuple(disparity.shape))
    backward = _as_flows(flow_to_previous, "flow_to_previous", expected, tuple(disparity.shape))
    thresholds = (max_fb_error, relative_fb_error)
    if not all(math.isfinite(value) and value >= 0 for value in thresholds):
        raise InputError(
            f"max_fb_error and relative_fb_error must be finite and >= 0, got {max_fb_error} and {relative_fb_error}"
        )
    masks = _consistency_mask(mask, maps.shape, tuple(disparity.shape))
    return PixelScore.pooled(
        [
            _pair_consistency(
                maps[t], maps[t + 1], forward[t], backward[t], max_fb_error, relative_fb_error,
                None if masks is None else masks[t : t + 2],
            )
            for t in range(maps.shape[0] - 1)
        ]
    )


def _consistency_mask(mask: ArrayLike | None, shape: torch.Size, given: tuple[int, ...]) -> torch.Tensor | None:
    if mask is None:
        return None
    masks = _as_mask(mask)
    if masks.shape != shape:
        raise ShapeError(f"mask has shape {tuple(mask.shape)} but disparity has shape {given}")
    return masks


def dis_flows(frames: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution optical flows of consecutive frames by OpenCV's DIS (preset "medium").

    ``frames`` are one view's ``[T, H, W, 3]`` RGB (uint8, or floats in ``[0, 255]``) or
    ``[T, H, W]`` grey images, converted to grey uint8 (BT.601 luma) for DIS. Returns
    ``(flow_to_next, flow_to_previous)``, float32 CPU tensors ``[T - 1, 2, H, W]`` in pixels,
    channels ``(x, y)``, in the convention of :func:`flow_consistency`: OpenCV's
    ``calc(prev, next)`` gives ``f`` with ``prev(x) ~ next(x + f)``, so ``flow_to_next[t] =
    calc(frame[t], frame[t+1])`` and ``flow_to_previous[t] = calc(frame[t+1], frame[t])``.
    """
    grey = _grey_frames(frames, "frames")
    flow_to_next, flow_to_previous = zip(*_dis_pairs(grey, frames.shape[0]))
    return torch.stack(flow_to_next), torch.stack(flow_to_previous)


def flow_consistency_from_frames(
    frames: ArrayLike,
    disparity: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    max_fb_error: float = DEFAULT_MAX_FB_ERROR,
    relative_fb_error: float = DEFAULT_RELATIVE_FB_ERROR,
) -> PixelScore:
    """:func:`flow_consistency` of ``disparity`` with the DIS flows of ``frames`` (:func:`dis_flows`): one call.

    ``frames`` are the left view's ``[T, H, W, 3]`` RGB or ``[T, H, W]`` grey frames, the
    frames the disparity belongs to; ``disparity`` is ``[T, H, W]``. Flows are computed one
    pair at a time, so only one pair's flows are ever in memory.
    """
    maps = _as_frames(disparity, "disparity")
    _check_finite(maps, "disparity")
    if maps.shape[0] < 2:
        raise InputError(f"disparity has {maps.shape[0]} frame; the consistency score needs at least 2 frames")
    other = f"disparity has shape {tuple(disparity.shape)}"
    grey = _grey_frames(frames, "frames", expected=tuple(maps.shape), other=other)
    thresholds = {"max_fb_error": max_fb_error, "relative_fb_error": relative_fb_error}
    masks = _consistency_mask(mask, maps.shape, tuple(disparity.shape))
    return PixelScore.pooled(
        [
            flow_consistency(
                maps[t : t + 2], flow_to_next[None], flow_to_previous[None],
                mask=None if masks is None else masks[t : t + 2], **thresholds,
            )
            for t, (flow_to_next, flow_to_previous) in enumerate(_dis_pairs(grey, maps.shape[0]))
        ]
    )


def photometric_error(
    left: ArrayLike, right: ArrayLike, disparity: ArrayLike, mask: ArrayLike | None = None
) -> PixelScore:
    """Mean absolute difference, in grey levels, of the left view and the right view warped by ``disparity``.

    A correct left disparity ``d`` maps each left pixel ``(x, y)`` onto the right view at
    ``(x - d(x, y), y)``, so ``right(x - d, y)`` (bilinear) should look like ``left(x, y)``.
    The score is ``|right(x - d, y) - left(x, y)|`` averaged over the three RGB channels and
    over the pixels whose sample lies inside the right image (``0 <= x - d <= W - 1``) and, if
    given, where ``mask`` is true (boolean, or numeric ``> 0.5``). It ignores occlusions and
    non-Lambertian surfaces, so like :func:`flow_consistency` it compares methods on the same
    footage rather than measuring an error.

    ``left`` and ``right`` are ``[T, H, W, 3]`` RGB, uint8 or floats in ``[0, 255]``;
    ``disparity`` and ``mask`` are ``[T, H, W]`` (or ``[T, 1, H, W]``). Computed frame by frame
    in float64 on the CPU. Raises :class:`ShapeError` for mismatched shapes and
    :class:`InputError` for non-finite values.
    """
    maps = _as_frames(disparity, "disparity")
    _check_finite(maps, "disparity")
    for images, name in ((left, "left"), (right, "right")):
        _check_images(images, name, tuple(maps.shape), f"disparity has shape {tuple(disparity.shape)}")
    masks = None
    if mask is not None:
        masks = _as_mask(mask)
        if masks.shape != maps.shape:
            raise ShapeError(
                f"mask has shape {tuple(mask.shape)} but disparity has shape {tuple(disparity.shape)}"
            )
    width = maps.shape[2]
    grid = _pixel_grid(*maps.shape[1:])
    scores = []
    for t in range(maps.shape[0]):
        left_image = _image(left, t, "left")
        right_image = _image(right, t, "right")
        source = torch.stack((grid[0] - maps[t], grid[1]))
        used = (source[0] >= 0) & (source[0] <= width - 1)
        if masks is not None:
            used &= masks[t]
        difference = (_bilinear(right_image, source) - left_image).abs().mean(dim=0)[used]
        scores.append(PixelScore(float(difference.mean()) if used.any() else math.nan, int(used.sum()), used.numel()))
    return PixelScore.pooled(scores)


def edge_band(disparity: ArrayLike, *, jump: float = 1.0, radius: int = 2) -> torch.Tensor:
    """Pixels within ``radius`` px (Chebyshev) of a disparity discontinuity: boolean, like ``disparity``.

    A discontinuity lies between two 4-neighbours whose disparities differ by more than
    ``jump`` px; both get marked, then the marks grow by ``radius``. Depth edges are where a
    blurred disparity errs and where its flicker comes from, so the error inside this band
    (see :func:`edge_band_epe`) tells how sharp a method's edges are. ``disparity`` is
    ``[T, H, W]`` or ``[H, W]`` (finite); the result is a CPU tensor of its shape.
    """
    maps = _to_tensor(disparity, "disparity", allow_bool=False).double()
    if maps.dim() not in (2, 3):
        raise ShapeError(f"disparity must be [H, W] or [T, H, W], got shape {tuple(maps.shape)}")
    _check_finite(maps, "disparity")
    if jump <= 0 or radius < 0:
        raise InputError(f"edge_band needs jump > 0 and radius >= 0, got jump={jump}, radius={radius}")
    frames = maps.reshape(-1, 1, *maps.shape[-2:])
    marks = torch.zeros_like(frames, dtype=torch.bool)
    across = (frames[..., :, 1:] - frames[..., :, :-1]).abs() > jump
    down = (frames[..., 1:, :] - frames[..., :-1, :]).abs() > jump
    marks[..., :, 1:] |= across
    marks[..., :, :-1] |= across
    marks[..., 1:, :] |= down
    marks[..., :-1, :] |= down
    if radius:
        marks = torch.nn.functional.max_pool2d(marks.float(), 2 * radius + 1, stride=1, padding=radius) > 0
    return marks.reshape(maps.shape)


def edge_band_epe(
    prediction: ArrayLike, ground_truth: ArrayLike, valid: ArrayLike | None = None, *, jump: float = 1.0, radius: int = 2
) -> PixelScore:
    """End-point error inside :func:`edge_band` of the ground truth (and ``valid``, if given).

    ``prediction``, ``ground_truth`` and ``valid`` are ``[T, H, W]`` (or ``[H, W]``); the score
    pools every pixel of the band over all frames.
    """
    predicted = _to_tensor(prediction, "prediction", allow_bool=False).double()
    truth = _to_tensor(ground_truth, "ground_truth", allow_bool=False).double()
    if predicted.shape != truth.shape:
        raise ShapeError(f"prediction has shape {tuple(predicted.shape)} but ground_truth has {tuple(truth.shape)}")
    _check_finite(predicted, "prediction")
    band = edge_band(truth, jump=jump, radius=radius)
    if valid is not None:
        mask = _as_mask(valid)
        if mask.shape != band.shape:
            raise ShapeError(f"valid has shape {tuple(valid.shape)} but ground_truth has {tuple(truth.shape)}")
        band &= mask
    errors = (predicted - truth).abs()[band]
    return PixelScore(float(errors.mean()) if errors.numel() else math.nan, int(errors.numel()), band.numel())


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


def _check_finite(values: torch.Tensor, name: str) -> None:
    """Raise :class:`InputError` if ``values`` holds NaN or infinite numbers."""
    count = int((~torch.isfinite(values)).sum())
    if count:
        raise InputError(f"{name} contains {count} NaN or infinite values; it must be finite everywhere")


def _as_flows(flows: ArrayLike, name: str, expected: tuple[int, ...], disparity_shape: tuple[int, ...]) -> torch.Tensor:
    """Finite float64 flows ``[T - 1, 2, H, W]`` matching the disparity maps."""
    tensor = _to_tensor(flows, name, allow_bool=False).to(torch.float64)
    if tuple(tensor.shape) != expected:
        raise ShapeError(
            f"{name} has shape {tuple(flows.shape)} but disparity of shape {disparity_shape} needs "
            f"{list(expected)} ([T - 1, 2, H, W]: full-resolution flows in pixels, channels (x, y))"
        )
    _check_finite(tensor, name)
    return tensor


def _pair_consistency(
    disparity: torch.Tensor,
    next_disparity: torch.Tensor,
    forward: torch.Tensor,
    backward: torch.Tensor,
    max_fb_error: float,
    relative_fb_error: float,
    masks: torch.Tensor | None = None,
) -> PixelScore:
    """:func:`flow_consistency` of one pair: ``[H, W]`` maps, ``[2, H, W]`` flows, ``[2, H, W]`` masks."""
    height, width = disparity.shape
    target = _pixel_grid(height, width) + forward
    inside = (target[0] >= 0) & (target[0] <= width - 1) & (target[1] >= 0) & (target[1] <= height - 1)
    backward_there = _bilinear(backward, target)
    fb_error = (forward + backward_there).norm(dim=0)
    limit = max_fb_error + relative_fb_error * (forward.norm(dim=0) + backward_there.norm(dim=0))
    used = inside & (fb_error < limit)
    if masks is not None:
        nearest_x = target[0].round().clamp(0, width - 1).long()
        nearest_y = target[1].round().clamp(0, height - 1).long()
        used &= masks[0] & masks[1][nearest_y, nearest_x]
    change = (_bilinear(next_disparity[None], target)[0] - disparity).abs()[used]
    return PixelScore(float(change.mean()) if used.any() else math.nan, int(used.sum()), used.numel())


def _pixel_grid(height: int, width: int) -> torch.Tensor:
    """Float64 pixel coordinates ``[2, H, W]``: channel 0 is x (column), channel 1 is y (row)."""
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    return torch.stack((xs, ys))


def _bilinear(image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Sample ``image [C, H, W]`` at pixel coordinates ``coords [2, H', W']`` (x, y) -> ``[C, H', W']``.

    Coordinates are clamped to the image (callers exclude samples outside it). Written as
    ``a + w * (b - a)`` so that a constant image or an integer position gives exact values.
    """
    height, width = image.shape[-2:]
    x = coords[0].clamp(0, width - 1)
    y = coords[1].clamp(0, height - 1)
    x0, y0 = x.floor(), y.floor()
    wx, wy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=width - 1), (y0 + 1).clamp(max=height - 1)
    top = image[:, y0, x0] + wx * (image[:, y0, x1] - image[:, y0, x0])
    bottom = image[:, y1, x0] + wx * (image[:, y1, x1] - image[:, y1, x0])
    return top + wy * (bottom - top)


def _dis_pairs(grey: Callable[[int], np.ndarray], count: int) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """``(flow_to_next, flow_to_previous)``, float32 ``[2, H, W]``, of each consecutive pair of grey frames.

    A new estimator for each flow: a reused one carries state from call to call, so a pair's flow
    would depend on the pairs before it (and scores of chunks would not pool exactly).
    """

    def calc(first: np.ndarray, second: np.ndarray) -> np.ndarray:
        return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(first, second, None)

    previous = grey(0)
    for index in range(1, count):
        current = grey(index)
        flows = (calc(previous, current), calc(current, previous))
        yield tuple(torch.from_numpy(flow).permute(2, 0, 1).contiguous() for flow in flows)
        previous = current


def _check_images(images: ArrayLike, name: str, expected: tuple[int, int, int], other: str) -> None:
    """``images`` must be real ``[T, H, W, 3]`` frames of the ``expected`` ``(T, H, W)``."""
    if not isinstance(images, (np.ndarray, torch.Tensor)):
        raise InputError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(images).__name__}")
    shape = tuple(images.shape)
    if len(shape) != 4 or shape[3] != 3:
        hint = " (a [T, 3, H, W] tensor needs .permute(0, 2, 3, 1))" if len(shape) == 4 and shape[1] == 3 else ""
        raise ShapeError(f"{name} has shape {shape}; expected RGB frames [T, H, W, 3]{hint}")
    if shape[:3] != expected:
        raise ShapeError(f"{name} has shape {shape} but {other}; they must describe the same frames")


def _image(images: ArrayLike, index: int, name: str) -> torch.Tensor:
    """Frame ``index`` of ``[T, H, W, 3]`` frames as a finite float64 ``[3, H, W]`` tensor."""
    image = _to_tensor(images[index], name, allow_bool=False).to(torch.float64).permute(2, 0, 1)
    _check_finite(image, f"{name} frame {index}")
    return image


def _grey_frames(
    frames: ArrayLike, name: str, *, expected: tuple[int, ...] | None = None, other: str = ""
) -> Callable[[int], np.ndarray]:
    """Check one view's ``[T, H, W, 3]`` RGB or ``[T, H, W]`` grey frames; return ``t -> grey uint8 [H, W]``."""
    if not isinstance(frames, (np.ndarray, torch.Tensor)):
        raise InputError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(frames).__name__}")
    shape = tuple(frames.shape)
    if not (len(shape) == 3 or (len(shape) == 4 and shape[3] == 3)):
        raise ShapeError(f"{name} has shape {shape}; expected RGB [T, H, W, 3] or grey [T, H, W] frames")
    if expected is not None and shape[:3] != expected:
        raise ShapeError(f"{name} has shape {shape} but {other}; they must describe the same frames")
    if shape[0] < 2:
        raise InputError(f"{name} has {shape[0]} frame; optical flow needs at least 2 frames")
    if min(shape[1:3]) < DIS_MIN_SIDE:
        raise ShapeError(f"{name} are {shape[1]}x{shape[2]} (HxW); DIS needs both sides of {DIS_MIN_SIDE} px or more")

    def grey(index: int) -> np.ndarray:
        image = _to_tensor(frames[index], name, allow_bool=False).to(torch.float64)
        _check_finite(image, f"{name} frame {index}")
        if image.dim() == 3:
            image = image @ torch.tensor(_LUMA_WEIGHTS, dtype=torch.float64)
        return np.ascontiguousarray(image.round().clamp(0, 255).numpy().astype(np.uint8))

    return grey
