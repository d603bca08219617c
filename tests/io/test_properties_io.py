"""Contract properties of the readers' and writers' array functions over sizes (1-pixel sides),
dtypes (uint8, float32, float64) and containers (numpy arrays, torch tensors): what a writer is
given as a tensor or an array of any real dtype round-trips to the same float32 map, and the
array functions keep or convert dtypes as documented."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.errors import InputError, ShapeError
from bidastereo.io import (
    DisparityColorizer,
    colorize_disparity,
    disparity_to_depth,
    disparity_to_point_cloud,
    read_disparity,
    read_npy_disparity,
    read_pfm,
    read_ply,
    read_png16_disparity,
    read_rgb_image,
    write_npy_disparity,
    write_pfm,
    write_ply,
    write_png16_disparity,
    write_rgb_png,
)
from bidastereo.arrays import as_disparity_map, as_numpy, as_real_array, as_rgb_image

SIDES = st.integers(1, 9)
DTYPES = st.sampled_from([np.uint8, np.float32, np.float64])
CONTAINERS = st.sampled_from(["numpy", "tensor"])
SEEDS = st.integers(0, 2**32 - 1)


def disparity_values(seed: int, height: int, width: int, dtype: type) -> np.ndarray:
    """Values that every dtype holds exactly: integers for uint8, multiples of 1/256 for floats."""
    rng = np.random.default_rng(seed)
    steps = rng.integers(0, 256 if dtype == np.uint8 else 65536, (height, width))
    return (steps if dtype == np.uint8 else steps / 256).astype(dtype)


def contained(array: np.ndarray, container: str) -> np.ndarray | torch.Tensor:
    return torch.from_numpy(array) if container == "tensor" else array


@settings(max_examples=30, deadline=None)
@given(height=SIDES, width=SIDES, dtype=DTYPES, container=CONTAINERS, seed=SEEDS)
def test_disparity_writers_round_trip_every_dtype_and_container(height, width, dtype, container, seed):
    values = disparity_values(seed, height, width, dtype)
    expected = values.astype(np.float32)
    given_map = contained(values, container)
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        write_npy_disparity(folder / "d.npy", given_map)
        write_pfm(folder / "d.pfm", given_map)
        write_png16_disparity(folder / "d.png", given_map)
        for name, reader, format_name in (
            ("d.npy", read_npy_disparity, "npy"),
            ("d.pfm", read_pfm, "pfm"),
            ("d.png", read_png16_disparity, "png16"),
        ):
            decoded = reader(folder / name)
            assert decoded.dtype == np.float32 and decoded.shape == (height, width), name
            assert np.array_equal(decoded, expected), name  # multiples of 1/256 are exact in a 16-bit PNG
            assert np.array_equal(read_disparity(folder / name, format_name), decoded), name


@settings(max_examples=20, deadline=None)
@given(height=SIDES, width=SIDES, container=CONTAINERS, seed=SEEDS)
def test_pfm_holds_three_channel_maps_and_refuses_other_shapes(height, width, container, seed):
    values = np.random.default_rng(seed).standard_normal((height, width, 3)).astype(np.float32)
    with tempfile.TemporaryDirectory() as folder:
        path = write_pfm(Path(folder) / "map.pfm", contained(values, container))
        assert np.array_equal(read_pfm(path), values)
        with pytest.raises(ShapeError, match="a PFM holds"):
            write_pfm(Path(folder) / "bad.pfm", contained(values[:, :, :2], container))


@settings(max_examples=30, deadline=None)
@given(
    shape=st.lists(SIDES, min_size=1, max_size=3), dtype=DTYPES, container=CONTAINERS,
    target=st.sampled_from([np.float32, np.float64]), seed=SEEDS,
)
def test_array_conversions_keep_values_and_check_ranks(shape, dtype, container, target, seed):
    values = (np.random.default_rng(seed).integers(0, 200, shape)).astype(dtype)
    given_array = contained(values, container)
    assert np.array_equal(as_numpy(given_array, name="x"), values)
    real = as_real_array(given_array, name="x", dtype=target)
    assert real.dtype == target and np.array_equal(real, values.astype(target))
    if len(shape) == 2:
        assert np.array_equal(as_disparity_map(given_array, dtype=target), values.astype(target))
    else:
        with pytest.raises(ShapeError, match=r"must be a \[H, W\] map"):
            as_disparity_map(given_array)
    with pytest.raises(InputError, match="must hold real numbers"):
        as_real_array(contained(values.astype(np.complex64), container), name="x")


@settings(max_examples=20, deadline=None)
@given(height=SIDES, width=SIDES, container=CONTAINERS, seed=SEEDS)
def test_rgb_images_round_trip_and_other_dtypes_are_refused(height, width, container, seed):
    image = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    assert np.array_equal(as_rgb_image(contained(image, container)), image)
    with tempfile.TemporaryDirectory() as folder:
        path = write_rgb_png(Path(folder) / "image.png", contained(image, container))
        assert np.array_equal(read_rgb_image(path), image)
    with pytest.raises(InputError, match="must be uint8"):
        as_rgb_image(contained(image.astype(np.float32), container))
    with pytest.raises(ShapeError, match=r"RGB \[H, W, 3\]"):
        as_rgb_image(contained(image[:, :, :2], container))


@settings(max_examples=30, deadline=None)
@given(
    shape=st.lists(SIDES, min_size=1, max_size=3), dtype=DTYPES, container=CONTAINERS,
    focal_px=st.floats(1, 2000), baseline=st.floats(0.01, 2), seed=SEEDS,
)
def test_depth_keeps_the_container_and_inverts_disparity(shape, dtype, container, focal_px, baseline, seed):
    values = np.random.default_rng(seed).integers(-2, 100, shape)
    values = np.where(values < 0, 0, values).astype(dtype) if dtype == np.uint8 else values.astype(dtype)
    depth = disparity_to_depth(contained(values, container), focal_px, baseline)
    assert isinstance(depth, torch.Tensor) == (container == "tensor")
    depth = np.asarray(depth)
    assert depth.shape == values.shape and depth.dtype == (np.float32 if dtype == np.uint8 else dtype)
    valid = values > 0
    assert np.all(depth[~valid] == 0) and np.all(depth[valid] > 0)
    np.testing.assert_allclose(depth[valid] * values[valid], focal_px * baseline, rtol=1e-5)


@settings(max_examples=20, deadline=None)
@given(frames=st.integers(1, 3), height=SIDES, width=SIDES, dtype=DTYPES, container=CONTAINERS, seed=SEEDS)
def test_colourised_frames_are_rgb_on_one_scale_whatever_the_container(frames, height, width, dtype, container, seed):
    video = np.stack([disparity_values(seed + t, height, width, dtype) for t in range(frames)])
    colorizer = DisparityColorizer(max_disparity=200.0)
    images = colorizer(contained(video, container))
    assert images.shape == (frames, height, width, 3) and images.dtype == np.uint8
    for t in range(frames):
        assert np.array_equal(images[t], colorize_disparity(video[t].astype(np.float32), 200.0))
        assert np.array_equal(colorizer(contained(video[t], container)), images[t])


@settings(max_examples=20, deadline=None)
@given(height=SIDES, width=SIDES, dtype=DTYPES, container=CONTAINERS, binary=st.booleans(), seed=SEEDS)
def test_point_clouds_round_trip_through_ply(height, width, dtype, container, binary, seed):
    disparity = disparity_values(seed, height, width, dtype)
    image = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    cloud = disparity_to_point_cloud(contained(disparity, container), contained(image, container), 500.0, 0.1)
    valid = disparity > 0
    assert cloud.points.shape == (int(valid.sum()), 3) and cloud.points.dtype == np.float32
    assert np.array_equal(cloud.colours, image[valid])
    with tempfile.TemporaryDirectory() as folder:
        path = write_ply(Path(folder) / "cloud.ply", contained(disparity, container), image, 500.0, 0.1, binary=binary)
        read = read_ply(path)
    assert np.array_equal(read.points, cloud.points) and np.array_equal(read.colours, cloud.colours)
