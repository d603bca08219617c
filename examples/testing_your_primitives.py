"""Unit-testing the warping and correlation primitives in your own project.

``bidastereo.ops`` holds the geometry of the network as small pure functions. Checking their
conventions in your own tests (here as pytest-style functions, run by ``python
examples/testing_your_primitives.py`` too) pins what your code relies on: the sign of disparity,
the (x, y) order of a flow, what a window of correlation holds.
"""

from __future__ import annotations

import torch

from bidastereo import ops


def test_warp_by_a_constant_flow_moves_the_image():
    image = torch.arange(2 * 8 * 8, dtype=torch.float32).reshape(1, 2, 8, 8)
    flow = torch.zeros(1, 2, 8, 8)
    flow[:, 0] = 1.0  # (x, y) order: one pixel to the right
    warped = ops.warp(image, flow)  # warped(x) = image(x + flow(x))
    assert torch.allclose(warped[..., :-1], image[..., 1:])


def test_zero_flow_is_the_identity():
    image = torch.rand(1, 3, 8, 8)
    assert torch.allclose(ops.warp(image, torch.zeros(1, 2, 8, 8)), image, atol=1e-6)


def test_correlation_of_an_image_with_itself_peaks_at_zero_offset():
    features = torch.randn(1, 16, 8, 12, generator=torch.Generator().manual_seed(0))
    # Unit-length feature vectors: by Cauchy-Schwarz no other pixel's vector (the border repeats
    # the edge) correlates more with a pixel's own. Raw features promise no such thing: a
    # neighbour with a longer vector pointing the same way scores higher.
    features = features / features.norm(dim=1, keepdim=True)
    correlation = ops.local_correlation(features, features, (1, 9))  # one row of 9 horizontal offsets
    assert correlation.shape == (1, 9, 8, 12)
    assert bool((correlation[:, 4:5] >= correlation - 1e-6).all())


def test_resize_flow_scales_the_values_with_the_grid():
    flow = torch.ones(1, 2, 4, 4)
    resized = ops.resize_flow(flow, (8, 8), 2.0)  # twice the grid: displacements twice as many pixels
    assert resized.shape == (1, 2, 8, 8) and torch.allclose(resized, torch.full_like(resized, 2.0))


if __name__ == "__main__":
    for name, test in list(globals().items()):
        if name.startswith("test_"):
            test()
            print(f"{name}: ok")
