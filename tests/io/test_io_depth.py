"""disparity_to_depth: the formula, depth 0 where disparity <= 0, numpy and torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bidastereo.errors import InputError
from bidastereo.io import disparity_to_depth


def test_depth_formula_and_zero_where_invalid_numpy() -> None:
    disparity = np.array([[10.0, 50.0, 0.0], [-2.0, np.nan, np.inf]], dtype=np.float32)
    depth = disparity_to_depth(disparity, focal_px=500.0, baseline=0.1)
    assert isinstance(depth, np.ndarray) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, [[5.0, 1.0, 0.0], [0.0, 0.0, 0.0]], rtol=1e-6)
    assert np.array_equal(depth > 0, np.isfinite(disparity) & (disparity > 0))


def test_depth_with_torch_keeps_type_and_dtype() -> None:
    disparity = torch.tensor([[20.0, 0.0], [-1.0, 4.0]], dtype=torch.float64, requires_grad=True)
    depth = disparity_to_depth(disparity, focal_px=720.0, baseline=0.54)
    assert isinstance(depth, torch.Tensor) and depth.dtype == torch.float64
    expected = torch.tensor([[720 * 0.54 / 20, 0.0], [0.0, 720 * 0.54 / 4]], dtype=torch.float64)
    torch.testing.assert_close(depth, expected)
    depth.sum().backward()  # no inf/NaN gradients from the invalid pixels
    assert torch.isfinite(disparity.grad).all()


def test_integer_disparity_gives_float32() -> None:
    assert disparity_to_depth(np.array([[2, 0]]), 10.0, 1.0).dtype == np.float32
    assert disparity_to_depth(torch.tensor([[2, 0]]), 10.0, 1.0).dtype == torch.float32


@pytest.mark.parametrize(("focal_px", "baseline"), [(0.0, 1.0), (100.0, -0.1), (float("nan"), 1.0)])
def test_bad_camera_is_refused(focal_px: float, baseline: float) -> None:
    with pytest.raises(InputError, match="positive"):
        disparity_to_depth(np.ones((2, 2)), focal_px, baseline)
