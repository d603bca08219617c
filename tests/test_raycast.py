"""The ray-cast test family: exact ground truth, determinism, and options checked."""

from __future__ import annotations

import numpy as np
import pytest

from bidastereo.errors import InputError
from bidastereo.training.raycast import RaycastOptions, generate_scene_clip
from test_synthetic import _warp_right_to_left

SMALL = RaycastOptions(height=64, width=96, frames=3, noise=0.0)


@pytest.fixture(scope="module", params=range(3))
def clip(request):
    return generate_scene_clip(request.param, SMALL)


def test_right_view_warped_by_ground_truth_recovers_left_view(clip):
    for t in range(SMALL.frames):
        visible = clip.visible[t]
        assert visible.mean() > 0.5
        error = np.abs(_warp_right_to_left(clip.right[t], clip.disparity[t]) - clip.left[t]).mean(-1)[visible]
        shifted = np.abs(_warp_right_to_left(clip.right[t], clip.disparity[t] + 1.0) - clip.left[t]).mean(-1)[visible]
        # Left: the two views' colour gains, anti-aliasing and resampling of the right view.
        assert np.median(error) < 6.0
        assert error.mean() < shifted.mean()


def test_right_view_flow_pulls_next_frame_back_where_valid(clip):
    import cv2

    height, width = clip.disparity.shape[1:]
    for t in range(SMALL.frames - 1):
        flow, valid = clip.flow[t], clip.flow_valid[t]
        assert valid.mean() > 0.6
        xs = (np.arange(width)[None, :] + flow[..., 0]).astype(np.float32)
        ys = (np.arange(height)[:, None] + flow[..., 1]).astype(np.float32)
        pulled = cv2.remap(clip.right[t + 1].astype(np.float32), xs, ys, cv2.INTER_LINEAR)
        wrong = cv2.remap(clip.right[t + 1].astype(np.float32), xs + 1.5, ys, cv2.INTER_LINEAR)
        error = np.abs(pulled - clip.right[t]).mean(-1)[valid]
        assert error.mean() < np.abs(wrong - clip.right[t]).mean(-1)[valid].mean()
        assert np.median(error) < 4.0


def test_disparity_is_positive_finite_and_varies_over_the_ground(clip):
    assert np.isfinite(clip.disparity).all() and (clip.disparity > 0).all()
    # The ground plane: disparity grows towards the bottom of the image (nearer).
    assert clip.disparity[0, -1].mean() > clip.disparity[0, SMALL.height // 2].mean()


def test_same_seed_same_clip_other_seed_other_clip():
    first, again, other = (generate_scene_clip(seed, SMALL) for seed in (7, 7, 8))
    for name in ("left", "right", "disparity", "visible", "flow", "flow_valid"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.disparity, other.disparity)


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(height=8), "at least 16x16"),
        (dict(frames=0), "at least 1 frame"),
        (dict(objects=(3, 1)), "objects must be"),
        (dict(near_disparity=(0.0, 4.0)), "near_disparity"),
    ],
)
def test_bad_options_are_refused_with_the_reason(options, message):
    with pytest.raises(InputError, match=message):
        RaycastOptions(**options)
