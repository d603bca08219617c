"""Image-guided edge refinement of the final disparity (not in the paper; issue 33).

The cascade's disparity leaves the network at 1/8 or 1/4 of the frame and is convex-upsampled,
so its edges are blocks or soft bands. This stage sees the left frame, that disparity and the
photometric error of the right frame warped by it (where the error is large, the disparity is
wrong: at occlusions and misplaced edges), and adds a residual. It follows the published
refinement stages (StereoNet, Khamis et al. 2018: dilated residual blocks on colour and
disparity; HITNet, Tankovich et al. 2021: the warping error as an input): dilated blocks at
half resolution see a wide context cheaply, then a two-layer head at full resolution, which
also sees the full-resolution frame, puts the edges where the image has them.

The last layer starts at zero, so a network fine-tuned from weights without this stage starts
from the function it computed before.

Convention: disparities are positive, in pixels of the frame (``right(x - d, y) ~ left(x, y)``);
frames are RGB in ``[0, 255]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from ..config import RefinementConfig
from ..ops import warp
from .convolution import Conv2d


class EdgeRefinement(nn.Module):
    """Disparity ``[N, 1, H, W]`` plus frames -> refined disparity ``[N, 1, H, W]``."""

    def __init__(self, config: RefinementConfig) -> None:
        super().__init__()
        self.config = config
        width = config.channels
        inputs = 3 + 1 + 1  # left frame, disparity, photometric error
        self.stem = Conv2d(inputs, width, 3, padding=1)
        self.blocks = nn.ModuleList(Conv2d(width, width, 3, padding=d, dilation=d) for d in config.dilations)
        # The head's hidden layer: a 3x3 convolution of the full-resolution inputs plus the blocks'
        # features projected to its width (1x1) and upsampled (one 21-channel convolution measured 6x slower).
        self.head = Conv2d(inputs, config.head_channels, 3, padding=1)
        self.context = Conv2d(width, config.head_channels, 1)
        self.residual = Conv2d(config.head_channels, 1, 3, padding=1)
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)

    def forward(
        self,
        disparity: Float[Tensor, "batch 1 height width"],
        left: Float[Tensor, "batch 3 height width"],
        right: Float[Tensor, "batch 3 height width"],
    ) -> Float[Tensor, "batch 1 height width"]:
        guide = torch.cat([2 * (left / 255.0) - 1, disparity / self.config.disparity_scale, _photometric_error(disparity, left, right)], 1)
        features = guide if self.config.resolution == 1 else F.avg_pool2d(guide, self.config.resolution)
        features = F.leaky_relu(self.stem(features), 0.2)
        for block in self.blocks:
            features = features + F.leaky_relu(block(features), 0.2)
        context = self.context(features)
        if self.config.resolution != 1:
            context = F.interpolate(context, size=guide.shape[-2:], mode="bilinear", align_corners=False)
        hidden = F.leaky_relu(self.head(guide) + context, 0.2)
        return disparity + self.residual(hidden).float()


def _photometric_error(disparity: Tensor, left: Tensor, right: Tensor) -> Tensor:
    """Mean absolute colour difference (in [0, 1]) between the left frame and the right one warped by the disparity."""
    flow = torch.cat([-disparity, torch.zeros_like(disparity)], 1)
    return (left - warp(right, flow.to(right.dtype))).abs().mean(1, keepdim=True) / 255.0
