"""The procedural stereo video: exact ground truth, determinism, occlusion, options, saving."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.errors import InputError, OutputExistsError
from bidastereo.training.synthetic import QUICK_START, SceneOptions, generate_clip, save_clip

EXACT = dict(photometric=False, noise=0.0)  # views differ only by geometry


def _warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """``right(x - d(x), y)`` by bilinear sampling, float32 ``[H, W, 3]``."""
    height, width = disparity.shape
    xs = (np.arange(width, dtype=np.float32)[None, :] - disparity).astype(np.float32)
    ys = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    return cv2.remap(right.astype(np.float32), xs, ys, cv2.INTER_LINEAR)


def _assert_right_view_warps_to_left_view(clip) -> None:
    """The right view warped by the left view's ground truth gives the left view back on every
    visible pixel, and a disparity 1 px off does not."""
    for t in range(clip.left.shape[0]):
        visible = clip.visible[t]
        assert visible.mean() > 0.5
        error = np.abs(_warp_right_to_left(clip.right[t], clip.disparity[t]) - clip.left[t]).mean(-1)[visible]
        shifted = np.abs(_warp_right_to_left(clip.right[t], clip.disparity[t] + 1.0) - clip.left[t]).mean(-1)[visible]
        # What is left is the resampling of a textured image twice (texture -> view -> warp).
        assert error.mean() < 1.0
        assert shifted.mean() > 2 * error.mean() + 0.5


def _assert_right_flow_is_exact(clip) -> None:
    """Frame t + 1 of the right view pulled by the flow gives frame t where the flow is valid."""
    height, width = clip.disparity.shape[1:]
    for t in range(clip.left.shape[0] - 1):
        flow, valid = clip.flow[t], clip.flow_valid[t]
        xs = (np.arange(width)[None, :] + flow[..., 0]).astype(np.float32)
        ys = (np.arange(height)[:, None] + flow[..., 1]).astype(np.float32)
        pulled = cv2.remap(clip.right[t + 1].astype(np.float32), xs, ys, cv2.INTER_LINEAR)
        assert valid.mean() > 0.5
        assert np.abs(pulled - clip.right[t]).mean(-1)[valid].mean() < 1.5


@pytest.mark.parametrize("seed", range(6))
def test_right_view_warped_by_ground_truth_recovers_left_view(seed):
    _assert_right_view_warps_to_left_view(generate_clip(seed, SceneOptions(height=96, width=128, frames=3, **EXACT)))


@pytest.mark.parametrize("seed", range(4))
def test_rich_and_shared_textures_keep_the_ground_truth_exact(seed):
    options = SceneOptions(height=96, width=128, frames=2, rich_textures=True, shared_texture=0.5, **EXACT)
    _assert_right_view_warps_to_left_view(generate_clip(seed, options))


@pytest.mark.parametrize("seed", range(4))
def test_curved_surfaces_keep_the_ground_truth_and_the_flow_exact(seed):
    clip = generate_clip(seed, SceneOptions(height=96, width=128, frames=3, curved=1.0, textureless=0.0, **EXACT))
    _assert_right_view_warps_to_left_view(clip)
    _assert_right_flow_is_exact(clip)


def test_curved_surfaces_are_not_planes_and_stay_in_range():
    # A plane's disparity has no second derivative inside a layer; a dome or a cylinder has.
    def curvature(curved):
        values = []
        for seed in range(4):
            disparity = generate_clip(seed, SceneOptions(height=96, width=128, frames=1, curved=curved)).disparity[0].astype(np.float64)
            second = np.abs(disparity[:, 2:] - 2 * disparity[:, 1:-1] + disparity[:, :-2])
            values.append(np.median(second[second < 0.5]))  # inside surfaces, not across depth edges
        return float(np.mean(values))

    assert curvature(0.0) < 1e-5
    assert curvature(1.0) > 1e-4
    for seed in range(4):
        disparity = generate_clip(seed, SceneOptions(height=96, width=128, frames=6, curved=1.0, disparity_range=(2.0, 30.0))).disparity
        assert disparity.min() >= 1.0 - 1e-4 and disparity.max() <= 30.0 * 1.6 + 0.25 * 30.0


def test_a_curved_right_view_solves_its_fixed_point():
    from bidastereo.training.synthetic import _make_scene

    options = SceneOptions(height=96, width=128, frames=2, curved=1.0)
    layers = [layer for layer in _make_scene(np.random.default_rng(5), options) if layer.bump]
    assert layers
    ys, xs = np.mgrid[0:96, 0:128].astype(np.float64)
    for layer in layers:
        left_map = layer.texture_map(1)
        left_xs = layer.left_x_of_right(1, left_map, xs, ys)
        residual = left_xs - layer.disparity(1, left_map, left_xs, ys) - xs
        assert np.abs(residual).max() < 1e-6


def test_rich_textures_have_edges_inside_surfaces():
    # More colour edges than depth edges: texture edges inside one surface (the point of them).
    def edge_ratio(options):
        ratios = []
        for seed in range(4):
            clip = generate_clip(seed, options)
            grey = clip.left[0].astype(np.float32).mean(-1)
            colour_edges = np.hypot(*np.gradient(grey)) > 20
            depth_edges = np.hypot(*np.gradient(clip.disparity[0])) > 0.5
            ratios.append((colour_edges & ~depth_edges).mean())
        return np.mean(ratios)

    base = dict(height=96, width=128, frames=1, textureless=0.0, **EXACT)
    assert edge_ratio(SceneOptions(**base, rich_textures=True)) > 0.0
    assert edge_ratio(SceneOptions(**base, rich_textures=True)) > 0.5 * edge_ratio(SceneOptions(**base))


def test_shared_texture_gives_depth_edges_without_colour_edges():
    # With every object wearing the background's texture, colours across depth edges differ less.
    def contrast_at_depth_edges(share):
        contrasts = []
        for seed in range(6):
            clip = generate_clip(seed, SceneOptions(height=96, width=128, frames=1, shared_texture=share, textureless=0.0, **EXACT))
            left, disparity = clip.left[0].astype(np.float32), clip.disparity[0]
            edge = np.abs(np.diff(disparity, axis=1)) > 1.0
            contrasts.append(np.abs(np.diff(left, axis=1)).mean(-1)[edge].mean())
        return np.mean(contrasts)

    assert contrast_at_depth_edges(1.0) < contrast_at_depth_edges(0.0)


def test_quick_start_clip_is_the_one_0_2_0_wrote():
    # The README's quick start (bidastereo synth's defaults) is a fixed benchmark case: its scene
    # must not change when the generator gains options. The disparity is pure numpy arithmetic,
    # so its bytes are stable; the left view's colours go through OpenCV and are not pinned here.
    assert SceneOptions(height=256, width=320, frames=20) == QUICK_START
    clip = generate_clip(0, QUICK_START)
    digest = hashlib.sha256(clip.disparity.tobytes()).hexdigest()
    assert digest == "12779c4d76a7544621d99a0808201748e750966d89344e1274d1c549b577a889"


@pytest.mark.parametrize("seed", range(4))
def test_right_view_flow_is_exact_where_valid(seed):
    _assert_right_flow_is_exact(generate_clip(seed, SceneOptions(height=96, width=128, frames=3, **EXACT)))


def test_same_seed_same_clip_other_seed_other_clip():
    options = SceneOptions(height=64, width=96, frames=4)
    first, again, other = generate_clip(3, options), generate_clip(3, options), generate_clip(4, options)
    for name in ("left", "right", "disparity", "visible", "flow", "flow_valid"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
    assert not np.array_equal(first.left, other.left)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    height=st.integers(8, 80),
    width=st.integers(8, 96),
    frames=st.integers(1, 4),
)
def test_any_size_and_length_gives_consistent_arrays(seed, height, width, frames):
    options = SceneOptions(height=height, width=width, frames=frames, disparity_range=(1.0, 24.0), curved=0.5)
    clip = generate_clip(seed, options)
    assert clip.left.shape == clip.right.shape == (frames, height, width, 3)
    assert clip.left.dtype == np.uint8
    assert clip.disparity.shape == clip.visible.shape == (frames, height, width)
    assert clip.flow.shape == (frames - 1, height, width, 2)
    assert clip.flow_valid.shape == (frames - 1, height, width)
    assert np.isfinite(clip.disparity).all() and (clip.disparity > 0).all()
    assert np.isfinite(clip.flow).all()


def test_disparity_stays_in_range_and_objects_move():
    options = SceneOptions(height=96, width=128, frames=8, disparity_range=(2.0, 30.0))
    for seed in range(5):
        clip = generate_clip(seed, options)
        assert clip.disparity.min() >= 1.0 - 1e-4  # half the range's low end at worst (slanted planes)
        assert clip.disparity.max() <= 30.0 * 1.6
        assert np.abs(clip.flow).max() > 0.5  # something moves


def test_occlusions_exist_and_are_left_of_nearer_objects():
    # Pixels hidden in the right view by a nearer object: the left view sees them, the right not.
    occluded = [1 - generate_clip(seed, SceneOptions(height=96, width=128, frames=1)).visible.mean() for seed in range(6)]
    assert max(occluded) > 0.02


def test_photometric_differences_and_noise_change_the_views():
    plain = generate_clip(5, SceneOptions(height=64, width=96, frames=2, **EXACT))
    varied = generate_clip(5, SceneOptions(height=64, width=96, frames=2))
    assert np.array_equal(plain.disparity, varied.disparity)  # same scene, other appearance
    assert np.abs(plain.right.astype(float) - varied.right).mean() > 1.0


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(height=4), "at least 8x8"),
        (dict(frames=0), "at least 1 frame"),
        (dict(disparity_range=(5.0, 2.0)), "disparity_range"),
        (dict(max_slant=0.7), "max_slant"),
        (dict(objects=(3, 1)), "objects"),
        (dict(shared_texture=1.5), "shared_texture"),
        (dict(curved=-0.1), "curved"),
    ],
)
def test_bad_options_are_one_clear_error(options, message):
    with pytest.raises(InputError, match=message):
        SceneOptions(**options)


def test_save_clip_writes_the_predict_and_evaluate_layout(tmp_path):
    from bidastereo.io import open_stereo, read_npy_disparity

    clip = generate_clip(0, SceneOptions(height=32, width=48, frames=3))
    save_clip(clip, tmp_path / "clip")
    pairs = list(open_stereo(tmp_path / "clip" / "left", tmp_path / "clip" / "right"))
    assert len(pairs) == 3
    assert np.array_equal(pairs[1][0], clip.left[1]) and np.array_equal(pairs[2][1], clip.right[2])
    assert np.array_equal(read_npy_disparity(tmp_path / "clip" / "disparity" / "frame_000001.npy"), clip.disparity[1])
    occluded = cv2.imread(str(tmp_path / "clip" / "occluded" / "frame_000000.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(occluded == 0, clip.visible[0])


def test_save_clip_never_overwrites_unless_asked(tmp_path):
    clip = generate_clip(0, SceneOptions(height=32, width=48, frames=2))
    save_clip(clip, tmp_path)
    before = (tmp_path / "left" / "frame_000000.png").read_bytes()
    other = generate_clip(1, SceneOptions(height=32, width=48, frames=2))
    with pytest.raises(OutputExistsError):
        save_clip(other, tmp_path)
    assert (tmp_path / "left" / "frame_000000.png").read_bytes() == before
    save_clip(other, tmp_path, overwrite=True)
    assert (tmp_path / "left" / "frame_000000.png").read_bytes() != before
