"""BiDAStereo's stereo network: feature encoding and the coarse-to-fine cascade (spec 2-6).

The right-view optical flow is an input here (computed by a flow backend), so that flows and
per-frame features can be cached and shared between overlapping windows of a video.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from ..config import BiDAStereoConfig
from ..errors import InputError
from ..ops import convex_upsample, resize, resize_flow, warp
from ..typing import Features
from .alignment import TripleFrameCorrelation, align_neighbours
from .encoder import ResidualEncoder
from .refinement import EdgeRefinement
from .update import MotionPropagationUpdate


@dataclass(frozen=True)
class RefinementState:
    """Where the finest scale's iterations left each frame (``[bT, ...]`` at that scale).

    What a warm start continues from (:meth:`BiDAStereoNet.continue_refinement`), and what
    :meth:`BiDAStereoNet.upsample` turns into the output: ``flow`` is the signed flow
    ``[bT, 2, h, w]`` before the convex upsampling (disparity = -x), ``hidden`` the GRU state,
    ``motion_state`` the motion state ``M``.
    """

    flow: Tensor
    hidden: Tensor
    motion_state: Tensor

    def __getitem__(self, frames: slice | list[int]) -> RefinementState:
        """The state of some frames (a slice or a list of positions along ``bT``)."""
        return RefinementState(self.flow[frames], self.hidden[frames], self.motion_state[frames])

    @staticmethod
    def cat(states: list[RefinementState]) -> RefinementState:
        """Frames' states joined along ``bT``, in order."""
        return RefinementState(*(torch.cat([getattr(s, name) for s in states]) for name in ("flow", "hidden", "motion_state")))


@dataclass(frozen=True)
class CascadeOutput:
    """What one window's refinement produces (sequence tensors are ``[b * T, ...]``)."""

    x_flow: Tensor  # [bT, 1, H, W] signed x flow of the last iteration, refined if configured (disparity = -x)
    predictions: tuple[Tensor, ...]  # every iteration's [bT, 1, H, W] (then the refined one), only if asked for
    coarsest_motion_state: Tensor  # [bT, state, h, w] motion state at the end of the coarsest stage (1/16 or 1/32)
    finest: RefinementState | None = None  # where the finest scale's iterations ended, before upsampling

    @property
    def disparity_flow(self) -> Tensor:
        """Deprecated (0.3, removed in 0.4): :attr:`x_flow`, the authors' name."""
        _renamed("disparity_flow", "x_flow")
        return self.x_flow

    @property
    def motion_state_1_16(self) -> Tensor:
        """Deprecated (0.3, removed in 0.4): :attr:`coarsest_motion_state` (the coarsest scale may be 1/32)."""
        _renamed("motion_state_1_16", "coarsest_motion_state")
        return self.coarsest_motion_state


def _renamed(old: str, new: str) -> None:
    warnings.warn(
        f"CascadeOutput.{old} is now CascadeOutput.{new} (since bidastereo 0.3); {old} will stop working in 0.4",
        DeprecationWarning,
        stacklevel=3,
    )


@dataclass(frozen=True)
class Scale:
    """The tensors one scale of the cascade works with."""

    correlation: TripleFrameCorrelation
    hidden: Tensor
    context: Tensor
    flow_forward: Tensor
    flow_backward: Tensor


class BiDAStereoNet(nn.Module):
    """Feature encoder (``fnet``) plus the shared update module (``update_block``)."""

    def __init__(self, config: BiDAStereoConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or BiDAStereoConfig()
        stereo = config.stereo
        self.fnet = ResidualEncoder(stereo.encoder, "instance", last_stride=1, shortcut_always=True)
        self.update_block = MotionPropagationUpdate(stereo)
        self.refinement = EdgeRefinement(stereo.refinement) if stereo.refinement is not None else None

    def encode(
        self, images: Float[Tensor, "batch 3 height width"]
    ) -> Float[Tensor, "batch channels height//4 width//4"]:
        """RGB frames in ``[0, 255]`` ``[N, 3, H, W]`` -> features ``[N, 256, H/4, W/4]``, frame by frame."""
        return self.fnet(2 * (images / 255.0) - 1.0)

    def initial_motion_state(self, num_frames: int, height: int, width: int) -> Tensor:
        return self.update_block.encoder.initial_state(num_frames, height, width)

    def refine(
        self,
        left_features: Features,
        right_features: Features,
        flow_forward: Float[Tensor, "batch_pairs 2 height width"],
        flow_backward: Float[Tensor, "batch_pairs 2 height width"],
        frames: int,
        iters: int,
        *,
        initial_motion_state: Float[Tensor, "batch_frames state height//4 width//4"] | None = None,
        all_predictions: bool = False,
        images: tuple[Float[Tensor, "batch_frames 3 full_height full_width"], Float[Tensor, "batch_frames 3 full_height full_width"]] | None = None,
    ) -> CascadeOutput:
        """The cascade over ``config.stereo.scales``: ``iters`` iterations at the finest scale,
        ``iters // 2`` at each coarser one (released: 1/16 -> 1/8 -> 1/4).

        Features are ``[b * T, C, h4, w4]``, flows ``[b * (T - 1), 2, h4, w4]`` (1/4-res pixels).
        ``initial_motion_state`` (``[bT, state, h, w]`` at the coarsest scale) replaces the
        learned initial state there, for a caller that carries state between windows.
        ``images`` (the padded left and right frames ``[bT, 3, H, W]`` in ``[0, 255]``) feed the
        edge refinement; a network configured with one needs them.
        """
        if self.refinement is not None and images is None:
            raise InputError("this network has an edge refinement (config.stereo.refinement): refine() needs images=(left, right)")
        scales = self.build_scales(left_features, right_features, flow_forward, flow_backward, frames)
        full_size = (4 * left_features.shape[-2], 4 * left_features.shape[-1])
        predictions: list[Tensor] | None = [] if all_predictions else None
        disparity = torch.zeros_like(scales[0].hidden[:, :2], dtype=torch.float32)  # an accumulator: float32 always
        # Each scale's convex upsampling multiplies its resolution by upsample_rate (the finest
        # scale's reciprocal): released, 1/16 -> 1/4, 1/8 -> 1/2, 1/4 -> full.
        state = initial_motion_state
        state_coarsest = None
        for index, scale in enumerate(scales):
            count = iters if index == len(scales) - 1 else iters // 2
            if index:
                size = scale.hidden.shape[-2:]
                disparity = resize_flow(upsampled, size, size[0] / upsampled.shape[-2])
                state = resize(state, size)
            finest, upsampled = self._run_scale(
                scale, count, disparity, scale.hidden, state, frames, predictions, full_size, upsample=True
            )
            state = finest.motion_state
            if index == 0:
                state_coarsest = state  # what a carrying caller starts the next window from
        final = upsampled[:, :1]
        if self.refinement is not None:
            final = -self.refinement(-final, *images)
            if predictions is not None:
                predictions.append(final)
        return CascadeOutput(final, tuple(predictions or ()), state_coarsest, finest)

    def continue_refinement(
        self,
        left_features: Features,
        right_features: Features,
        flow_forward: Float[Tensor, "batch_pairs 2 height width"],
        flow_backward: Float[Tensor, "batch_pairs 2 height width"],
        frames: int,
        iters: int,
        start: RefinementState,
    ) -> RefinementState:
        """``iters`` more iterations at the finest scale from ``start`` (a warm start; docs/streaming.md).

        The window's features and flows are :meth:`refine`'s; the coarser scales are not run.
        The correlation windows alternate from ``1x9`` as in every stage, so two calls of an even
        ``iters`` each compute what one call of their sum does (tested).
        """
        scale = self.build_scales(left_features, right_features, flow_forward, flow_backward, frames, finest_only=True)[0]
        finest, _ = self._run_scale(
            scale, iters, start.flow, start.hidden, start.motion_state, frames, None, (0, 0), upsample=False
        )
        return finest

    def start_next_frame(
        self,
        previous: RefinementState,
        left_features: Features,
        flow_forward: Float[Tensor, "1 2 height width"],
    ) -> RefinementState:
        """A frame's warm start from its predecessor's state: that disparity and motion state
        brought onto it along the flow (``flow_forward``: predecessor to frame, at 1/4, as the
        alignment uses it), and the fresh GRU state of its own features, as each stage starts."""
        pool = self.config.stereo.scales[-1] // 4
        hidden = _pool(torch.tanh(left_features[:, : self.config.stereo.hidden_dim]), pool)
        size = hidden.shape[-2:]
        flow = flow_forward if pool == 1 else resize_flow(flow_forward, size, 1 / pool)
        disparity = warp(previous.flow, flow.to(previous.flow.dtype))
        return RefinementState(disparity, hidden, warp(previous.motion_state, flow.to(previous.motion_state.dtype)))

    def upsample(
        self,
        state: RefinementState,
        images: tuple[Float[Tensor, "batch_frames 3 full_height full_width"], Float[Tensor, "batch_frames 3 full_height full_width"]] | None = None,
    ) -> Float[Tensor, "batch_frames 1 full_height full_width"]:
        """The output of a finest-scale state: convex upsampling, then the edge refinement if configured
        (``images`` as :meth:`refine` takes them). Of :meth:`refine`'s ``finest`` it is its ``x_flow``."""
        if self.refinement is not None and images is None:
            raise InputError("this network has an edge refinement (config.stereo.refinement): upsample() needs images=(left, right)")
        mask = self.update_block.upsampling_mask(state.hidden)
        final = convex_upsample(state.flow, mask, self.config.stereo.upsample_rate)[:, :1]
        return final if self.refinement is None else -self.refinement(-final, *images)

    def _run_scale(
        self,
        scale: Scale,
        count: int,
        disparity: Tensor,
        hidden: Tensor,
        state: Tensor | None,
        frames: int,
        predictions: list[Tensor] | None,
        full_size: tuple[int, int],
        *,
        upsample: bool,
    ) -> tuple[RefinementState, Tensor | None]:
        """``count`` iterations at one scale -> (where they end, the convex-upsampled disparity if ``upsample``)."""
        rate = self.config.stereo.upsample_rate
        upsampled = None
        for step in range(count):
            window = self.config.stereo.correlation_windows[step % 2]  # 1x9 on even, 3x3 on odd steps
            disparity = torch.stack((disparity[:, 0], torch.zeros_like(disparity[:, 1])), dim=1)  # search along x
            corr = scale.correlation(disparity, window)
            with_mask = predictions is not None or (upsample and step == count - 1)
            hidden, mask, delta, state = self.update_block(
                hidden, scale.context, corr, disparity, state, scale.flow_forward, scale.flow_backward, frames,
                with_mask=with_mask,
            )
            disparity = disparity + delta
            if with_mask:
                upsampled = convex_upsample(disparity, mask, rate)
            if predictions is not None:
                factor = full_size[0] // upsampled.shape[-2]
                full = upsampled if factor == 1 else factor * resize(upsampled, full_size)
                predictions.append(full[:, :1])
        return RefinementState(disparity, hidden, state), upsampled

    def build_scales(
        self, left: Tensor, right: Tensor, flow_forward: Tensor, flow_backward: Tensor, frames: int,
        *, finest_only: bool = False,
    ) -> tuple[Scale, ...]:
        """Right bank, context and flows at each of ``config.stereo.scales``, coarse to fine (spec 3);
        ``finest_only``: at the finest one only."""
        stereo = self.config.stereo
        from_previous, from_next = align_neighbours(right, flow_forward, flow_backward, frames)
        bank = (right, from_previous, from_next)
        hidden, context = torch.split(left, [stereo.hidden_dim, stereo.context_dim], dim=1)
        hidden, context = torch.tanh(hidden), torch.relu(context)
        h4, w4 = left.shape[-2:]
        scales = []
        for pool in (scale // 4 for scale in (stereo.scales[-1:] if finest_only else stereo.scales)):
            size = (h4 // pool, w4 // pool)
            scales.append(
                Scale(
                    TripleFrameCorrelation(_pool(left, pool), tuple(_pool(x, pool) for x in bank)),
                    _pool(hidden, pool),
                    _pool(context, pool),
                    flow_forward if pool == 1 else resize_flow(flow_forward, size, 1 / pool),
                    flow_backward if pool == 1 else resize_flow(flow_backward, size, 1 / pool),
                )
            )
        return tuple(scales)


def _pool(x: Tensor, factor: int) -> Tensor:
    """Average pooling by ``factor`` (spec 3: 1/8 and 1/16 tensors are pooled from 1/4 ones)."""
    return x if factor == 1 else F.avg_pool2d(x, factor, stride=factor)
