"""Tests of the DIS flow backend: accuracy on exactly shifted textures, direction, contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from bidastereo.errors import InputError, ShapeError
from bidastereo.flow.base import FlowBackend, check_flow_output
from bidastereo.flow.dis import DISFlow

HEIGHT, WIDTH = 128, 160
MARGIN = 4  # 1/4-resolution pixels left out at each border (16 full-resolution pixels)
# Mean end-point errors allowed, in 1/4-resolution pixels: about three times those measured (DIS
# "medium", OpenCV's, on an Intel Xeon Skylake; it is deterministic). A zero flow scores 0.36 to
# 0.91 on these shifts, so a bound near it would pass a backend that computes nothing.
MAX_MEAN_EPE = {1.0: 0.04, 0.5: 0.15}  # translations, by working scale: measured at most 0.013 and 0.054
MAX_MEAN_EPE_TWO_LAYERS = 0.2  # measured 0.085 (backward) and 0.070 (forward): motion boundaries


def textured_image(seed: int, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """Periodic smoothed colour noise ``[3, H, W]`` spanning ``[20, 235]``."""
    noise = np.random.default_rng(seed).standard_normal((3, height, width))
    frequency_y = np.fft.fftfreq(height)[:, None]
    frequency_x = np.fft.fftfreq(width)[None, :]
    smoothing = np.exp(-2 * (np.pi * 2.0) ** 2 * (frequency_y**2 + frequency_x**2))  # Gaussian, sigma 2 px
    image = np.fft.ifft2(np.fft.fft2(noise) * smoothing).real
    image = (image - image.min()) / (image.max() - image.min())
    return 20 + 215 * image


def shifted(image: np.ndarray, shift_x: float, shift_y: float) -> np.ndarray:
    """Exact periodic sub-pixel translation by the Fourier shift theorem: ``out(x) = image(x - shift)``."""
    height, width = image.shape[-2:]
    phase = np.exp(
        -2j * np.pi * (np.fft.fftfreq(height)[:, None] * shift_y + np.fft.fftfreq(width)[None, :] * shift_x)
    )
    return np.fft.ifft2(np.fft.fft2(image) * phase).real


def rectangle_coverage(top: float, bottom: float, left: float, right: float) -> np.ndarray:
    """Fraction of each pixel (unit square around its centre) covered by the rectangle, ``[H, W]``."""
    rows = np.arange(HEIGHT, dtype=np.float64)
    columns = np.arange(WIDTH, dtype=np.float64)
    row_coverage = np.clip(np.minimum(rows + 0.5, bottom) - np.maximum(rows - 0.5, top), 0, 1)
    column_coverage = np.clip(np.minimum(columns + 0.5, right) - np.maximum(columns - 0.5, left), 0, 1)
    return row_coverage[:, None] * column_coverage[None, :]


def quarter(flow: np.ndarray) -> Tensor:
    """Full-resolution ``[2, H, W]`` pixels -> the contract's 1/4-resolution units (spec section 1)."""
    full = torch.from_numpy(flow).float()[None]
    return 0.25 * F.interpolate(full, size=(HEIGHT // 4, WIDTH // 4), mode="bilinear", align_corners=True)[0]


def mean_end_point_error(estimate: Tensor, truth: Tensor) -> float:
    """Mean Euclidean error of ``[2, h, w]`` flows over the interior."""
    error = torch.linalg.norm(estimate - truth, dim=0)
    return float(error[MARGIN:-MARGIN, MARGIN:-MARGIN].mean())


def as_frames(*images: np.ndarray) -> Tensor:
    """``[3, H, W]`` float images -> a ``[T, 3, H, W]`` float32 frames tensor."""
    return torch.from_numpy(np.stack(images)).float()


def constant_flow(shift_x: float, shift_y: float) -> np.ndarray:
    """A full-resolution ``[2, H, W]`` flow of one translation."""
    return np.broadcast_to(np.array([shift_x, shift_y])[:, None, None], (2, HEIGHT, WIDTH)).copy()


@pytest.mark.parametrize("working_scale", [1.0, 0.5])
@pytest.mark.parametrize("shift", [(2.5, 0.0), (-1.25, 0.75), (0.4, -3.6)])
def test_translation_is_recovered_in_both_directions(shift: tuple[float, float], working_scale: float) -> None:
    # Frame 1 is frame 0 with its content moved by `shift`: R0(x) = R1(x + shift), so the
    # backward flow (frame 0 -> 1) is +shift and the forward flow (frame 1 -> 0) is -shift.
    image = textured_image(seed=1)
    frames = as_frames(image, shifted(image, *shift))
    forward, backward = DISFlow(working_scale=working_scale).compute(frames, [0])
    assert mean_end_point_error(backward[0], quarter(constant_flow(*shift))) < MAX_MEAN_EPE[working_scale]
    assert mean_end_point_error(forward[0], quarter(constant_flow(-shift[0], -shift[1]))) < MAX_MEAN_EPE[working_scale]


def test_two_layer_scene_is_recovered_in_both_directions() -> None:
    background_shift = (2.25, -1.0)
    foreground_shift = (-3.5, 1.5)
    box = (40.0, 88.0, 50.0, 110.0)  # top, bottom, left, right
    background = textured_image(seed=2)
    foreground = textured_image(seed=3)
    mask_first = rectangle_coverage(*box)
    top, bottom, left, right = box
    shift_x, shift_y = foreground_shift
    mask_second = rectangle_coverage(top + shift_y, bottom + shift_y, left + shift_x, right + shift_x)
    first = background * (1 - mask_first) + foreground * mask_first
    second = (
        shifted(background, *background_shift) * (1 - mask_second)
        + shifted(foreground, *foreground_shift) * mask_second
    )
    # Truth: each pixel of frame 0 moves with its layer (backward), each pixel of frame 1 back (forward).
    truth_backward = np.where(mask_first > 0.5, constant_flow(*foreground_shift), constant_flow(*background_shift))
    truth_forward = -np.where(mask_second > 0.5, constant_flow(*foreground_shift), constant_flow(*background_shift))

    forward, backward = DISFlow().compute(as_frames(first, second), [0])

    assert mean_end_point_error(backward[0], quarter(truth_backward)) < MAX_MEAN_EPE_TWO_LAYERS
    assert mean_end_point_error(forward[0], quarter(truth_forward)) < MAX_MEAN_EPE_TWO_LAYERS


def test_output_satisfies_the_contract() -> None:
    image = textured_image(seed=4)
    frames = as_frames(image, shifted(image, 1.0, 0.5), shifted(image, 2.0, 1.0))
    backend = DISFlow(preset="fast")
    assert isinstance(backend, FlowBackend)
    result = backend.compute(frames, [1, 0], frame_ids=[5, 6, 7])
    forward, backward = check_flow_output(backend, result, 2, HEIGHT, WIDTH, frames.device)
    for flow in (forward, backward):
        assert flow.shape == (2, 2, HEIGHT // 4, WIDTH // 4)
        assert flow.dtype == torch.float32
        assert flow.device == frames.device
        assert bool(torch.isfinite(flow).all())


def test_pairs_subset_and_order_are_respected() -> None:
    image = textured_image(seed=5)
    shifts = [(1.0, 0.0), (-2.0, 0.0), (0.0, 3.0)]  # motion of pairs 0, 1, 2
    positions = np.cumsum([(0.0, 0.0)] + shifts, axis=0)
    frames = as_frames(*(shifted(image, x, y) for x, y in positions))
    backend = DISFlow()

    forward, backward = backend.compute(frames, [2, 0])

    assert forward.shape[0] == backward.shape[0] == 2
    for k, pair in enumerate([2, 0]):
        expected = torch.tensor(shifts[pair], dtype=torch.float32) / 4
        interior = (slice(None), slice(MARGIN, -MARGIN), slice(MARGIN, -MARGIN))
        torch.testing.assert_close(backward[k][interior].mean(dim=(1, 2)), expected, atol=0.05, rtol=0)
        torch.testing.assert_close(forward[k][interior].mean(dim=(1, 2)), -expected, atol=0.05, rtol=0)
        single_forward, single_backward = backend.compute(frames, [pair])
        torch.testing.assert_close(backward[k], single_backward[0])
        torch.testing.assert_close(forward[k], single_forward[0])


def test_single_frame_without_pairs_gives_empty_flows() -> None:
    frames = as_frames(textured_image(seed=6))
    backend = DISFlow()
    forward, backward = check_flow_output(backend, backend.compute(frames, []), 0, HEIGHT, WIDTH, frames.device)
    assert forward.shape == backward.shape == (0, 2, HEIGHT // 4, WIDTH // 4)
    assert forward.dtype == backward.dtype == torch.float32


def test_small_frames_at_a_small_working_scale_are_accepted() -> None:
    image = textured_image(seed=7, height=32, width=32)
    frames = as_frames(image, shifted(image, 1.0, 0.0))
    backend = DISFlow(working_scale=0.25)
    check_flow_output(backend, backend.compute(frames, [0]), 1, 32, 32, frames.device)


def test_no_state_is_kept_between_calls() -> None:
    """The same frame ids with other pixels (another video) give that video's flow."""
    image = textured_image(seed=8)
    backend = DISFlow()
    backend.compute(as_frames(image, shifted(image, 2.0, 0.0)), [0], frame_ids=[3, 4])
    _, backward = backend.compute(as_frames(image, image), [0], frame_ids=[3, 4])
    assert float(backward.abs().max()) < 0.05


@pytest.mark.parametrize(
    "options",
    [
        {"preset": "slow"},
        {"working_scale": 0.0},
        {"working_scale": 1.5},
        {"finest_scale": -1},
        {"variational_refinement_iterations": -2},
    ],
)
def test_invalid_options_are_refused(options: dict[str, object]) -> None:
    with pytest.raises(InputError):
        DISFlow(**options)


@pytest.mark.outside_annotations
def test_invalid_arguments_are_refused() -> None:
    frames = as_frames(textured_image(seed=11), textured_image(seed=12))
    backend = DISFlow()
    with pytest.raises(ShapeError, match=r"\[T, 3, H, W\]"):
        backend.compute(frames[:, :1], [0])
    with pytest.raises(InputError, match="pair indices"):
        backend.compute(frames, [1])
    with pytest.raises(InputError, match="pair indices"):
        backend.compute(frames, [-1])
    with pytest.raises(InputError, match="frame_ids"):
        backend.compute(frames, [0], frame_ids=[0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_flows_are_returned_on_the_frames_device() -> None:
    image = textured_image(seed=13)
    frames = as_frames(image, shifted(image, 1.0, 0.0)).cuda()
    backend = DISFlow()
    check_flow_output(backend, backend.compute(frames, [0]), 1, HEIGHT, WIDTH, frames.device)
