"""Bidirectional alignment and the Triple-Frame Correlation Layer (paper sec. 3.2; spec 3-4).

Sequence tensors are ``[b * T, C, h, w]``, video-major; flows of consecutive pairs are
``[b * (T - 1), 2, h, w]`` (convention in :mod:`bidastereo.flow.base`).
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import Tensor

from ..ops import bilinear_sample, coordinate_grid, local_correlation, warp


def align_neighbours(sequence: Tensor, flow_forward: Tensor, flow_backward: Tensor, frames: int) -> tuple[Tensor, Tensor]:
    """Bring each frame's neighbours onto it: ``(from_previous, from_next)``, both like ``sequence``.

    ``from_next[t] = warp(x[t+1], flow_backward[t])`` (the last frame keeps its own value) and
    ``from_previous[t] = warp(x[t-1], flow_forward[t-1])`` (the first keeps its own), per video.
    A one-frame sequence is its own neighbour on both sides.
    """
    x = rearrange(sequence, "(b t) c h w -> b t c h w", t=frames)
    if frames == 1:
        return sequence, sequence
    pulled_back = rearrange(warp(rearrange(x[:, 1:], "b t c h w -> (b t) c h w"), flow_backward), "(b t) c h w -> b t c h w", t=frames - 1)
    pulled_forward = rearrange(warp(rearrange(x[:, :-1], "b t c h w -> (b t) c h w"), flow_forward), "(b t) c h w -> b t c h w", t=frames - 1)
    from_next = torch.cat([pulled_back, x[:, -1:]], dim=1)
    from_previous = torch.cat([x[:, :1], pulled_forward], dim=1)
    return (rearrange(from_previous, "b t c h w -> (b t) c h w"), rearrange(from_next, "b t c h w -> (b t) c h w"))


class TripleFrameCorrelation:
    """Local correlation of left features with the right frame and its two aligned neighbours.

    Built once per scale from the left features and the right bank ``[centre, from previous,
    from next]``; each call samples the bank along the current disparity (x only) and
    correlates it with the left features over a window (``1x9`` or ``3x3``), giving
    ``3 * window`` channels in the order ``[centre, from previous, from next]``.
    """

    def __init__(self, left: Tensor, right_bank: tuple[Tensor, Tensor, Tensor]) -> None:
        self.left = left
        # One sampling pass for the three groups, in float32 (sampling is; a reduced-type bank is cast once here).
        self.bank = torch.cat(right_bank, dim=1).float()

    def __call__(self, disparity: Tensor, window: tuple[int, int]) -> Tensor:
        """``disparity [bT, 2, h, w]`` (its y is ignored: epipolar search along x) -> correlation."""
        grid = coordinate_grid(*disparity.shape[-2:], device=disparity.device, dtype=disparity.dtype)
        coords = torch.stack((grid[0] + disparity[:, 0], grid[1].expand_as(disparity[:, 0])), dim=-1)
        return local_correlation(self.left, bilinear_sample(self.bank, coords), window)
