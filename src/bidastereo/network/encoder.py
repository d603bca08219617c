"""The residual feature encoder shared by RAFT's two encoders and BiDAStereo's feature network.

Spec sections 1 and 2: conv 7x7/2 -> norm -> ReLU -> three stages of two residual blocks ->
conv 1x1. RAFT's encoders reach 1/8 resolution and add a shortcut convolution only where a
block changes resolution; BiDAStereo's feature encoder keeps 1/4 (last stage at stride 1) and
gives every block the shortcut.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

from ..config import EncoderConfig
from .convolution import Conv2d

Norm = Literal["instance", "batch"]


def _norm(kind: Norm, channels: int) -> nn.Module:
    # Instance norm without affine parameters or running statistics, as the checkpoints expect.
    return nn.BatchNorm2d(channels) if kind == "batch" else nn.InstanceNorm2d(channels)


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection; ``relu(shortcut(x) + y)``.

    The shortcut is ``norm3(conv1x1(x))``, stored as ``downsample = [conv, norm3]`` so that the
    checkpoints' aliased keys (``norm3.*`` and ``downsample.1.*`` name the same module) load.
    """

    def __init__(self, in_channels: int, out_channels: int, norm: Norm, stride: int, shortcut: bool) -> None:
        super().__init__()
        self.conv1 = Conv2d(in_channels, out_channels, 3, padding=1, stride=stride)
        self.conv2 = Conv2d(out_channels, out_channels, 3, padding=1)
        self.norm1 = _norm(norm, out_channels)
        self.norm2 = _norm(norm, out_channels)
        self.relu = nn.ReLU()
        self.downsample: nn.Sequential | None = None
        if shortcut:
            self.norm3 = _norm(norm, out_channels)
            self.downsample = nn.Sequential(Conv2d(in_channels, out_channels, 1, stride=stride), self.norm3)

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class ResidualEncoder(nn.Module):
    """Image ``[N, 3, H, W]`` (normalised to [-1, 1]) -> features ``[N, output_dim, H/s, W/s]``.

    ``last_stride`` 2 gives ``s = 8`` (RAFT), 1 gives ``s = 4`` (BiDAStereo).
    ``shortcut_always`` gives every residual block a 1x1 shortcut (BiDAStereo), otherwise only
    the blocks that change resolution have one (RAFT).
    """

    def __init__(self, config: EncoderConfig, norm: Norm, last_stride: int, shortcut_always: bool) -> None:
        super().__init__()
        stem, middle, last = config.widths
        self.conv1 = Conv2d(3, stem, 7, stride=2, padding=3)
        self.norm1 = _norm(norm, stem)
        self.relu1 = nn.ReLU()
        stages = ((stem, stem, 1), (stem, middle, 2), (middle, last, last_stride))
        for name, (in_channels, out_channels, stride) in zip(("layer1", "layer2", "layer3"), stages):
            blocks = [
                ResidualBlock(in_channels, out_channels, norm, stride, shortcut_always or stride != 1),
                ResidualBlock(out_channels, out_channels, norm, 1, shortcut_always),
            ]
            self.add_module(name, nn.Sequential(*blocks))
        self.conv2 = Conv2d(last, config.output_dim, 1)

    def forward(self, images: Tensor) -> Tensor:
        x = self.relu1(self.norm1(self.conv1(images)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)
