"""Training augmentations: they change pixels, never the left view's geometry, reproducibly."""

from __future__ import annotations

import numpy as np
import pytest

from bidastereo.training.augmentation import AugmentOptions, augment_views, crop_clip, render_size
from bidastereo.errors import InputError
from bidastereo.training.synthetic import SceneOptions, generate_clip


@pytest.fixture(scope="module")
def clip():
    return generate_clip(3, SceneOptions(height=64, width=96, frames=3))


def test_default_options_are_the_identity(clip):
    left, right = augment_views(clip.left, clip.right, AugmentOptions(), np.random.default_rng(0))
    assert left is clip.left and right is clip.right
    assert render_size(AugmentOptions(), 64, 96, np.random.default_rng(0)) == (64, 96)


def test_vertical_shift_and_eraser_touch_only_the_right_view(clip):
    options = AugmentOptions(max_vertical=1.0, eraser=1.0)
    left, right = augment_views(clip.left, clip.right, options, np.random.default_rng(1))
    assert np.array_equal(left, clip.left)
    assert not np.array_equal(right, clip.right)
    assert right.dtype == np.uint8 and right.shape == clip.right.shape
    assert np.array_equal(clip.left, generate_clip(3, SceneOptions(height=64, width=96, frames=3)).left)  # input untouched


def test_eraser_paints_a_flat_rectangle_of_the_mean_colour(clip):
    _, right = augment_views(clip.left, clip.right, AugmentOptions(eraser=1.0), np.random.default_rng(2))
    changed = np.any(right != clip.right, axis=-1)
    for t in range(right.shape[0]):
        assert changed[t].any()
        colours = np.unique(right[t][changed[t]], axis=0)
        assert len(colours) <= 2  # one or two erased rectangles, each of one colour (the same mean)
        assert np.abs(colours[0].astype(int) - clip.right[t].reshape(-1, 3).mean(0)).max() <= 1


def test_vertical_misalignment_moves_rows_only(clip):
    rows = slice(6, -6)
    original = clip.right.astype(float)
    shifts = []
    for seed in range(8):
        _, right = augment_views(clip.left, clip.right, AugmentOptions(max_vertical=4.0), np.random.default_rng(seed))
        errors = {k: np.abs(right[:, rows] - np.roll(original, k, axis=1)[:, rows]).mean() for k in range(-4, 5)}
        best = min(errors, key=errors.get)
        columns = {k: np.abs(right[:, rows] - np.roll(original, (best, k), axis=(1, 2))[:, rows]).mean() for k in (-1, 0, 1)}
        assert min(columns, key=columns.get) == 0  # no horizontal shift
        shifts.append(best)
    assert len(set(shifts)) >= 3  # vertical shifts of several sizes and signs


def test_camera_augmentations_are_per_view_and_reproducible(clip):
    options = AugmentOptions(blur=1.0, noise=1.0, jpeg=1.0)
    first = augment_views(clip.left, clip.right, options, np.random.default_rng(4))
    again = augment_views(clip.left, clip.right, options, np.random.default_rng(4))
    other = augment_views(clip.left, clip.right, options, np.random.default_rng(5))
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not np.array_equal(first[1], other[1])
    # Each view changed, and by different amounts (their own camera).
    changes = [np.abs(view.astype(float) - original).mean() for view, original in zip(first, (clip.left, clip.right))]
    assert min(changes) > 0.1


def test_crop_takes_the_same_window_of_both_views_and_the_disparity(clip):
    left, right, disparity = crop_clip(clip.left, clip.right, clip.disparity, 32, 64, np.random.default_rng(6))
    assert left.shape == right.shape == (3, 32, 64, 3) and disparity.shape == (3, 32, 64)
    found = [(y, x) for y in range(33) for x in range(33) if np.array_equal(clip.disparity[:, y : y + 32, x : x + 64], disparity)]
    assert found
    y, x = found[0]
    assert np.array_equal(clip.left[:, y : y + 32, x : x + 64], left)
    assert np.array_equal(clip.right[:, y : y + 32, x : x + 64], right)


def test_render_size_grows_within_the_range():
    sizes = {render_size(AugmentOptions(render_scale=(1.0, 2.0)), 64, 80, np.random.default_rng(k)) for k in range(20)}
    assert all(64 <= h <= 128 and 80 <= w <= 160 for h, w in sizes)
    assert len(sizes) > 5


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(render_scale=(0.5, 1.0)), "render_scale"),
        (dict(blur=1.5), "blur"),
        (dict(eraser=-0.1), "eraser"),
        (dict(max_vertical=20.0), "max_vertical"),
    ],
)
def test_bad_options_are_refused_with_the_reason(options, message):
    with pytest.raises(InputError, match=message):
        AugmentOptions(**options)
