"""Convolution layers that compute bf16 at float32 speed on CPUs without bf16 arithmetic.

A bf16 convolution (oneDNN's, under autocast) is a function of bf16-rounded input, weight and
bias whose products are added in float32 and whose result is rounded to bf16. A float32
convolution of the rounded operands, rounded after, is the same function up to the order of
the float32 sums (about one output in 4000 lands on the neighbouring bf16 value). Where the CPU
has no AVX-512 BF16 or AMX (:func:`~bidastereo.precision.emulates_bf16`), oneDNN emulates bf16
and runs about 2.7x slower than its float32 kernels, so these layers take the float32 route,
and for 3D kernels the fastest float32 formulation: PyTorch sends the ConvGRU's temporal and
narrow 1x1x5 convolutions and the 3x3x3 heads to its slow im2col path, while the same sums written as 2D
convolutions run on oneDNN.

float32 on a CPU takes the 2D formulation too, for the kernels and inputs where it measured
faster (:func:`faster_as_2d`; benchmarks/README.md): the result is the same sums in another order, so
equal to ``nn.Conv3d``'s to float32 rounding. Elsewhere (CPUs with bf16 arithmetic, GPUs) the
layers are ``nn.Conv2d`` and ``nn.Conv3d`` unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..precision import emulates_bf16


def _rounded(*tensors: Tensor | None) -> list[Tensor | None]:
    """Each tensor rounded to bf16 and held in float32 (exactly), as bf16 autocast would see it."""
    return [None if t is None else t.to(torch.bfloat16).float() for t in tensors]


class Conv2d(nn.Conv2d):
    """``nn.Conv2d``; under CPU bf16 autocast without bf16 arithmetic, a float32 kernel on rounded operands."""

    def _conv_forward(self, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        if not emulates_bf16(input):
            return super()._conv_forward(input, weight, bias)
        with torch.autocast("cpu", enabled=False):
            return super()._conv_forward(*_rounded(input, weight, bias)).to(torch.bfloat16)


class Conv3d(nn.Conv3d):
    """``nn.Conv3d``; :func:`conv3d_as_2d` where that is faster on a CPU: in float32 for the kernels of
    :func:`faster_as_2d`, and under bf16 autocast without bf16 arithmetic on rounded operands."""

    def _conv_forward(self, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        if torch.compiler.is_exporting():
            return super()._conv_forward(input, weight, bias)  # a graph for another engine: one 3D convolution
        plain = self.padding_mode != "zeros" or self.groups != 1 or set(self.stride + self.dilation) != {1} or input.dim() != 5
        if emulates_bf16(input):
            x, w, b = _rounded(input, weight, bias)
            with torch.autocast("cpu", enabled=False):
                if plain:
                    return super()._conv_forward(x, w, b).to(torch.bfloat16)
                return conv3d_as_2d(x, w, b, self.padding).to(torch.bfloat16)
        if not plain and _float32_on_cpu(input) and faster_as_2d(self.kernel_size, tuple(input.shape)):
            return conv3d_as_2d(input, weight, bias, self.padding)
        return super()._conv_forward(input, weight, bias)


def _float32_on_cpu(x: Tensor) -> bool:
    """A float32 tensor on the CPU outside reduced-type autocast: the exact fp32 function."""
    return x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


#: PyTorch sends a CPU float32 ``conv3d`` of one clip to its slow im2col path (not oneDNN) when the
#: kernel is not wider than 3 in both spatial directions and ``batch * channels * frames * height``
#: is at most this (measured at the boundary: 4-14x slower just below it, benchmarks/README.md).
SLOW_CONV3D_ELEMENTS = 20480


def faster_as_2d(kernel: tuple[int, int, int], shape: tuple[int, ...]) -> bool:
    """Whether :func:`conv3d_as_2d` beats PyTorch's float32 CPU ``conv3d`` for a ``kt x kh x kw``
    kernel on an input of ``shape`` ``[B, C, T, H, W]``.

    Measured (``benchmarks/bench_conv3d.py``, benchmarks/README.md): it does wherever PyTorch
    takes its slow path (:data:`SLOW_CONV3D_ELEMENTS`: 2-14x), and on oneDNN's path for the
    temporal ``kx1x1`` kernels (1.02-1.1x) and the horizontal ones wider than 7 (the ConvGRU's
    ``1x1x15``: 1.5x); oneDNN is as fast or faster for the rest (the 3x3x3 heads: 1.1-3.7x).
    """
    kt, kh, kw = kernel
    batch, channels, frames, height = shape[:4]
    if batch == 1 and not (kh > 3 and kw > 3) and channels * frames * height <= SLOW_CONV3D_ELEMENTS:
        return True
    if kh == 1 and kw == 1:
        return kt > 1
    return kh == 1 and kw > 7


def conv3d_as_2d(x: Tensor, weight: Tensor, bias: Tensor | None, padding: tuple[int, int, int]) -> Tensor:
    """``F.conv3d(x, weight, bias, padding=padding)`` (stride 1) on ``[B, C, T, H, W]`` as 2D convolutions.

    A ``1x1xk`` kernel is a ``1xk`` 2D kernel over the frames stacked along y (a view); a
    ``kx1x1`` kernel a ``kx1`` one over ``[B, C, T, H*W]`` (a view); any other kernel with
    zero-padded time of half its temporal size a 2D convolution of the ``kt`` neighbouring
    frames stacked along channels. Other kernels and paddings go to ``F.conv3d``.
    """
    batch, _, frames, height, width = x.shape
    out_channels, channels, kt, kh, kw = weight.shape
    pt, ph, pw = padding
    if kt == 1 and kh == 1 and pt == 0 and ph == 0:
        out = F.conv2d(x.reshape(batch, channels, frames * height, width), weight[:, :, 0], bias, padding=(0, pw))
        return out.view(batch, out_channels, frames, height, out.shape[-1])
    if kh == 1 and kw == 1 and ph == 0 and pw == 0:
        out = F.conv2d(x.reshape(batch, channels, frames, height * width), weight[..., 0], bias, padding=(pt, 0))
        return out.view(batch, out_channels, out.shape[2], height, width)
    if pt != kt // 2 or kt % 2 == 0:
        return F.conv3d(x, weight, bias, padding=padding)
    padded = F.pad(x, (0, 0, 0, 0, pt, pt)).transpose(1, 2)  # [B, T + 2 pt, C, H, W]
    stacked = torch.cat([padded[:, i : i + frames] for i in range(kt)], dim=2).flatten(0, 1)  # [BT, kt C, H, W]
    stacked_weight = weight.transpose(1, 2).reshape(out_channels, kt * channels, kh, kw)
    out = F.conv2d(stacked, stacked_weight, bias, padding=(ph, pw))
    return out.unflatten(0, (batch, frames)).transpose(1, 2)
