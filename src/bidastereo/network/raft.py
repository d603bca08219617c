"""RAFT, the optical-flow network BiDAStereo runs on the right view (spec section 1).

Written for the "large" variant the checkpoints hold under ``raft.model.``. Besides the plain
two-image call, :meth:`RAFT.flows_between` takes pre-encoded frames so that a caller can
encode each frame once and reuse a correlation volume for both directions of a pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import RAFTConfig
from ..ops import bilinear_sample, convex_upsample, coordinate_grid
from .convolution import Conv2d
from .encoder import ResidualEncoder


class CorrelationPyramid:
    """All-pairs correlation of two 1/8 feature maps, pooled into levels, with radius lookup.

    Level 0 is ``f1^T f2 / sqrt(C)`` for every source pixel over every target pixel; each further
    level average-pools the target dimensions by 2.
    """

    def __init__(self, volume: Tensor, levels: int, radius: int) -> None:
        # volume: [N, h, w, h, w] (source y, x, target y, x)
        batch, height, width = volume.shape[:3]
        self.batch, self.height, self.width = batch, height, width
        self.radius = radius
        # Looked up at float32 coordinates, so kept in float32 (the products may be of a reduced type).
        level = volume.reshape(batch * height * width, 1, *volume.shape[3:]).float()
        self.levels = [level]
        for _ in range(levels - 1):
            level = F.avg_pool2d(level, 2, stride=2)
            self.levels.append(level)
        offsets = torch.arange(-radius, radius + 1, dtype=level.dtype, device=volume.device)
        # offset[a, b] = (x shift a - r, y shift b - r): the checkpoints' channel order is a * (2r+1) + b.
        ox, oy = torch.meshgrid(offsets, offsets, indexing="ij")
        self.offsets = torch.stack((ox, oy), dim=-1)[None]  # [1, 2r+1, 2r+1, 2]

    @staticmethod
    def volume(source: Tensor, target: Tensor) -> Tensor:
        """``[N, C, h, w] x [N, C, h, w] -> [N, h, w, h, w]``, scaled by ``1 / sqrt(C)``.

        In fp16 the source is scaled before the product instead of the sum after it: a sum of C
        products can pass fp16's largest value (65504) where the scaled one does not.
        """
        batch, channels, height, width = source.shape
        scaled_first = _product_dtype(source) == torch.float16
        if scaled_first:
            source = source / math.sqrt(channels)
        corr = torch.matmul(source.flatten(2).transpose(1, 2), target.flatten(2))
        corr = corr.view(batch, height, width, height, width)
        return corr if scaled_first else corr.div_(math.sqrt(channels))  # in place: one volume in memory, not two

    def lookup(self, coords: Tensor) -> Tensor:
        """Sample every level around ``coords [N, 2, h, w]`` (1/8 pixels) -> ``[N, levels*(2r+1)^2, h, w]``."""
        centres = coords.permute(0, 2, 3, 1).reshape(-1, 1, 1, 2)
        samples = []
        for index, level in enumerate(self.levels):
            points = centres / 2**index + self.offsets
            sampled = bilinear_sample(level, points)  # [N*h*w, 1, 2r+1, 2r+1]
            samples.append(sampled.view(self.batch, self.height, self.width, -1))
        return torch.cat(samples, dim=-1).permute(0, 3, 1, 2).contiguous()


def _product_dtype(x: Tensor) -> torch.dtype:
    """The type a matrix product of ``x`` runs in: autocast's, where it is on."""
    device = x.device.type
    return torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else x.dtype


class MotionEncoder(nn.Module):
    """Correlation samples and current flow -> motion features (flow appended)."""

    def __init__(self, config: RAFTConfig) -> None:
        super().__init__()
        corr_channels = config.corr_levels * (2 * config.corr_radius + 1) ** 2
        c1, c2 = config.motion_corr_dims
        f1, f2 = config.motion_flow_dims
        self.convc1 = Conv2d(corr_channels, c1, 1)
        self.convc2 = Conv2d(c1, c2, 3, padding=1)
        self.convf1 = Conv2d(2, f1, 7, padding=3)
        self.convf2 = Conv2d(f1, f2, 3, padding=1)
        self.conv = Conv2d(c2 + f2, config.motion_dim - 2, 3, padding=1)

    def forward(self, flow: Tensor, corr: Tensor) -> Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(self.convf2(F.relu(self.convf1(flow))))
        motion = F.relu(self.conv(torch.cat([cor, flo], dim=1)))
        return torch.cat([motion, flow.to(motion.dtype)], dim=1)


class SeparableConvGRU(nn.Module):
    """ConvGRU run twice: with 1x5 kernels, then with 5x1 kernels."""

    def __init__(self, hidden_dim: int, input_dim: int, kernel: int) -> None:
        super().__init__()
        channels = hidden_dim + input_dim
        horizontal, vertical = (1, kernel), (kernel, 1)
        pad_h, pad_v = (0, kernel // 2), (kernel // 2, 0)
        for suffix, size, pad in (("1", horizontal, pad_h), ("2", vertical, pad_v)):
            for gate in ("z", "r", "q"):
                self.add_module(f"conv{gate}{suffix}", Conv2d(channels, hidden_dim, size, padding=pad))

    def forward(self, hidden: Tensor, x: Tensor) -> Tensor:
        for suffix in ("1", "2"):
            hx = torch.cat([hidden, x], dim=1)
            z = torch.sigmoid(getattr(self, f"convz{suffix}")(hx))
            r = torch.sigmoid(getattr(self, f"convr{suffix}")(hx))
            q = torch.tanh(getattr(self, f"convq{suffix}")(torch.cat([r * hidden, x], dim=1)))
            hidden = (1 - z) * hidden + z * q
        return hidden


class FlowHead(nn.Module):
    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.conv1 = Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = Conv2d(hidden_dim, 2, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    """One RAFT iteration: motion encoder -> separable GRU -> flow delta and upsampling mask."""

    def __init__(self, config: RAFTConfig) -> None:
        super().__init__()
        self.encoder = MotionEncoder(config)
        self.gru = SeparableConvGRU(config.hidden_dim, config.context_dim + config.motion_dim, kernel=5)
        self.flow_head = FlowHead(config.hidden_dim, config.head_dim)
        self.mask = nn.Sequential(
            Conv2d(config.hidden_dim, config.head_dim, 3, padding=1),
            nn.ReLU(),
            Conv2d(config.head_dim, 9 * config.upsample_rate**2, 1),
        )

    def forward(self, hidden: Tensor, context: Tensor, corr: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
        """Returns the new hidden state and the flow delta (the mask is computed on demand)."""
        motion = self.encoder(flow, corr)
        hidden = self.gru(hidden, torch.cat([context, motion], dim=1))
        return hidden, self.flow_head(hidden)

    def upsampling_mask(self, hidden: Tensor) -> Tensor:
        return 0.25 * self.mask(hidden)


@dataclass(frozen=True)
class EncodedFrames:
    """RAFT's per-frame encodings: matching features and context (both at 1/8)."""

    features: Tensor  # [N, 256, h8, w8]
    hidden: Tensor  # tanh of the context encoder's first part
    context: Tensor  # relu of its second part


class RAFT(nn.Module):
    """Dense optical flow between two images; ``RAFT(a, b)`` gives ``f`` with ``a(x) ~ b(x + f)``."""

    def __init__(self, config: RAFTConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or RAFTConfig()
        self.fnet = ResidualEncoder(config.encoder, "instance", last_stride=2, shortcut_always=False)
        self.cnet = ResidualEncoder(config.encoder, "batch", last_stride=2, shortcut_always=False)
        self.update_block = UpdateBlock(config)

    def encode(self, images: Tensor) -> EncodedFrames:
        """Encode RGB frames in ``[0, 255]`` (``[N, 3, H, W]``) once, for use in any pair."""
        normalised = 2 * (images / 255.0) - 1.0
        context = self.cnet(normalised)
        hidden, inp = torch.split(context, [self.config.hidden_dim, self.config.context_dim], dim=1)
        return EncodedFrames(self.fnet(normalised), torch.tanh(hidden), torch.relu(inp))

    def refine(self, source: EncodedFrames, pyramid: CorrelationPyramid, iters: int | None = None) -> Tensor:
        """Run the iterations for sources against a correlation pyramid -> full-resolution flow."""
        iters = self.config.iters if iters is None else iters
        batch, _, height, width = source.features.shape
        coords0 = coordinate_grid(height, width, device=source.features.device).expand(batch, -1, -1, -1)
        coords1 = coords0.clone()
        hidden = source.hidden
        for _ in range(iters):
            corr = pyramid.lookup(coords1)
            hidden, delta = self.update_block(hidden, source.context, corr, coords1 - coords0)
            coords1 = coords1 + delta
        mask = self.update_block.upsampling_mask(hidden)
        return convex_upsample(coords1 - coords0, mask, self.config.upsample_rate)

    def pyramid(self, volume: Tensor) -> CorrelationPyramid:
        return CorrelationPyramid(volume, self.config.corr_levels, self.config.corr_radius)

    def forward(self, image1: Tensor, image2: Tensor, iters: int | None = None) -> Tensor:
        """Full-resolution flow ``[N, 2, H, W]`` from ``image1`` to ``image2`` (RGB in ``[0, 255]``)."""
        first, second = self.encode(image1), self.encode(image2)
        volume = CorrelationPyramid.volume(first.features, second.features)
        return self.refine(first, self.pyramid(volume), iters)
