"""The losses of adaptation without ground truth, on disparity maps ``[N, H, W]`` (positive pixels).

Each is a mean over the pixels where it is defined, so its scale does not depend on the mask:

* :func:`photometric_loss`: SSIM and L1 between the left frame and the right frame warped by the
  disparity, with SSIM's share 0.85 (Godard, Mac Aodha and Brostow, "Unsupervised Monocular
  Depth Estimation with Left-Right Consistency", CVPR 2017), where :func:`visible` says the
  pixel is seen by the right camera;
* :func:`smoothness_loss`: the gradients of the mean-normalised disparity, weighted down where
  the left image has an edge (Godard et al. 2017; the normalisation of Wang et al., CVPR 2018);
* :func:`proxy_loss` / :func:`anchor_loss`: a smooth L1 (robust: linear beyond 1 px) against a
  classical matcher's confident disparities (Tonioni et al., "Unsupervised Adaptation for Deep
  Stereo", ICCV 2017), or against the starting model's own output (distillation, so that a short
  adaptation cannot drift far);
* :func:`temporal_loss`: a frame's disparity against the next frame's, warped back by the left
  view's optical flow, where the forward and backward flows agree.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..ops import bilinear_sample, coordinate_grid, warp

__all__ = [
    "anchor_loss",
    "masked_mean",
    "photometric_loss",
    "proxy_loss",
    "smoothness_loss",
    "ssim",
    "temporal_loss",
    "visible",
    "warp_right_to_left",
]

#: SSIM's share of the photometric loss, L1 taking the rest (Godard et al. 2017).
SSIM_SHARE = 0.85


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask`` is true (0 where it is nowhere true, with a gradient)."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def warp_right_to_left(right: Tensor, disparity: Tensor) -> Tensor:
    """The right images ``[N, C, H, W]`` seen from the left camera: ``right(x - d(x), y)``."""
    height, width = disparity.shape[-2:]
    grid = coordinate_grid(height, width, device=disparity.device, dtype=torch.float32)
    x = grid[0] - disparity.float()
    coords = torch.stack((x, grid[1].expand_as(x)), dim=-1)
    return bilinear_sample(right.float(), coords)


def visible(disparity: Tensor, tolerance: float = 1.0) -> Tensor:
    """Where a left pixel is seen by the right camera, ``[N, H, W]`` boolean.

    Pixel ``x`` of a row lands on ``x - d(x)`` in the right view. It is hidden when a pixel to its
    right lands more than ``tolerance`` pixels to the left of it (a nearer surface covers it
    there) or when it lands outside the right image.
    """
    disparity = disparity.detach().float()
    target = coordinate_grid(*disparity.shape[-2:], device=disparity.device)[0] - disparity
    from_right = torch.flip(torch.cummin(torch.flip(target, [-1]), dim=-1).values, [-1])
    beyond = torch.full_like(target[..., :1], float("inf"))
    nearest_right = torch.cat([from_right[..., 1:], beyond], dim=-1)  # min over the pixels right of x
    width = disparity.shape[-1]
    return (nearest_right >= target - tolerance) & (target >= 0) & (target <= width - 1)


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Structural similarity of images ``[N, C, H, W]`` in [0, 1] over 3x3 windows (reflected at
    the border), per pixel and channel, in [-1, 1]."""
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    return ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2))


def photometric_loss(left: Tensor, right: Tensor, disparity: Tensor) -> Tensor:
    """``0.85 (1 - SSIM) / 2 + 0.15 |left - warped right|`` of images ``[N, 3, H, W]`` in [0, 255],
    averaged over the visible pixels of ``disparity`` ``[N, H, W]``."""
    left, right = left.float() / 255, right.float() / 255
    warped = warp_right_to_left(right, disparity)
    error = SSIM_SHARE * (1 - ssim(left, warped)).clamp(0, 2) / 2 + (1 - SSIM_SHARE) * (left - warped).abs()
    return masked_mean(error.mean(dim=1), visible(disparity))


def smoothness_loss(disparity: Tensor, left: Tensor) -> Tensor:
    """Edge-aware smoothness: ``|d/x| e^(-|I/x|) + |d/y| e^(-|I/y|)`` of the disparity divided by
    its mean per frame, ``I`` the left image ``[N, 3, H, W]`` in [0, 255] scaled to [0, 1]."""
    normalised = disparity.float() / disparity.float().mean(dim=(-2, -1), keepdim=True).abs().clamp_min(1e-3)
    image = left.float() / 255
    gradient_x = (normalised[..., :, 1:] - normalised[..., :, :-1]).abs()
    gradient_y = (normalised[..., 1:, :] - normalised[..., :-1, :]).abs()
    weight_x = torch.exp(-(image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1))
    weight_y = torch.exp(-(image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1))
    return (gradient_x * weight_x).mean() + (gradient_y * weight_y).mean()


def proxy_loss(disparity: Tensor, proxy: Tensor, confident: Tensor) -> Tensor:
    """Smooth L1 (quadratic within 1 px, linear beyond) against proxy labels where ``confident``."""
    error = F.smooth_l1_loss(disparity.float(), proxy.float(), reduction="none", beta=1.0)
    return masked_mean(error, confident)


def anchor_loss(disparity: Tensor, reference: Tensor) -> Tensor:
    """Smooth L1 against a reference disparity (the starting model's) over every pixel."""
    return F.smooth_l1_loss(disparity.float(), reference.float(), beta=1.0)


def temporal_loss(disparity: Tensor, to_next: Tensor, to_previous: Tensor, frames: int) -> Tensor:
    """Mean ``|d_t(x) - d_{t+1}(x + f_t(x))|`` over consecutive frames of clips of ``frames``.

    ``disparity`` is ``[B * frames, H, W]``; ``to_next``/``to_previous`` ``[B * (frames - 1), 2, H, W]``
    the left view's flows from frame ``t`` to ``t + 1`` and back, in pixels. Counted where the
    flow stays inside the frame and the backward flow undoes the forward one (within 0.5 px plus
    5% of their lengths): elsewhere the pixel is occluded or the flow wrong. A surface moving in
    depth changes its disparity too, so the term is a prior to weigh lightly, not a truth.
    """
    clips = disparity.float().unflatten(0, (-1, frames))
    current, following = clips[:, :-1].flatten(0, 1), clips[:, 1:].flatten(0, 1)
    to_next, to_previous = to_next.float(), to_previous.float()
    carried = warp(following.unsqueeze(1), to_next)[:, 0]
    returned = warp(to_previous, to_next)
    disagreement = (to_next + returned).norm(dim=1)
    agree = disagreement < 0.5 + 0.05 * (to_next.norm(dim=1) + returned.norm(dim=1))
    height, width = disparity.shape[-2:]
    target = coordinate_grid(height, width, device=disparity.device) + to_next
    inside = (target[:, 0] >= 0) & (target[:, 0] <= width - 1) & (target[:, 1] >= 0) & (target[:, 1] <= height - 1)
    return masked_mean((current - carried).abs(), (agree & inside).detach())
