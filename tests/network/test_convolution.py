"""bf16 convolutions through float32 kernels (bidastereo.network.convolution).

The float32 route must be bf16's function up to the order of float32 sums, must be taken only
where it is asked for (CPU bf16 autocast, by default on a CPU without bf16 arithmetic), and must
leave fp32 ``nn.Conv2d`` exactly and ``nn.Conv3d`` to float32 rounding (its 2D formulation).
"""

from __future__ import annotations

import hypothesis.strategies as st
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from model_helpers import random_clip, tiny_model

from bidastereo import InputError
from bidastereo.network import convolution
from bidastereo.network.convolution import Conv2d, Conv3d, conv3d_as_2d, faster_as_2d
from bidastereo.network.update import DisparityHead3D, SeparableConvGRU3D
from bidastereo.precision import CPU_BF16_ENV, cpu_has_bf16_arithmetic, emulates_bf16

#: One bf16 step: a float32 sum in another order lands at most on the neighbouring bf16 value.
BF16_STEP = 2.0**-7

KERNELS = [((1, 1, 15), (0, 0, 7)), ((1, 1, 5), (0, 0, 2)), ((5, 1, 1), (2, 0, 0)), ((1, 5, 1), (0, 2, 0)), ((3, 3, 3), (1, 1, 1))]


@settings(max_examples=40, deadline=None)
@given(
    kernel=st.sampled_from(KERNELS + [((3, 1, 3), (1, 0, 1)), ((2, 3, 3), (0, 1, 1)), ((3, 3, 3), (0, 0, 0))]),
    batch=st.integers(1, 2),
    channels=st.integers(1, 5),
    out_channels=st.integers(1, 4),
    frames=st.integers(1, 6),
    height=st.integers(1, 7),
    width=st.integers(1, 9),
    bias=st.booleans(),
)
def test_conv3d_as_2d_is_conv3d(kernel, batch, channels, out_channels, frames, height, width, bias):
    (kt, kh, kw), padding = kernel
    if frames + 2 * padding[0] < kt or height + 2 * padding[1] < kh or width + 2 * padding[2] < kw:
        return  # no output: F.conv3d refuses such inputs too
    generator = torch.Generator().manual_seed(frames * 100 + height * 10 + width)
    x = torch.randn(batch, channels, frames, height, width, dtype=torch.float64, generator=generator)
    weight = torch.randn(out_channels, channels, kt, kh, kw, dtype=torch.float64, generator=generator)
    b = torch.randn(out_channels, dtype=torch.float64, generator=generator) if bias else None
    expected = F.conv3d(x, weight, b, padding=padding)
    result = conv3d_as_2d(x, weight, b, padding)
    assert result.shape == expected.shape
    torch.testing.assert_close(result, expected, atol=1e-12, rtol=1e-12)


def _bf16_close(fast: torch.Tensor, native: torch.Tensor) -> None:
    assert fast.dtype == native.dtype == torch.bfloat16 and fast.shape == native.shape
    error = (fast.float() - native.float()).abs()
    bound = BF16_STEP * native.float().abs() + 1e-4  # sums near zero lose their relative precision
    assert (error <= bound).all(), float((error - bound).max())
    assert (fast != native).float().mean() < 0.02  # differences are rare, not systematic


@pytest.mark.parametrize("kernel", KERNELS)
def test_float32_kernels_compute_bf16s_convolution(monkeypatch: pytest.MonkeyPatch, kernel):
    torch.manual_seed(0)
    size, padding = kernel
    conv = Conv3d(16, 8, size, padding=padding)
    x = torch.randn(1, 16, 5, 12, 14)
    results = {}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for mode in ("native", "float32"):
            monkeypatch.setenv(CPU_BF16_ENV, mode)
            results[mode] = conv(x)
    _bf16_close(results["float32"], results["native"])


def test_float32_kernels_compute_bf16s_2d_convolution_and_its_gradient(monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    conv = Conv2d(6, 8, 3, padding=1, stride=2)
    x = torch.randn(2, 6, 17, 19, requires_grad=True)
    results, grads = {}, {}
    for mode in ("native", "float32"):
        monkeypatch.setenv(CPU_BF16_ENV, mode)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            results[mode] = conv(x)
        (grads[mode],) = torch.autograd.grad(results[mode].float().square().sum(), x)
    _bf16_close(results["float32"], results["native"])
    torch.testing.assert_close(grads["float32"], grads["native"], atol=0.05, rtol=0.02)  # trains alike


def test_fp32_convolutions_equal_the_plain_ones_to_rounding(monkeypatch: pytest.MonkeyPatch):
    """Outside autocast, Conv2d is nn.Conv2d bit for bit; Conv3d takes the 2D formulation exactly
    where faster_as_2d says (the same sums in another order), whatever the bf16 setting."""
    monkeypatch.setenv(CPU_BF16_ENV, "float32")
    torch.manual_seed(0)
    taken = []
    monkeypatch.setattr(convolution, "conv3d_as_2d", lambda *args: taken.append(True) or conv3d_as_2d(*args))
    for shape in ((1, 16, 5, 12, 18), (1, 32, 10, 70, 12)):  # PyTorch's slow path and oneDNN's
        x = torch.randn(shape)
        for kernel, padding in KERNELS + [((1, 3, 3), (0, 1, 1)), ((3, 1, 1), (1, 0, 0)), ((1, 1, 7), (0, 0, 3))]:
            conv3 = Conv3d(shape[1], 8, kernel, padding=padding)
            taken.clear()
            result = conv3(x)
            assert taken == ([True] if faster_as_2d(kernel, shape) else []), (kernel, shape)
            expected = F.conv3d(x, conv3.weight, conv3.bias, padding=padding)
            torch.testing.assert_close(result, expected, atol=1e-5, rtol=1e-5)
    conv2 = Conv2d(16, 8, 3, padding=1)
    x = torch.randn(1, 16, 12, 18)
    assert torch.equal(conv2(x), F.conv2d(x, conv2.weight, conv2.bias, padding=1))


def test_the_2d_formulation_is_chosen_where_it_measured_faster():
    small, large = (1, 64, 10, 32, 40), (1, 64, 10, 64, 80)  # 20480 elements of B C T H: PyTorch's slow path
    assert all(faster_as_2d(kernel, small) for kernel in ((3, 3, 3), (1, 3, 3), (1, 5, 1), (1, 1, 5), (5, 1, 1)))
    assert faster_as_2d((1, 5, 5), small) is False  # wider than 3 both ways: oneDNN's path, plain
    assert faster_as_2d((5, 1, 1), large) and faster_as_2d((1, 1, 15), large)
    assert not any(faster_as_2d(kernel, large) for kernel in ((3, 3, 3), (1, 3, 3), (1, 5, 1), (1, 1, 5), (1, 1, 7)))
    assert not faster_as_2d((3, 3, 3), (2, 64, 10, 32, 40))  # a batch of clips: oneDNN's path


def test_the_float32_route_is_taken_where_asked_for_only(monkeypatch: pytest.MonkeyPatch):
    x = torch.zeros(1)
    monkeypatch.delenv(CPU_BF16_ENV, raising=False)
    assert not emulates_bf16(x)  # no autocast: plain fp32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert emulates_bf16(x) == (not cpu_has_bf16_arithmetic())  # "auto"
        monkeypatch.setenv(CPU_BF16_ENV, "native")
        assert not emulates_bf16(x)
        monkeypatch.setenv(CPU_BF16_ENV, "float32")
        assert emulates_bf16(x)
        assert not emulates_bf16(torch.zeros(1, device="meta"))  # CPUs only
        monkeypatch.setenv(CPU_BF16_ENV, "fast")
        with pytest.raises(InputError, match="BIDASTEREO_CPU_BF16 must be one of auto, native, float32, got 'fast'"):
            emulates_bf16(x)
    with torch.autocast("cpu", dtype=torch.float16):
        monkeypatch.setenv(CPU_BF16_ENV, "float32")
        assert not emulates_bf16(x)  # fp16 is not bf16


def test_the_gru_keeps_the_default_layout_on_the_float32_route(monkeypatch: pytest.MonkeyPatch):
    """Channels-last pays for oneDNN's bf16 3D kernels; the float32 route's views need the default layout."""
    gru = SeparableConvGRU3D(4, 4, wide_kernel=3, kernel=3)
    seen = []
    gru.convz1[0].register_forward_pre_hook(
        lambda module, inputs: seen.append(inputs[0].is_contiguous(memory_format=torch.channels_last_3d))
    )
    hidden, x = torch.rand(2, 1, 4, 3, 5, 6)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for mode in ("native", "float32"):
            monkeypatch.setenv(CPU_BF16_ENV, mode)
            gru(hidden.bfloat16(), x.bfloat16())
    assert seen == [True, False]


def test_the_update_modules_agree_on_both_routes(monkeypatch: pytest.MonkeyPatch):
    torch.manual_seed(0)
    gru, head = SeparableConvGRU3D(8, 12, wide_kernel=7, kernel=5), DisparityHead3D(8, 16)
    hidden, x = torch.randn(1, 8, 5, 9, 11).tanh(), torch.randn(1, 12, 5, 9, 11)
    results = {}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for mode in ("native", "float32"):
            monkeypatch.setenv(CPU_BF16_ENV, mode)
            state = gru(hidden, x)
            results[mode] = (state.float(), head(state))
    # Differences of one bf16 step go through the gates' nonlinearities: close, not within one step.
    torch.testing.assert_close(results["float32"][0], results["native"][0], atol=0.02, rtol=0.02)
    assert results["float32"][1].shape == results["native"][1].shape == (1, 2, 5, 9, 11)


def test_bf16_predictions_agree_on_both_routes(monkeypatch: pytest.MonkeyPatch):
    """Both are bf16's function; they differ by rounding, well inside bf16's distance from fp32."""
    model = tiny_model()
    left, right = random_clip(frames=4, height=40, width=52)
    exact = model.predict(left, right, iters=4, window=3, flow="dis")
    runs = {}
    for mode in ("native", "float32"):
        monkeypatch.setenv(CPU_BF16_ENV, mode)
        runs[mode] = model.predict(left, right, iters=4, window=3, flow="dis", precision="bf16").disparity
    # Measured on an Intel Xeon Skylake, torch 2.13.0: the routes 0.0038 px apart at most (mean
    # 0.00076), each 0.018 px from fp32 at most (mean 0.0061); the disparity reaches 3.5 px.
    between = (runs["float32"] - runs["native"]).abs()
    from_fp32 = (runs["float32"] - exact.disparity).abs()
    assert from_fp32.max() < 0.05 and from_fp32.mean() < 0.02, (float(from_fp32.max()), float(from_fp32.mean()))
    assert between.max() < 0.02 and between.mean() < 0.004, (float(between.max()), float(between.mean()))
