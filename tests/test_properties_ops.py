"""Contract properties of the ops primitives over sizes (1-pixel sides included), batch sizes and
dtypes: each batch item is computed on its own, float64 agrees with float32 and stays float64,
and the conventions hold exactly where they can (integer sampling positions, one-hot masks)."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.ops import Padding, bilinear_sample, convex_upsample, local_correlation, resize, resize_flow, warp

SIDES = st.integers(1, 12)
BATCHES = st.integers(1, 3)
FLOATS = st.sampled_from([torch.float32, torch.float64])
SEEDS = st.integers(0, 2**31 - 1)


def random(seed: int, *shape: int, dtype: torch.dtype = torch.float32, scale: float = 1.0) -> torch.Tensor:
    return scale * torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)


def assert_batch_items_independent(function, *batched: torch.Tensor) -> torch.Tensor:
    """``function`` of a batch equals ``function`` of each item alone; returns the batched result."""
    result = function(*batched)
    for index in range(len(batched[0])):
        alone = function(*(x[index : index + 1] for x in batched))
        torch.testing.assert_close(result[index : index + 1], alone, atol=1e-6, rtol=1e-6)
    return result


def assert_float64_agrees(function, *inputs: torch.Tensor) -> None:
    """float64 inputs give a float64 result close to the float32 one."""
    single = function(*(x.float() for x in inputs))
    double = function(*(x.double() for x in inputs))
    assert single.dtype == torch.float32 and double.dtype == torch.float64
    torch.testing.assert_close(double.float(), single, atol=1e-4, rtol=1e-4)


@settings(max_examples=30, deadline=None)
@given(batch=BATCHES, channels=st.integers(1, 3), height=SIDES, width=SIDES, dtype=FLOATS, seed=SEEDS)
def test_warp_contract(batch, channels, height, width, dtype, seed):
    image = random(seed, batch, channels, height, width, dtype=dtype)
    flow = random(seed + 1, batch, 2, height, width, dtype=dtype, scale=3.0)
    out = assert_batch_items_independent(warp, image, flow)
    assert out.shape == image.shape and out.dtype == dtype and torch.isfinite(out).all()
    assert_float64_agrees(warp, image, flow)
    if height > 1 and width > 1:  # (on a 1-pixel side every position samples that pixel)
        # Samples from outside the image are zero: push every pixel past the bottom-right corner.
        assert torch.equal(warp(image, torch.full_like(flow, 2.0 * max(height, width))), torch.zeros_like(image))


@settings(max_examples=30, deadline=None)
@given(
    batch=BATCHES, channels=st.integers(1, 3), height=SIDES, width=SIDES,
    out_height=SIDES, out_width=SIDES, dtype=FLOATS, seed=SEEDS,
)
def test_bilinear_sample_reads_pixel_centres_exactly(batch, channels, height, width, out_height, out_width, dtype, seed):
    image = random(seed, batch, channels, height, width, dtype=dtype)
    generator = torch.Generator().manual_seed(seed)
    xs = torch.randint(0, width, (batch, out_height, out_width), generator=generator)
    ys = torch.randint(0, height, (batch, out_height, out_width), generator=generator)
    coords = torch.stack((xs, ys), dim=-1).to(dtype)
    sampled = assert_batch_items_independent(bilinear_sample, image, coords)
    assert sampled.shape == (batch, channels, out_height, out_width) and sampled.dtype == dtype
    expected = torch.stack([image[b][:, ys[b], xs[b]] for b in range(batch)])
    torch.testing.assert_close(sampled, expected, atol=1e-6, rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    batch=BATCHES, channels=st.integers(1, 4), height=SIDES, width=SIDES,
    window=st.sampled_from([(1, 9), (3, 3), (1, 1)]), dtype=FLOATS, seed=SEEDS,
)
def test_local_correlation_contract(batch, channels, height, width, window, dtype, seed):
    left = random(seed, batch, channels, height, width, dtype=dtype)
    right = random(seed + 1, batch, channels, height, width, dtype=dtype)
    corr = assert_batch_items_independent(lambda a, b: local_correlation(a, b, window), left, right)
    assert corr.shape == (batch, window[0] * window[1], height, width) and corr.dtype == dtype
    assert_float64_agrees(lambda a, b: local_correlation(a, b, window), left, right)
    centre = (window[0] // 2) * window[1] + window[1] // 2  # offset (0, 0)
    torch.testing.assert_close(corr[:, centre], (left * right).mean(dim=1), atol=1e-6, rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(batch=BATCHES, height=SIDES, width=SIDES, rate=st.sampled_from([1, 2, 4]), dtype=FLOATS, seed=SEEDS)
def test_convex_upsampling_with_a_one_hot_centre_mask_repeats_each_cell(batch, height, width, rate, dtype, seed):
    flow = random(seed, batch, 2, height, width, dtype=dtype, scale=5.0)
    logits = torch.full((batch, 9, rate * rate, height, width), -1e4, dtype=dtype)
    logits[:, 4] = 1e4  # all the weight on neighbour 4, the cell itself
    mask = logits.view(batch, 9 * rate * rate, height, width)
    up = assert_batch_items_independent(lambda f, m: convex_upsample(f, m, rate), flow, mask)
    assert up.shape == (batch, 2, rate * height, rate * width) and up.dtype == dtype
    expected = rate * flow.repeat_interleave(rate, dim=2).repeat_interleave(rate, dim=3)
    torch.testing.assert_close(up, expected, atol=1e-5, rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    batch=st.integers(0, 3), channels=st.integers(1, 3), height=SIDES, width=SIDES,
    size=st.tuples(SIDES, SIDES), scale=st.floats(-4, 4), dtype=FLOATS, seed=SEEDS,
)
def test_resize_contract(batch, channels, height, width, size, scale, dtype, seed):
    field = random(seed, batch, 2, height, width, dtype=dtype)
    resized = resize(field, size)
    assert resized.shape == (batch, 2, *size) and resized.dtype == dtype
    torch.testing.assert_close(resize(field, (height, width)), field, atol=1e-6, rtol=0)  # same size: unchanged
    torch.testing.assert_close(resize_flow(field, size, scale), scale * resized, atol=1e-6, rtol=1e-6)
    if batch and height > 1 and width > 1 and size[0] > 1 and size[1] > 1:
        corners = (..., [0, 0, -1, -1], [0, -1, 0, -1])  # align_corners=True keeps the corner samples
        torch.testing.assert_close(resized[corners], field[corners], atol=1e-5, rtol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    leading=st.lists(st.integers(0, 2), max_size=2), height=SIDES, width=SIDES,
    multiple=st.sampled_from([1, 8, 32]), minimum=st.sampled_from([0, 16]),
    dtype=st.sampled_from([torch.uint8, torch.int64, torch.float32, torch.float64]), seed=SEEDS,
)
def test_padding_replicates_the_border_and_crop_undoes_it(leading, height, width, multiple, minimum, dtype, seed):
    padding = Padding.for_size(height, width, multiple, minimum)
    x = torch.randint(0, 200, (*leading, height, width), generator=torch.Generator().manual_seed(seed)).to(dtype)
    padded = padding.pad(x)
    padded_size = padding.padded_size(height, width)
    assert padded.shape == (*leading, *padded_size) and padded.dtype == dtype
    assert padded_size[0] % multiple == 0 and padded_size[1] % multiple == 0 and min(padded_size) >= minimum
    assert torch.equal(padding.crop(padded), x)
    rows = torch.arange(padded_size[0]).sub(padding.top).clamp(0, height - 1)  # replicate: nearest edge pixel
    columns = torch.arange(padded_size[1]).sub(padding.left).clamp(0, width - 1)
    assert torch.equal(padded, x[..., rows[:, None], columns[None, :]])

