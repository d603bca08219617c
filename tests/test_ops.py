"""Properties of the primitives in bidastereo.ops (each convention pinned by a test)."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.ops import (
    Padding,
    bilinear_sample,
    convex_upsample,
    coordinate_grid,
    local_correlation,
    resize,
    resize_flow,
    warp,
)

sizes = st.integers(min_value=2, max_value=24)
seeds = st.integers(min_value=0, max_value=2**31 - 1)


def random(seed: int, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def test_coordinate_grid_is_x_then_y():
    grid = coordinate_grid(2, 3)
    assert grid.shape == (2, 2, 3)
    assert grid[0].tolist() == [[0, 1, 2], [0, 1, 2]]  # x varies along columns
    assert grid[1].tolist() == [[0, 0, 0], [1, 1, 1]]  # y varies along rows


@settings(max_examples=50, deadline=None)
@given(height=sizes, width=sizes, channels=st.integers(1, 4), seed=seeds)
def test_zero_flow_warps_to_the_same_image(height, width, channels, seed):
    image = random(seed, 2, channels, height, width)
    warped = warp(image, torch.zeros(2, 2, height, width))
    assert warped.shape == image.shape
    torch.testing.assert_close(warped, image, atol=1e-5, rtol=0)


@settings(max_examples=50, deadline=None)
@given(height=sizes, width=sizes, dx=st.integers(-5, 5), dy=st.integers(-5, 5), seed=seeds)
def test_integer_flow_warps_to_the_shifted_image(height, width, dx, dy, seed):
    """Convention: out(p) = image(p + flow); outside the image the result is zero."""
    image = random(seed, 1, 2, height, width)
    flow = torch.tensor([float(dx), float(dy)]).view(1, 2, 1, 1).expand(1, 2, height, width)
    warped = warp(image, flow)
    expected = torch.zeros_like(image)
    ys, xs = slice(max(0, -dy), min(height, height - dy)), slice(max(0, -dx), min(width, width - dx))
    source_ys, source_xs = slice(ys.start + dy, ys.stop + dy), slice(xs.start + dx, xs.stop + dx)
    if ys.start < ys.stop and xs.start < xs.stop:
        expected[..., ys, xs] = image[..., source_ys, source_xs]
    torch.testing.assert_close(warped, expected, atol=1e-5, rtol=0)


def test_half_pixel_flow_interpolates_linearly():
    image = torch.arange(5.0).view(1, 1, 1, 5).expand(1, 1, 3, 5)
    warped = warp(image.contiguous(), torch.tensor([0.5, 0.0]).view(1, 2, 1, 1).expand(1, 2, 3, 5))
    torch.testing.assert_close(warped[0, 0, 1, :4], torch.tensor([0.5, 1.5, 2.5, 3.5]))


def test_bilinear_sample_is_finite_on_one_pixel_sides():
    """The authors' samplers divide by W - 1; ours stays finite on width- or height-1 levels."""
    image = torch.ones(1, 1, 1, 1)
    out = bilinear_sample(image, torch.zeros(1, 2, 3, 2))
    assert torch.isfinite(out).all() and out.shape == (1, 1, 2, 3)


@settings(max_examples=40, deadline=None)
@given(
    # At least 4 interior rows and columns for every window and shift (1x9: 16 columns are border).
    height=st.integers(8, 12),
    width=st.integers(20, 26),
    channels=st.integers(2, 8),
    window=st.sampled_from([(1, 9), (3, 3)]),
    data=st.data(),
    seed=seeds,
)
def test_local_correlation_peaks_at_the_shift(height, width, channels, window, data, seed):
    win_h, win_w = window
    dy = data.draw(st.integers(-(win_h // 2), win_h // 2), label="dy")
    dx = data.draw(st.integers(-(win_w // 2), win_w // 2), label="dx")
    right = random(seed, 1, channels, height, width)
    # left(p) = right(p + (dx, dy)): the correlation at offset (dx, dy) is the energy of right
    left = torch.roll(right, shifts=(-dy, -dx), dims=(2, 3))
    corr = local_correlation(left, right, window)
    assert corr.shape == (1, win_h * win_w, height, width)
    expected_channel = (dy + win_h // 2) * win_w + (dx + win_w // 2)
    interior = corr[..., win_h // 2 + abs(dy) : height - win_h // 2 - abs(dy), win_w // 2 + abs(dx) : width - win_w // 2 - abs(dx)]
    assert interior.shape[-2] >= 4 and interior.shape[-1] >= 4  # every example checks something
    # For unit-variance noise the matching offset has mean |right|^2 >> other offsets on average
    assert (interior.mean(dim=(0, 2, 3)).argmax().item()) == expected_channel


def test_local_correlation_is_the_channel_mean_of_products():
    left, right = random(1, 1, 4, 5, 11), random(2, 1, 4, 5, 11)
    corr = local_correlation(left, right, (3, 3))
    # offset (dy=1, dx=-1) -> channel 2 * 3 + 0 at an interior pixel (y=2, x=5)
    torch.testing.assert_close(corr[0, 6, 2, 5], (left[0, :, 2, 5] * right[0, :, 3, 4]).mean())
    # past the border the right map repeats its edge (replicate padding)
    torch.testing.assert_close(corr[0, 0, 0, 0], (left[0, :, 0, 0] * right[0, :, 0, 0]).mean())


@settings(max_examples=40, deadline=None)
@given(
    height=st.integers(3, 6),  # at least one cell away from the border (sides <= 2 have none)
    width=st.integers(3, 6),
    rate=st.sampled_from([2, 4, 8]),
    value=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    seed=seeds,
)
def test_convex_upsampling_of_a_constant_field_is_that_constant_times_the_rate(height, width, rate, value, seed):
    flow = torch.tensor(value, dtype=torch.float32).view(1, 2, 1, 1).expand(1, 2, height, width).contiguous()
    mask = 10 * random(seed, 1, 9 * rate * rate, height, width)
    up = convex_upsample(flow, mask, rate)
    assert up.shape == (1, 2, rate * height, rate * width)
    interior = up[..., rate:-rate, rate:-rate]  # border cells average in zero padding
    assert interior.numel() > 0
    expected = (rate * flow[:, :, :1, :1]).expand_as(interior)
    torch.testing.assert_close(interior, expected, atol=1e-3, rtol=1e-5)


def test_convex_upsampling_places_sub_cells_row_major():
    """Output pixel (rate*y + i, rate*x + j) is sub-cell (i, j): a mask picking neighbour k."""
    rate, height, width = 2, 3, 3
    flow = torch.arange(9.0).view(1, 1, 3, 3).repeat(1, 2, 1, 1)
    mask = torch.full((1, 9, rate, rate, height, width), -1e4)
    mask[:, 4] = 1e4  # every sub-cell takes the centre neighbour
    mask[:, 5, 0, 1] = 2e4  # except sub-cell (0, 1), which takes the right neighbour (k = 5)
    up = convex_upsample(flow, mask.view(1, -1, height, width), rate)
    assert up[0, 0, 2, 2].item() == rate * 4  # cell (1, 1), sub-cell (0, 0): centre value 4
    assert up[0, 0, 2, 3].item() == rate * 5  # sub-cell (0, 1): right neighbour of cell (1, 1)


@settings(max_examples=200, deadline=None)
@given(height=st.integers(1, 300), width=st.integers(1, 300), multiple=st.sampled_from([8, 32]), minimum=st.sampled_from([0, 128]))
def test_padding_then_cropping_is_the_identity(height, width, multiple, minimum):
    padding = Padding.for_size(height, width, multiple, minimum)
    padded_h, padded_w = padding.padded_size(height, width)
    assert padded_h % multiple == 0 and padded_w % multiple == 0
    assert padded_h >= max(height, minimum) and padded_w >= max(width, minimum)
    assert padded_h - height < multiple + max(minimum, 0) and padded_w - width < multiple + max(minimum, 0)
    assert padding.top == (padded_h - height) // 2 and padding.left == (padded_w - width) // 2
    image = torch.rand(2, 3, height, width)
    padded = padding.pad(image)
    assert padded.shape == (2, 3, padded_h, padded_w)
    assert torch.equal(padding.crop(padded), image)


def test_padding_replicates_the_border():
    padding = Padding.for_size(30, 30, 32)
    padded = padding.pad(torch.arange(900.0).view(1, 1, 30, 30))
    assert (padding.top, padding.bottom, padding.left, padding.right) == (1, 1, 1, 1)
    assert padded[0, 0, 0, 0].item() == 0.0 and padded[0, 0, -1, -1].item() == 899.0


def test_padding_works_on_three_dimensional_tensors():
    padding = Padding.for_size(5, 7, 32)
    image = torch.rand(3, 5, 7)
    assert padding.pad(image).shape == (3, 32, 32)
    assert torch.equal(padding.crop(padding.pad(image)), image)


def test_resize_flow_scales_values_and_keeps_corners():
    flow = torch.rand(1, 2, 8, 10)
    out = resize_flow(flow, (4, 5), 0.5)
    assert out.shape == (1, 2, 4, 5)
    torch.testing.assert_close(out[..., 0, 0], 0.5 * flow[..., 0, 0])  # align_corners=True
    torch.testing.assert_close(out[..., -1, -1], 0.5 * flow[..., -1, -1])
    assert resize(torch.rand(0, 2, 8, 10), (4, 5)).shape == (0, 2, 4, 5)
