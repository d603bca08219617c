"""Pure tensor primitives the networks are built from: sampling, warping, correlation,
upsampling and padding (and :func:`owned`, for what caches keep). Each lives here once and is
tested directly.

Convention (every function here): tensors are NCHW; a 2-channel field holds ``(x, y)`` in that
channel order, in pixels of the grid it lives on; pixel ``(x, y)`` is the centre of column ``x``
and row ``y`` (``align_corners=True``: pixel 0 and pixel ``W - 1`` are the extreme sample
positions); samples outside the image are zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float, Real, Shaped
from torch import Tensor

from .errors import ShapeError


def coordinate_grid(
    height: int, width: int, *, device: torch.device | None = None, dtype: torch.dtype = torch.float32
) -> Float[Tensor, "2 height width"]:
    """Pixel coordinates ``[2, H, W]``: channel 0 is x (column), channel 1 is y (row)."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack((xs, ys))


def bilinear_sample(
    image: Float[Tensor, "batch channels height width"], coords: Float[Tensor, "batch out_height out_width 2"]
) -> Float[Tensor, "batch channels out_height out_width"]:
    """Sample ``image [N, C, H, W]`` at pixel coordinates ``coords [N, H', W', 2]`` -> ``[N, C, H', W']``.

    Convention: coords are ``(x, y)`` absolute pixel positions; bilinear, zeros outside,
    ``align_corners=True``; normalised as ``2x / max(W - 1, 1) - 1`` (likewise y), which equals
    the authors' samplers wherever theirs is defined and stays finite for sides of length 1.
    Coordinates should be float32 (in bf16 a coordinate of 300 is good only to 2 px): an image of
    a reduced type is then sampled in float32 and the result returned in the image's type.
    """
    height, width = image.shape[-2:]
    x, y = coords.unbind(-1)
    grid = torch.stack((2 * x / max(width - 1, 1) - 1, 2 * y / max(height - 1, 1) - 1), dim=-1)
    if image.dtype == grid.dtype:
        return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    with torch.autocast(image.device.type, enabled=False):
        sampled = F.grid_sample(image.to(grid.dtype), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled.to(image.dtype)


def warp(
    image: Float[Tensor, "batch channels height width"], flow: Float[Tensor, "batch 2 height width"]
) -> Float[Tensor, "batch channels height width"]:
    """Backward-warp ``image [N, C, H, W]`` by ``flow [N, 2, H, W]``: ``out(p) = image(p + flow(p))``.

    Convention: the output at pixel ``p`` is read from ``p + flow(p)`` of the input, so a flow of
    ``(+s, 0)`` moves content ``s`` pixels to the left. Zero flow is the identity.
    """
    if image.shape[-2:] != flow.shape[-2:]:
        raise ShapeError(f"image size {tuple(image.shape[-2:])} differs from flow size {tuple(flow.shape[-2:])}")
    grid = coordinate_grid(*flow.shape[-2:], device=flow.device, dtype=flow.dtype)
    return bilinear_sample(image, (grid + flow).permute(0, 2, 3, 1))


def local_correlation(
    left: Float[Tensor, "batch channels height width"],
    right: Float[Tensor, "batch group_channels height width"],
    window: tuple[int, int],
) -> Float[Tensor, "batch offsets height width"]:
    """Channel-mean correlation of ``left`` with ``right`` shifted over a ``window = (h, w)``.

    Returns ``[N, h * w, H, W]``; channel ``i * w + j`` is ``mean_c left(p) * right(p + (j - w//2, i - h//2))``
    (offsets row-major, dy outer). ``right`` is padded by replication, so shifts past the border
    repeat the edge. Spec section 4. ``right`` may hold ``G`` groups of ``left``'s channel count
    (``[N, G * C, H, W]``): each is correlated with ``left``, giving ``G * h * w`` channels in group
    order. ``right`` is cast to ``left``'s type. In float32 (and 64) this is the authors'
    computation, product by product; in a reduced type the dot products are matrix products
    (:func:`banded_correlation`), which add up in float32 and run ~4x faster.
    """
    channels = left.shape[1]
    if right.shape[1] % channels:
        raise ShapeError(f"right has {right.shape[1]} channels, not a multiple of left's {channels}")
    right = right.to(left.dtype)
    if left.dtype in (torch.bfloat16, torch.float16):
        return banded_correlation(left, right, window)
    win_h, win_w = window
    pad_y, pad_x = win_h // 2, win_w // 2
    height, width = left.shape[-2:]
    out = []
    for group in right.split(channels, dim=1):
        padded = F.pad(group, (pad_x, pad_x, pad_y, pad_y), mode="replicate")
        out += [
            (left * padded[:, :, dy : dy + height, dx : dx + width]).mean(dim=1, keepdim=True)
            for dy in range(win_h)
            for dx in range(win_w)
        ]
    return torch.cat(out, dim=1)


def banded_correlation(
    left: Float[Tensor, "batch channels height width"],
    right: Float[Tensor, "batch group_channels height width"],
    window: tuple[int, int],
    block: int = 16,
) -> Float[Tensor, "batch offsets height width"]:
    """:func:`local_correlation` as batched matrix products (same result up to summation order).

    Each row of ``left`` is cut into ``block``-pixel pieces; a piece times the ``block + w - 1``
    right pixels it can meet gives every product it needs (and some it does not) in one matmul,
    whose diagonal band is the correlation. Every group of ``right`` shares the pieces of ``left``.
    In fp16 both operands are scaled by ``C^-1/2`` before the products, so that they add up to the
    mean directly: their plain sum can pass fp16's largest value (65504) where the mean does not.
    """
    win_h, win_w = window
    pad_y, pad_x = win_h // 2, win_w // 2
    batch, channels, height, width = left.shape
    groups = right.shape[1] // channels
    scaled_first = left.dtype == torch.float16
    if scaled_first:
        left, right = left * channels**-0.5, right * channels**-0.5
    pieces = -(-width // block)
    spare = pieces * block - width  # zero columns that make the width a multiple of ``block``
    span = block + 2 * pad_x
    rows = left.permute(0, 2, 3, 1)  # [N, H, W, C]
    if spare:
        rows = F.pad(rows, (0, 0, 0, spare))
    rows = rows.reshape(batch * height * pieces, block, channels)
    out = []
    for group in right.split(channels, dim=1):
        padded = _replicate_pad_channels_last(group, pad_y, pad_x, pad_x + spare)  # [N, H + 2 pad_y, W', C]
        for dy in range(win_h):
            bands = padded[:, dy : dy + height].unfold(2, span, block)  # [N, H, pieces, C, span]
            products = torch.matmul(rows, bands.reshape(batch * height * pieces, channels, span))
            # products[piece, x, x + j] is left pixel x against right pixel x + j - pad_x.
            diagonal = products.as_strided((batch * height * pieces, block, win_w), (block * span, span + 1, 1))
            out.append(diagonal.reshape(batch, height, pieces * block, win_w)[:, :, :width])
    correlation = torch.stack(out, dim=3).reshape(batch, height, width, groups * win_h * win_w)
    return (correlation if scaled_first else correlation / channels).permute(0, 3, 1, 2)


def _replicate_pad_channels_last(x: Tensor, pad_y: int, left: int, right: int) -> Tensor:
    """``x [N, C, H, W]`` padded by edge replication, as ``[N, H + 2 pad_y, W + left + right, C]``
    (the layout the matrix products read; the padding and the move of channels last are one copy)."""
    x = x.permute(0, 2, 3, 1)
    x = torch.cat([x[:, :, :1].expand(-1, -1, left, -1), x, x[:, :, -1:].expand(-1, -1, right, -1)], dim=2)
    if pad_y:
        x = torch.cat([x[:, :1].expand(-1, pad_y, -1, -1), x, x[:, -1:].expand(-1, pad_y, -1, -1)], dim=1)
    return x


def convex_upsample(
    flow: Float[Tensor, "batch 2 height width"], mask: Float[Tensor, "batch weights height width"], rate: int
) -> Float[Tensor, "batch 2 rate_height rate_width"]:
    """Upsample ``flow [N, 2, h, w]`` by ``rate`` as a convex combination of 3x3 neighbours.

    ``mask [N, 9 * rate * rate, h, w]``: channel ``k * rate**2 + i * rate + j`` weights neighbour
    ``k`` (3x3, row-major) for sub-pixel ``(i, j)``; softmax over the 9. Flow values are scaled by
    ``rate`` (they become pixels of the finer grid). Output ``[N, 2, rate * h, rate * w]`` with
    output pixel ``(rate * y + i, rate * x + j)`` from sub-cell ``(i, j)`` of cell ``(y, x)``.
    The softmax and the combination run in float32 whatever the mask's type; the output has
    the flow's type.
    """
    batch, _, height, width = flow.shape
    weights = torch.softmax(mask.view(batch, 1, 9, rate, rate, height, width).float(), dim=2).to(flow.dtype)
    neighbours = F.unfold(rate * flow, kernel_size=3, padding=1).view(batch, 2, 9, 1, 1, height, width)
    upsampled = (weights * neighbours).sum(dim=2)  # [N, 2, rate_i, rate_j, h, w]
    return upsampled.permute(0, 1, 4, 2, 5, 3).reshape(batch, 2, rate * height, rate * width)


def resize(x: Float[Tensor, "batch channels height width"], size: tuple[int, int]) -> Float[Tensor, "batch channels new_height new_width"]:
    """Bilinear resize with ``align_corners=True`` (the spec's ``interp``)."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def resize_flow(
    flow: Float[Tensor, "batch 2 height width"], size: tuple[int, int], scale: float
) -> Float[Tensor, "batch 2 new_height new_width"]:
    """Resize a flow field to ``size`` and multiply its values by ``scale`` (the grid's size ratio)."""
    return scale * resize(flow, size)


def owned(x: Tensor) -> Tensor:
    """``x`` if it holds no more memory than its own elements, else a copy that does: a slice of a
    batch, kept in a cache, would keep the whole batch alive."""
    if x.untyped_storage().nbytes() > x.numel() * x.element_size():
        return x.clone()
    return x


@dataclass(frozen=True)
class Padding:
    """Replicate padding of a frame to network-friendly sizes, and the crop that undoes it.

    Amounts are split ``pad // 2`` before and ``pad - pad // 2`` after, on both axes, as in the
    authors' procedure (spec section 7).
    """

    top: int
    bottom: int
    left: int
    right: int

    @classmethod
    def for_size(cls, height: int, width: int, multiple: int = 32, minimum: int = 0) -> Padding:
        """The padding that brings ``height x width`` to multiples of ``multiple``, at least ``minimum``."""

        def target(n: int) -> int:
            return max(-(-n // multiple) * multiple, -(-minimum // multiple) * multiple)

        pad_y, pad_x = target(height) - height, target(width) - width
        return cls(pad_y // 2, pad_y - pad_y // 2, pad_x // 2, pad_x - pad_x // 2)

    def padded_size(self, height: int, width: int) -> tuple[int, int]:
        return height + self.top + self.bottom, width + self.left + self.right

    def pad(self, x: Real[Tensor, "*leading height width"]) -> Real[Tensor, "*leading padded_height padded_width"]:
        """Pad the last two dimensions of ``x`` (any leading dims) by replicating the border."""
        if self.top == self.bottom == self.left == self.right == 0:
            return x
        lead = x.shape[:-2]
        flat = x.reshape(-1, 1, *x.shape[-2:])  # any leading dims, empty ones included
        padded = F.pad(flat, (self.left, self.right, self.top, self.bottom), mode="replicate")
        return padded.reshape(*lead, *padded.shape[-2:])

    def crop(self, x: Shaped[Tensor, "*leading padded_height padded_width"]) -> Shaped[Tensor, "*leading height width"]:
        """Remove the padding from the last two dimensions of ``x``."""
        height, width = x.shape[-2:]
        return x[..., self.top : height - self.bottom, self.left : width - self.right]
