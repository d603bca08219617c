"""A weight-free optical-flow backend: OpenCV's Dense Inverse Search (DIS, Kroeger et al. 2016).

RAFT is the flow the released checkpoints were trained with (spec section 1); DIS is a fast
classical alternative for when RAFT's weights or its run time are not wanted. It needs no
weights and runs on the CPU, whatever the frames' device.

Convention: OpenCV's ``calc(previous, next)`` returns ``f`` with ``previous(x) ~ next(x + f)``,
the same relation as spec section 1's ``RAFT(a, b)``, so ``backward[i] = calc(R[i], R[i+1])``
and ``forward[i] = calc(R[i+1], R[i])``. A flow computed at a working resolution of
``h x w`` pixels is rescaled to full-resolution pixels (``x * W / w``, ``y * H / h``) and then
brought to 1/4 resolution exactly as RAFT's is: ``0.25 * interp(f, (H // 4, W // 4))``,
bilinear with ``align_corners=True``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from ..errors import InputError, ShapeError
from ..ops import resize_flow
from ..typing import Images, QuarterFlows
from .base import FlowBackend

#: OpenCV's DIS presets, by name: each trades accuracy for speed.
PRESETS: dict[str, int] = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

#: Frames and working images have both sides of at least this: OpenCV's DIS refuses images with
#: both sides under 12 pixels and crashes the process on some thin ones (13x40, 16x2 with OpenCV 5.1).
MIN_WORKING_SIDE = 16

#: ITU-R BT.601 luma weights of (R, G, B), as OpenCV's ``COLOR_RGB2GRAY`` uses.
_LUMA_WEIGHTS = (0.299, 0.587, 0.114)


class DISFlow(FlowBackend):
    """Forward and backward flows of consecutive frames by OpenCV's DIS, on grey images.

    Args:
        preset: ``"ultrafast"``, ``"fast"`` or ``"medium"`` (OpenCV's presets).
        working_scale: the flow is computed on frames resized by this factor in ``(0, 1]``
            (area interpolation), then rescaled; smaller is faster and smoother. Working sides
            are never below ``MIN_WORKING_SIDE`` pixels (nor above the frame's).
        finest_scale: finest pyramid level DIS refines to (0 is the working resolution);
            ``None`` keeps the preset's (1 for "medium", 2 for the others).
        variational_refinement_iterations: iterations of the variational refinement after
            each pyramid level (0 turns it off); ``None`` keeps the preset's (5, or 0 for
            "ultrafast").

    Nothing is cached: the model's streaming engine already computes each pair once.
    """

    name = "dis"

    def __init__(
        self,
        preset: str = "medium",
        *,
        working_scale: float = 1.0,
        finest_scale: int | None = None,
        variational_refinement_iterations: int | None = None,
    ) -> None:
        if preset not in PRESETS:
            raise InputError(
                f"unknown DIS preset {preset!r}; choose one of " + ", ".join(repr(name) for name in PRESETS)
            )
        if not 0.0 < working_scale <= 1.0:
            raise InputError(f"working_scale must be in (0, 1], got {working_scale}")
        if finest_scale is not None and finest_scale < 0:
            raise InputError(f"finest_scale must be 0 or more, got {finest_scale}")
        if variational_refinement_iterations is not None and variational_refinement_iterations < 0:
            raise InputError(
                f"variational_refinement_iterations must be 0 or more, got {variational_refinement_iterations}"
            )
        self.preset = preset
        self.working_scale = working_scale
        self._finest_scale = finest_scale
        self._variational_refinement_iterations = variational_refinement_iterations

    def _estimator(self) -> cv2.DISOpticalFlow:
        """A new OpenCV estimator for each flow: a reused one carries state from call to call (OpenCV
        5.1 can return another flow for the same images the second time), so a pair's flow would
        depend on what was computed before it."""
        estimator = cv2.DISOpticalFlow_create(PRESETS[self.preset])
        if self._finest_scale is not None:
            estimator.setFinestScale(self._finest_scale)
        if self._variational_refinement_iterations is not None:
            estimator.setVariationalRefinementIterations(self._variational_refinement_iterations)
        return estimator

    def compute(
        self, frames: Images, pairs: Sequence[int], *, frame_ids: Sequence[int] | None = None
    ) -> tuple[QuarterFlows, QuarterFlows]:
        """Return ``(forward, backward)`` flows of the pairs ``(i, i + 1)`` for ``i`` in ``pairs``."""
        _, height, width = _check_inputs(frames, pairs, frame_ids)
        results = self._compute_pairs(frames, pairs)
        empty = torch.empty(0, 2, height // 4, width // 4, dtype=torch.float32)
        forward = torch.stack([flows[0] for flows in results]) if results else empty
        backward = torch.stack([flows[1] for flows in results]) if results else empty
        if frames.device.type == "cpu":
            return forward, backward
        # One copy up for both directions; to a GPU from pinned memory, which does not wait for it.
        both = torch.stack((forward, backward))
        if frames.device.type == "cuda":
            return tuple(both.pin_memory().to(frames.device, non_blocking=True).unbind())
        return tuple(both.to(frames.device).unbind())

    def _compute_pairs(self, frames: Tensor, pairs: Sequence[int]) -> list[tuple[Tensor, Tensor]]:
        """Run DIS both ways on each pair; return CPU ``([2, H/4, W/4], [2, H/4, W/4])`` per pair."""
        if not pairs:
            return []
        height, width = frames.shape[-2:]
        working_height = _working_side(height, self.working_scale)
        working_width = _working_side(width, self.working_scale)
        needed = sorted(set(pairs) | {i + 1 for i in pairs})
        grey_images = dict(zip(needed, _to_grey(frames[needed], working_height, working_width)))

        flows = []
        for i in pairs:
            flows.append(self._estimator().calc(grey_images[i + 1], grey_images[i], None))  # forward
            flows.append(self._estimator().calc(grey_images[i], grey_images[i + 1], None))  # backward
        working_flows = torch.from_numpy(np.stack(flows)).permute(0, 3, 1, 2)
        # Working pixels -> full-resolution pixels -> 1/4-resolution pixels (spec section 1).
        units = torch.tensor([width / working_width, height / working_height], dtype=torch.float32)
        quarter_flows = resize_flow(working_flows * units.view(1, 2, 1, 1), (height // 4, width // 4), 0.25)
        return [(quarter_flows[2 * k], quarter_flows[2 * k + 1]) for k in range(len(pairs))]


def _check_inputs(frames: Tensor, pairs: Sequence[int], frame_ids: Sequence[int] | None) -> tuple[int, int, int]:
    """Check the arguments of ``compute``; return ``(T, H, W)``."""
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ShapeError(f"DIS flow expects frames of shape [T, 3, H, W], got {tuple(frames.shape)}")
    num_frames, _, height, width = frames.shape
    if min(height, width) < MIN_WORKING_SIDE:
        raise ShapeError(
            f"DIS flow needs frames of at least {MIN_WORKING_SIDE}x{MIN_WORKING_SIDE} pixels, got {height}x{width} "
            "(the model pads frames to at least 32)"
        )
    bad_pairs = [i for i in pairs if not 0 <= i < num_frames - 1]
    if bad_pairs:
        raise InputError(
            f"pair indices must be in [0, {num_frames - 1}) for {num_frames} frames, got {bad_pairs}"
        )
    if frame_ids is not None and len(frame_ids) != num_frames:
        raise InputError(f"frame_ids has {len(frame_ids)} entries for {num_frames} frames")
    return num_frames, height, width


def _working_side(side: int, scale: float) -> int:
    """The side length DIS works at: ``side * scale``, at least ``MIN_WORKING_SIDE``, at most ``side``."""
    return min(side, max(MIN_WORKING_SIDE, round(side * scale)))


def _to_grey(frames: Tensor, height: int, width: int) -> list[np.ndarray]:
    """RGB float ``[N, 3, H, W]`` in ``[0, 255]`` -> ``N`` grey uint8 images of ``height x width``."""
    weights = torch.tensor(_LUMA_WEIGHTS, dtype=torch.float32, device=frames.device)
    grey = torch.tensordot(weights, frames.float(), dims=([0], [1]))
    grey = grey.round_().clamp_(0, 255).to(torch.uint8).cpu().numpy()
    if grey.shape[1:] == (height, width):
        return list(grey)
    return [cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA) for image in grey]
