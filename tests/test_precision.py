"""Reduced precision: what stays float32, the primitives' reduced-type paths, the errors, the cost.

fp32 is pinned by the golden tests elsewhere (unchanged by this feature); here bf16 is checked
against fp32 on the authors' reference weights and on the primitives, and every place the
network must keep float32 (coordinates, accumulators, the upsampling softmax) is checked.
"""

from __future__ import annotations

import json
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings

from bidastereo import InputError, RAFTFlow
from bidastereo.apps import cli
from bidastereo.network import RAFT
from bidastereo.network.raft import CorrelationPyramid
from bidastereo.ops import banded_correlation, bilinear_sample, convex_upsample, local_correlation
import bidastereo.precision as precision_module
from bidastereo.precision import CPU_BF16_ENV, PRECISIONS, arithmetic, autocast, check_precision, resolve_precision
from model_helpers import random_clip, tiny_config, tiny_model

CPU = torch.device("cpu")


# ----------------------------------------------------------------------------- the option
def test_precisions_and_the_devices_that_run_them():
    assert PRECISIONS == ("fp32", "bf16", "fp16")
    assert check_precision("fp32", CPU) == torch.float32
    assert check_precision("bf16", CPU) == torch.bfloat16
    with pytest.raises(InputError, match="'fp16' needs a CUDA or MPS device"):
        check_precision("fp16", CPU)
    with pytest.raises(InputError, match="precision must be one of fp32, bf16, fp16, got 'half'"):
        check_precision("half", CPU)


def test_auto_picks_bf16_only_where_the_device_has_bf16_arithmetic(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(precision_module, "cpu_has_bf16_arithmetic", lambda: True)
    assert resolve_precision("auto", CPU) == "bf16"
    monkeypatch.setattr(precision_module, "cpu_has_bf16_arithmetic", lambda: False)
    assert resolve_precision("auto", CPU) == "fp32"
    assert resolve_precision("auto", torch.device("meta")) == "fp32"
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (7, 5))
    assert resolve_precision("auto", torch.device("cuda")) == "fp32"
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (8, 0))
    assert resolve_precision("auto", torch.device("cuda")) == "bf16"
    assert resolve_precision("fp16", torch.device("cuda")) == "fp16"  # anything else as it is
    assert resolve_precision("half", CPU) == "half"  # for check_precision to refuse


def test_bf16_runs_fp32_on_a_cpu_without_bf16_arithmetic_and_says_so_once(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(precision_module, "cpu_has_bf16_arithmetic", lambda: False)
    monkeypatch.delenv(CPU_BF16_ENV, raising=False)
    precision_module._warn_bf16_runs_fp32.cache_clear()
    model = tiny_model()
    left, right = random_clip(frames=3, height=40, width=52)
    exact = model.predict(left, right, iters=2, window=3, flow="dis")
    with pytest.warns(RuntimeWarning, match="precision 'bf16' runs as 'fp32' on this CPU"):
        asked = model.predict(left, right, iters=2, window=3, flow="dis", precision="bf16")
    assert asked.settings["precision"] == "fp32"
    assert torch.equal(asked.disparity, exact.disparity)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: a second call is silent
        model.predict(left, right, iters=2, window=3, flow="dis", precision="bf16")
    for mode in ("float32", "native"):  # bf16's function, asked for
        monkeypatch.setenv(CPU_BF16_ENV, mode)
        assert resolve_precision("bf16", CPU) == "bf16"


def test_a_precision_the_device_cannot_run_fails_before_any_frame_is_read():
    model = tiny_model()

    def frames():
        raise AssertionError("a frame was read")
        yield

    with pytest.raises(InputError, match="fp16"):
        model.predict(frames(), frames(), precision="fp16")
    with pytest.raises(InputError, match="precision must be one of"):
        model.stream(frames(), frames(), precision="int8")


def test_bf16_output_is_float32_close_to_fp32_and_reported():
    model = tiny_model()
    left, right = random_clip(frames=4, height=40, width=52)
    exact = model.predict(left, right, iters=4, window=3, flow="dis")
    reduced = model.predict(left, right, iters=4, window=3, flow="dis", precision="bf16")
    assert reduced.disparity.dtype == torch.float32 and reduced.disparity.shape == exact.disparity.shape
    assert torch.isfinite(reduced.disparity).all()
    assert reduced.settings["precision"] == "bf16" and exact.settings["precision"] == "fp32"
    assert not torch.equal(reduced.disparity, exact.disparity)  # the option really changes the arithmetic
    # Measured on an Intel Xeon Skylake (AVX-512, no AVX-512 BF16), torch 2.13.0: max 0.018 px,
    # mean 0.0061 px (the disparity reaches 3.5 px); bounds about three times those.
    error = (reduced.disparity - exact.disparity).abs()
    assert error.max() < 0.05 and error.mean() < 0.02, (float(error.max()), float(error.mean()))


@pytest.mark.golden
@pytest.mark.slow
def test_bf16_on_the_reference_weights_stays_within_a_few_hundredths_of_a_pixel(reference_model, golden_video):
    """Measured on an AMD EPYC (AVX-512 BF16, no AMX), torch 2.13.0: max 0.031 px, mean 0.0054 px
    (official), 0.029 / 0.0052 (stream); docs/precision.md."""
    for schedule in ("official", "stream"):
        exact = reference_model.predict(golden_video["left"], golden_video["right"], iters=4, window=4, schedule=schedule)
        reduced = reference_model.predict(
            golden_video["left"], golden_video["right"], iters=4, window=4, schedule=schedule, precision="bf16"
        )
        error = (reduced.disparity - exact.disparity).abs()
        assert reduced.disparity.dtype == torch.float32
        assert error.max() < 0.1 and error.mean() < 0.02, (schedule, float(error.max()), float(error.mean()))


# ----------------------------------------------------------------------------- what stays float32
def test_the_cascade_accumulates_disparity_in_float32_under_autocast():
    model = tiny_model()
    network = model.network
    features = network.encode(torch.rand(4, 3, 64, 64) * 255)
    flows = torch.zeros(1, 2, 16, 16)
    with torch.inference_mode(), autocast("bf16", CPU):
        features = network.encode(torch.rand(4, 3, 64, 64) * 255)
        assert features.dtype == torch.bfloat16  # the convolutions did run in bf16
        output = network.refine(features[:2], features[2:], flows, flows, 2, 4, all_predictions=True)
    assert output.x_flow.dtype == torch.float32
    assert all(prediction.dtype == torch.float32 for prediction in output.predictions)


def test_raft_keeps_coordinates_and_its_volume_in_float32_under_autocast():
    torch.manual_seed(0)
    raft = RAFT(tiny_config().raft).eval()
    frames = torch.rand(3, 3, 128, 128) * 255
    with torch.inference_mode():
        exact = RAFTFlow(raft).compute(frames, [0, 1])
        with autocast("bf16", CPU):
            encoded = raft.encode(frames[:2])
            pyramid = raft.pyramid(encoded.features[:1].float().new_zeros(1, 16, 16, 16, 16).bfloat16())
            reduced = RAFTFlow(raft).compute(frames, [0, 1])
    assert all(level.dtype == torch.float32 for level in pyramid.levels)
    assert encoded.features.dtype == torch.bfloat16
    # Measured on an Intel Xeon Skylake (AVX-512, no AVX-512 BF16), torch 2.13.0: max 0.0015 px,
    # mean 0.0006 px (flows up to 0.2 px); bounds about three times those.
    for a, b in zip(exact, reduced):
        assert b.dtype == torch.float32 and b.shape == a.shape and torch.isfinite(b).all()
        error = (a - b).abs()
        assert error.max() < 0.005 and error.mean() < 0.002, (float(error.max()), float(error.mean()))


def test_convex_upsampling_takes_its_softmax_in_float32():
    generator = torch.Generator().manual_seed(0)
    flow = torch.randn(2, 2, 5, 7, generator=generator) * 30
    mask = (torch.randn(2, 9 * 16, 5, 7, generator=generator) * 4).bfloat16()
    upsampled = convex_upsample(flow, mask, 4)
    assert upsampled.dtype == torch.float32
    assert torch.equal(upsampled, convex_upsample(flow, mask.float(), 4))


def test_a_reduced_type_image_is_sampled_at_float32_coordinates():
    generator = torch.Generator().manual_seed(0)
    image = (torch.rand(1, 3, 9, 300, generator=generator) * 255).bfloat16()
    coords = torch.stack(torch.meshgrid(torch.arange(9.0), torch.arange(300.0), indexing="ij")[::-1], dim=-1)[None]
    coords = coords + 0.25  # a quarter pixel, which bf16 cannot hold at x = 300
    sampled = bilinear_sample(image, coords)
    assert sampled.dtype == torch.bfloat16
    assert torch.equal(sampled, bilinear_sample(image.float(), coords).bfloat16())


# ----------------------------------------------------------------------------- correlation
@settings(max_examples=25, deadline=None)
@given(
    channels=st.integers(1, 24),
    height=st.integers(1, 9),
    width=st.integers(1, 40),
    window=st.sampled_from([(1, 9), (3, 3), (1, 1), (5, 3)]),
    block=st.sampled_from([4, 16]),
)
def test_banded_correlation_equals_the_product_by_product_one(channels, height, width, window, block):
    generator = torch.Generator().manual_seed(channels * 1000 + height * 50 + width)
    left = torch.randn(2, channels, height, width, generator=generator)
    right = torch.randn(2, channels, height, width, generator=generator)
    expected = local_correlation(left, right, window)
    banded = banded_correlation(left, right, window, block=block)
    assert banded.shape == expected.shape
    torch.testing.assert_close(banded, expected, atol=1e-5, rtol=1e-5)


def test_a_shifted_image_correlates_best_at_its_shift_in_bf16():
    generator = torch.Generator().manual_seed(1)
    right = torch.randn(1, 32, 6, 40, generator=generator)
    left = torch.roll(right, shifts=-3, dims=-1)  # left(x) = right(x + 3): offset +3 of the 1x9 window
    correlation = local_correlation(left.bfloat16(), right.bfloat16(), (1, 9))
    assert correlation.dtype == torch.bfloat16
    assert (correlation[..., :36].float().argmax(dim=1) == 4 + 3).all()


def test_reduced_type_correlation_is_closer_to_float64_than_a_bf16_elementwise_mean():
    generator = torch.Generator().manual_seed(2)
    left, right = (torch.randn(2, 256, 8, 24, generator=generator) for _ in range(2))
    exact = local_correlation(left.double(), right.double(), (1, 9))
    reduced = local_correlation(left.bfloat16(), right.bfloat16(), (1, 9)).double()
    # bf16 inputs round to 3 significant digits; the sums of their products are exact to float32
    inputs_rounded = local_correlation(left.bfloat16().double(), right.bfloat16().double(), (1, 9))
    assert (reduced - inputs_rounded).abs().max() < 4e-3 * inputs_rounded.abs().max()
    assert (reduced - exact).abs().max() < 0.05 * exact.abs().max()


def test_fp16_correlations_stay_finite_where_their_plain_sums_pass_the_fp16_range():
    """Features of 16 in each of 256 channels: a plain fp16 sum of their products is 65536, past
    fp16's largest value (65504); the shipped compact model's largest feature is 12.6 on its test
    clip (measured, its 128 channels summing to at most 1208)."""
    generator = torch.Generator().manual_seed(0)
    left = 16 + torch.rand(1, 256, 3, 20, generator=generator)
    right = 16 + torch.rand(1, 256, 3, 20, generator=generator)
    assert torch.isinf((left.half() * right.half()).sum(1, dtype=torch.float16)).all()  # what the plain sum gives
    expected = local_correlation(left, right, (1, 9))
    reduced = local_correlation(left.half(), right.half(), (1, 9))
    assert torch.isfinite(reduced).all()
    torch.testing.assert_close(reduced.float(), expected, rtol=2e-3, atol=0)
    volume = CorrelationPyramid.volume(left.half(), right.half())
    assert torch.isfinite(volume).all()
    torch.testing.assert_close(volume.float(), CorrelationPyramid.volume(left, right), rtol=2e-3, atol=0)


# ----------------------------------------------------------------------------- RAFT at a lower resolution
def test_raft_at_half_resolution_returns_quarter_grid_flows():
    torch.manual_seed(0)
    raft = RAFT(tiny_config().raft).eval()
    frames = torch.rand(3, 3, 256, 320) * 255
    full = RAFTFlow(raft)
    half = RAFTFlow(raft, scale=0.5)
    assert half._resized(frames).shape[-2:] == (128, 160)
    assert full._resized(frames) is frames
    assert RAFTFlow(raft, scale=0.25)._resized(frames).shape[-2:] == (128, 128)  # never below 128 px
    forward, backward = half.compute(frames, [0, 1])
    assert forward.shape == backward.shape == (2, 2, 64, 80)
    assert forward.dtype == torch.float32 and torch.isfinite(forward).all()
    for scale in (0.0, 1.5, -1):
        with pytest.raises(ValueError, match="scale must be in"):
            RAFTFlow(raft, scale=scale)


def test_raft_flows_of_a_translation_keep_their_size_at_half_resolution():
    """Per-axis rescaling: a flow of the small grid becomes pixels of the quarter grid."""
    from bidastereo.flow.raft import _to_quarter_grid

    flows = torch.ones(1, 2, 96, 160)  # (1, 1) px on a 96x160 grid...
    quarter = _to_quarter_grid(flows, (64, 80))  # ...is (0.5, 2/3) px on the 64x80 grid
    torch.testing.assert_close(quarter[0, 0], torch.full((64, 80), 0.5))
    torch.testing.assert_close(quarter[0, 1], torch.full((64, 80), 64 / 96))


# ----------------------------------------------------------------------------- GPUs, shown on the CPU
CUDA = torch.device("cuda:0")


def test_bf16_needs_compute_capability_8_on_the_gpu_asked_for(monkeypatch: pytest.MonkeyPatch):
    """A T4 or V100 (7.x) only emulates bf16; the check reads the requested GPU, not the current one."""
    capabilities = {0: (7, 5), 1: (8, 6)}
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device: capabilities[torch.device(device).index])
    assert check_precision("bf16", torch.device("cuda:1")) == torch.bfloat16
    with pytest.raises(InputError, match=r"'bf16' needs a GPU of compute capability 8.0 or more .*cuda:0 has 7.5"):
        check_precision("bf16", torch.device("cuda:0"))
    assert check_precision("fp16", torch.device("cuda:0")) == torch.float16


def tf32_flags() -> tuple[object, ...]:
    """The flags that decide TF32 for cuDNN convolutions and cuBLAS products (PyTorch's new API
    where it has one)."""
    if hasattr(torch.backends.cudnn, "conv"):
        return torch.backends.cudnn.conv.fp32_precision, torch.backends.cuda.matmul.fp32_precision
    return torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32


def test_fp32_on_cuda_computes_without_tf32_unless_allowed_and_restores_the_flags():
    """Setting the flags needs no GPU: the test reads them inside and after the context."""
    before = tf32_flags()
    assert before[0] in ("tf32", True)  # PyTorch's default: TF32 convolutions
    with arithmetic("fp32", CUDA):
        assert tf32_flags() in (("ieee", "ieee"), (False, False))
    assert tf32_flags() == before
    with pytest.raises(KeyboardInterrupt), arithmetic("fp32", CUDA):
        raise KeyboardInterrupt
    assert tf32_flags() == before
    for device, allow in ((CUDA, True), (CPU, False)):
        with arithmetic("fp32", device, allow_tf32=allow):
            assert tf32_flags() == before


@pytest.mark.filterwarnings("ignore:CUDA is not available:UserWarning")
def test_reduced_precision_on_cuda_sums_its_products_in_float32(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device: (8, 0))
    matmul = torch.backends.cuda.matmul
    before = (matmul.allow_fp16_reduced_precision_reduction, matmul.allow_bf16_reduced_precision_reduction)
    assert before == (True, True)  # PyTorch's default: reduced-precision reductions allowed
    with arithmetic("fp16", CUDA):
        assert not matmul.allow_fp16_reduced_precision_reduction
    with arithmetic("bf16", CUDA):
        assert not matmul.allow_bf16_reduced_precision_reduction
    assert (matmul.allow_fp16_reduced_precision_reduction, matmul.allow_bf16_reduced_precision_reduction) == before


def test_predict_runs_its_windows_in_the_calls_arithmetic(monkeypatch: pytest.MonkeyPatch):
    from bidastereo.inference import streaming

    calls = []

    def recorded(precision, device, *, allow_tf32=False):
        calls.append((precision, device.type, allow_tf32))
        return arithmetic(precision, device, allow_tf32=allow_tf32)

    monkeypatch.setattr(streaming, "arithmetic", recorded)
    left, right = random_clip(frames=3, height=40, width=48)
    result = tiny_model().predict(left, right, iters=2, window=3, flow="dis", allow_tf32=True)
    assert calls == [("fp32", "cpu", True)] and result.settings["allow_tf32"] is True
    assert tiny_model().predict(left, right, iters=2, window=3, flow="dis").settings["allow_tf32"] is False


def test_channels_last_3d_is_used_for_the_cpus_reduced_types_only():
    """Tuned for oneDNN; the meta device stands in for a GPU."""
    from bidastereo.network.update import SeparableConvGRU3D

    def channels_last(device: str, dtype: torch.dtype) -> bool:
        """Whether the GRU's convolutions get channels-last inputs."""
        gru = SeparableConvGRU3D(4, 4, wide_kernel=3, kernel=3).to(device, dtype)
        seen = []
        gru.convz1[0].register_forward_pre_hook(  # the first: it reads the layout the GRU was given
            lambda module, inputs: seen.append(inputs[0].is_contiguous(memory_format=torch.channels_last_3d))
        )
        hidden, x = torch.rand(2, 1, 4, 3, 5, 6, dtype=dtype, device=device)
        gru(hidden, x)
        return seen[0]

    assert channels_last("cpu", torch.bfloat16)
    assert not channels_last("cpu", torch.float32)
    assert not channels_last("meta", torch.bfloat16)


# ----------------------------------------------------------------------------- the command line
def test_cli_precision_bf16_is_recorded_and_fp16_on_cpu_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    from bidastereo.io import write_rgb_png

    left, right = random_clip(frames=3, height=40, width=48)
    for side, frames in (("left", left), ("right", right)):
        (tmp_path / side).mkdir()
        for index, frame in enumerate(frames):
            write_rgb_png(tmp_path / side / f"{index:04d}.png", frame.permute(1, 2, 0).numpy())
    common = [str(tmp_path / "left"), str(tmp_path / "right"), "--checkpoint", "bidastereo-compact", "--iters", "2",
              "--window", "2"]
    assert cli.main(["predict", *common, "--out", str(tmp_path / "fp16"), "--precision", "fp16"]) == 2
    assert "'fp16' needs a CUDA or MPS device" in capsys.readouterr().err
    assert not (tmp_path / "fp16").exists()
    assert cli.main(["predict", *common, "--out", str(tmp_path / "bf16"), "--precision", "bf16"]) == 0
    settings_used = json.loads((tmp_path / "bf16" / "predict.json").read_text())
    assert settings_used["precision"] == "bf16"
    disparity = np.load(tmp_path / "bf16" / "disparity" / "0000.npy")
    assert disparity.dtype == np.float32 and np.isfinite(disparity).all()
