"""The motion-propagation update module shared by every scale (paper sec. 3.3; spec 5).

It keeps a motion hidden state ``M`` per frame that is aligned with both temporal neighbours
at every iteration, and a 3D separable ConvGRU that mixes information along x, y and time.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from ..config import StereoConfig
from ..precision import emulates_bf16
from .alignment import align_neighbours
from .convolution import Conv2d, Conv3d


class MotionEncoder(nn.Module):
    """Correlation, disparity and the aligned motion states -> motion features and a new state."""

    def __init__(self, config: StereoConfig) -> None:
        super().__init__()
        self.config = config
        state = config.motion_state_dim
        f1, f2 = config.motion_flow_dims
        self.convc1 = Conv2d(config.corr_dim, config.corr_group_dim, 1)
        self.convc2 = Conv2d(3 * config.corr_group_dim, config.motion_corr_dim, 3, padding=1)
        self.convf1 = Conv2d(2, f1, 7, padding=3)
        self.convf2 = Conv2d(f1, f2, 3, padding=1)
        self.conv = Conv2d(config.motion_corr_dim + f2 + 3 * state, config.motion_dim - 2 + state, 3, padding=1)
        self.init_hidden_state = nn.Parameter(torch.zeros(1, 1, state, 1, 1))

    def initial_state(self, num_frames: int, height: int, width: int) -> Tensor:
        """The learned initial motion state broadcast to ``[num_frames, state, h, w]``."""
        return self.init_hidden_state[0].expand(num_frames, -1, height, width)

    def forward(
        self, state: Tensor | None, flow_forward: Tensor, flow_backward: Tensor, disparity: Tensor, corr: Tensor, frames: int
    ) -> tuple[Tensor, Tensor]:
        if state is None:
            state = self.initial_state(disparity.shape[0], *disparity.shape[-2:])
        from_previous, from_next = align_neighbours(state, flow_forward, flow_backward, frames)
        groups = corr.split(self.config.corr_dim, dim=1)
        cor = F.gelu(torch.cat([self.convc1(group) for group in groups], dim=1))
        cor = F.relu(self.convc2(cor))
        flo = F.relu(self.convf2(F.relu(self.convf1(disparity))))
        out = F.relu(self.conv(torch.cat([cor, flo, from_previous, from_next, state], dim=1)))
        motion, new_state = out.split([self.config.motion_dim - 2, self.config.motion_state_dim], dim=1)
        return torch.cat([motion, disparity.to(motion.dtype)], dim=1), new_state


class SeparableConvGRU3D(nn.Module):
    """ConvGRU on ``[b, C, T, h, w]`` run along x (wide gates), then y, then time."""

    def __init__(self, hidden_dim: int, input_dim: int, wide_kernel: int, kernel: int) -> None:
        super().__init__()
        channels = hidden_dim + input_dim
        half = kernel // 2

        def wide_gate() -> nn.Sequential:
            return nn.Sequential(
                Conv3d(channels, hidden_dim, (1, 1, wide_kernel), padding=(0, 0, wide_kernel // 2)),
                nn.GELU(),
                Conv3d(hidden_dim, hidden_dim, (1, 1, kernel), padding=(0, 0, half)),
            )

        self.convz1, self.convr1 = wide_gate(), wide_gate()
        self.convq1 = Conv3d(channels, hidden_dim, (1, 1, kernel), padding=(0, 0, half))
        for suffix, size, pad in (("2", (1, kernel, 1), (0, half, 0)), ("3", (kernel, 1, 1), (half, 0, 0))):
            for gate in ("z", "r", "q"):
                self.add_module(f"conv{gate}{suffix}", Conv3d(channels, hidden_dim, size, padding=pad))

    def forward(self, hidden: Tensor, x: Tensor) -> Tensor:
        if hidden.dtype in (torch.bfloat16, torch.float16) and hidden.device.type == "cpu" and not emulates_bf16(hidden):
            # oneDNN's reduced-type 3D convolutions run ~1.25x faster on channels-last inputs (the
            # temporal ones 2.3x); float32 keeps the default layout and with it the exact sums,
            # and so do bf16's float32 kernels (network/convolution.py), which are faster on it.
            # Measured on CPUs only: other devices keep the default layout.
            hidden = hidden.contiguous(memory_format=torch.channels_last_3d)
            x = x.contiguous(memory_format=torch.channels_last_3d)
        for suffix in ("1", "2", "3"):  # horizontal, vertical, temporal
            hx = torch.cat([hidden, x], dim=1)
            z = torch.sigmoid(getattr(self, f"convz{suffix}")(hx))
            r = torch.sigmoid(getattr(self, f"convr{suffix}")(hx))
            q = torch.tanh(getattr(self, f"convq{suffix}")(torch.cat([r * hidden, x], dim=1)))
            hidden = (1 - z) * hidden + z * q
        return hidden


class DisparityHead3D(nn.Module):
    """GRU state ``[b, C, T, h, w]`` -> disparity update ``[b, 2, T, h, w]`` (3x3x3 convolutions).

    ``factored``: the first convolution as a 1x3x3 one then a 3x1x1 one (``conv1``,
    ``conv1_time``; no nonlinearity between: the same receptive field at 12/27 of the
    arithmetic for equal widths).
    """

    def __init__(self, input_dim: int, hidden_dim: int, factored: bool = False) -> None:
        super().__init__()
        if factored:
            self.conv1 = Conv3d(input_dim, hidden_dim, (1, 3, 3), padding=(0, 1, 1))
            self.conv1_time = Conv3d(hidden_dim, hidden_dim, (3, 1, 1), padding=(1, 0, 0))
        else:
            self.conv1 = Conv3d(input_dim, hidden_dim, 3, padding=1)
            self.conv1_time = None
        self.conv2 = Conv3d(hidden_dim, 2, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv1(x)
        if self.conv1_time is not None:
            x = self.conv1_time(x)
        return self.conv2(F.relu(x))


class MotionPropagationUpdate(nn.Module):
    """One refinement iteration: ``(hidden, mask, delta, new motion state)`` from the current estimate."""

    def __init__(self, config: StereoConfig) -> None:
        super().__init__()
        self.encoder = MotionEncoder(config)
        self.gru = SeparableConvGRU3D(
            config.hidden_dim, config.context_dim + config.motion_dim, config.gru_wide_kernel, config.gru_kernel
        )
        self.flow_head = DisparityHead3D(config.hidden_dim, config.head_dim, config.factored_head)
        self.mask = nn.Sequential(
            Conv2d(config.hidden_dim, config.head_dim, 3, padding=1),
            nn.ReLU(),
            Conv2d(config.head_dim, 9 * config.upsample_rate**2, 1),
        )

    def forward(
        self,
        hidden: Tensor,
        context: Tensor,
        corr: Tensor,
        disparity: Tensor,
        motion_state: Tensor | None,
        flow_forward: Tensor,
        flow_backward: Tensor,
        frames: int,
        *,
        with_mask: bool = True,
    ) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
        """``with_mask=False`` skips the upsampling mask (``None``): nothing else depends on it."""
        motion, motion_state = self.encoder(motion_state, flow_forward, flow_backward, disparity, corr, frames)
        x = rearrange(torch.cat([context, motion], dim=1), "(b t) c h w -> b c t h w", t=frames)
        hidden = self.gru(rearrange(hidden, "(b t) c h w -> b c t h w", t=frames), x)
        delta = rearrange(self.flow_head(hidden), "b c t h w -> (b t) c h w")
        hidden = rearrange(hidden, "b c t h w -> (b t) c h w")
        return hidden, self.upsampling_mask(hidden) if with_mask else None, delta, motion_state

    def upsampling_mask(self, hidden: Tensor) -> Tensor:
        """The convex-upsampling weights of a GRU state (its 3x3 neighbourhoods' logits)."""
        return 0.25 * self.mask(hidden)
