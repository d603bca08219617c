"""What real cameras add (defocus, motion blur, vignetting, auto exposure): pixels change, the
inputs and the views' geometry do not, reproducibly; their kernels; their options checked."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.training.augmentation import AugmentOptions, _disc_kernel, _line_kernel, augment_views
from bidastereo.errors import InputError
from bidastereo.training.synthetic import SceneOptions, generate_clip

EFFECTS = {
    "defocus": dict(defocus=1.0),
    "motion_blur": dict(motion_blur=1.0),
    "vignetting": dict(vignetting=1.0),
    "exposure": dict(exposure=0.1),
}
FRAMES, HEIGHT, WIDTH = 4, 64, 96


@pytest.fixture(scope="module")
def clip():
    # No photometric change or noise: the two views differ by geometry only.
    return generate_clip(3, SceneOptions(height=HEIGHT, width=WIDTH, frames=FRAMES, photometric=False, noise=0.0))


def _grey(value: int = 200) -> np.ndarray:
    return np.full((FRAMES, HEIGHT, WIDTH, 3), value, np.uint8)


def _square(frames: int = 8) -> np.ndarray:
    """A bright 5x5 square centred at (32, 24) on a dark ground, ``frames`` times."""
    image = np.full((frames, 48, 64, 3), 20, np.uint8)
    image[:, 22:27, 30:35] = 200
    return image


def _centroid(frame: np.ndarray) -> np.ndarray:
    """Where the square's light is, ``(x, y)``: what a blur that keeps geometry keeps."""
    weight = frame.astype(np.float64).mean(-1) - 20
    ys, xs = np.mgrid[0 : frame.shape[0], 0 : frame.shape[1]]
    return np.array([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()


def _detail(view: np.ndarray) -> float:
    """Mean squared difference of neighbouring pixels: the fine detail that blur takes away
    (squared, since a blurred edge has the same total variation, only spread out)."""
    view = view.astype(np.float64)
    return float((np.diff(view, axis=2) ** 2).mean() + (np.diff(view, axis=1) ** 2).mean())


# ----------------------------------------------------------------------------- each effect
@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_camera_effect_changes_both_views_and_keeps_shape_and_dtype(clip, name):
    left, right = augment_views(clip.left, clip.right, AugmentOptions(**EFFECTS[name]), np.random.default_rng(1))
    for augmented, original in ((left, clip.left), (right, clip.right)):
        assert augmented.shape == original.shape and augmented.dtype == np.uint8
        assert np.abs(augmented.astype(float) - original).mean() > 0.5
        assert augmented is not original


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_camera_effect_leaves_the_inputs_untouched(clip, name):
    left, right = clip.left.copy(), clip.right.copy()
    augment_views(left, right, AugmentOptions(**EFFECTS[name]), np.random.default_rng(2))
    assert np.array_equal(left, clip.left) and np.array_equal(right, clip.right)


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_camera_effect_is_reproducible_from_the_seed(clip, name):
    options = AugmentOptions(**EFFECTS[name])
    first = augment_views(clip.left, clip.right, options, np.random.default_rng(4))
    again = augment_views(clip.left, clip.right, options, np.random.default_rng(4))
    other = augment_views(clip.left, clip.right, options, np.random.default_rng(5))
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not all(np.array_equal(a, b) for a, b in zip(first, other))


def test_defaults_are_the_identity_and_each_effect_turns_augmentation_on(clip):
    assert not AugmentOptions().camera_effects and not AugmentOptions().changes_pixels
    explicit = AugmentOptions(defocus=0.0, motion_blur=0.0, vignetting=0.0, exposure=0.0)
    left, right = augment_views(clip.left, clip.right, explicit, np.random.default_rng(0))
    assert left is clip.left and right is clip.right
    for name, options in EFFECTS.items():
        assert AugmentOptions(**options).camera_effects, name
        assert AugmentOptions(**options).changes_pixels, name
    assert not AugmentOptions(blur=1.0, noise=1.0).camera_effects


#: sha256 of the noise and eraser augmentation of random views (all numpy, so its bytes are stable)
#: as it was before the camera effects existed: their draws must not shift the other augmentations'.
_OLD_NOISE_AND_ERASER_DIGEST = "7d297b33f8cc591a74406b840f3e82445cf00b46133ea69952e5ac1292bdca68"


def test_camera_effects_off_draw_nothing_and_keep_old_seeds():
    views = np.random.default_rng(0).integers(0, 256, (2, 4, 64, 96, 3), dtype=np.uint8)
    for options in (
        AugmentOptions(noise=1.0, eraser=1.0),
        AugmentOptions(noise=1.0, eraser=1.0, defocus=0.0, motion_blur=0.0, vignetting=0.0, exposure=0.0),
    ):
        left, right = augment_views(views[0], views[1], options, np.random.default_rng(6))
        assert hashlib.sha256(left.tobytes() + right.tobytes()).hexdigest() == _OLD_NOISE_AND_ERASER_DIGEST


# ----------------------------------------------------------------------------- exposure
@pytest.mark.parametrize("seed", range(4))
def test_exposure_changes_over_time_and_is_shared_by_both_views(clip, seed):
    left, right = augment_views(clip.left, clip.right, AugmentOptions(exposure=0.1), np.random.default_rng(seed))

    def means(view):
        return view.reshape(FRAMES, -1).astype(np.float64).mean(1)

    left_gain, right_gain = means(left) / means(clip.left), means(right) / means(clip.right)
    # Frame to frame the brightness changes (auto exposure follows the scene) ...
    assert np.ptp(left_gain) > 0.03
    # ... the same in both views (one exposure for the rig): the left/right ratio stays put.
    assert np.abs(left_gain - right_gain).max() < 0.01
    assert np.abs(means(left) / means(right) - means(clip.left) / means(clip.right)).max() < 0.01


def test_exposure_is_a_gain_of_the_whole_frame():
    left, right = augment_views(_grey(100), _grey(100), AugmentOptions(exposure=0.1), np.random.default_rng(3))
    assert np.array_equal(left, right)
    for t in range(FRAMES):
        assert len(np.unique(left[t])) == 1  # no spatial change: one gain per frame
    assert len({int(left[t, 0, 0, 0]) for t in range(FRAMES)}) > 1


# ----------------------------------------------------------------------------- vignetting
@pytest.mark.parametrize("seed", range(6))
def test_vignetting_darkens_the_corners_more_than_the_centre(seed):
    left, right = augment_views(_grey(), _grey(), AugmentOptions(vignetting=1.0), np.random.default_rng(seed))
    for view in (left, right):
        frame = view[0].astype(np.float64).mean(-1) / 200
        centre = frame[HEIGHT // 2 - 4 : HEIGHT // 2 + 4, WIDTH // 2 - 4 : WIDTH // 2 + 4].mean()
        corners = [frame[:4, :4].mean(), frame[:4, -4:].mean(), frame[-4:, :4].mean(), frame[-4:, -4:].mean()]
        assert centre > 0.9
        assert max(corners) < centre - 0.03
        assert min(corners) > 0.1  # darker, never black
        assert all(np.array_equal(view[0], view[t]) for t in range(FRAMES))  # the lens's, fixed for the clip


# ----------------------------------------------------------------------------- blurs
@pytest.mark.parametrize("name", ["defocus", "motion_blur"])
def test_blurs_take_fine_detail_away_and_keep_the_brightness(clip, name):
    left, right = augment_views(clip.left, clip.right, AugmentOptions(**EFFECTS[name]), np.random.default_rng(7))
    for augmented, original in ((left, clip.left), (right, clip.right)):
        assert _detail(augmented) < 0.7 * _detail(original)
        assert abs(augmented.astype(np.float64).mean() - original.mean()) < 1.0


def test_defocus_does_not_move_the_image():
    square = _square()
    for seed in range(3):
        for view in augment_views(square, square.copy(), AugmentOptions(defocus=1.0), np.random.default_rng(seed)):
            for frame in view:
                assert np.abs(_centroid(frame) - (32, 24)).max() < 0.05


def test_motion_blur_changes_from_frame_to_frame():
    square = _square()
    left, _ = augment_views(square, square.copy(), AugmentOptions(motion_blur=1.0), np.random.default_rng(0))
    assert len({left[t].tobytes() for t in range(left.shape[0])}) > 1  # the camera shakes


def test_motion_blur_does_not_move_the_image():
    # The left view's geometry (its label) and the right view's (the disparity) must not move.
    square = _square()
    for seed in range(3):
        for view in augment_views(square, square.copy(), AugmentOptions(motion_blur=1.0), np.random.default_rng(seed)):
            for frame in view:
                assert np.abs(_centroid(frame) - (32, 24)).max() < 0.05


# ----------------------------------------------------------------------------- kernels
def _moments(kernel: np.ndarray) -> tuple[float, float, float]:
    """Centroid offset from the kernel's centre (x, y) and the principal axis's angle."""
    size = kernel.shape[0]
    ys, xs = np.mgrid[0:size, 0:size] - size // 2
    mx, my = float((kernel * xs).sum()), float((kernel * ys).sum())
    cxx = float((kernel * (xs - mx) ** 2).sum())
    cyy = float((kernel * (ys - my) ** 2).sum())
    cxy = float((kernel * (xs - mx) * (ys - my)).sum())
    return mx, my, 0.5 * math.atan2(2 * cxy, cxx - cyy)


@settings(max_examples=25, deadline=None)
@given(radius=st.floats(0.5, 6.0))
def test_disc_kernel_is_a_normalised_centred_disc(radius):
    kernel = _disc_kernel(radius)
    size = kernel.shape[0]
    assert kernel.shape == (size, size) and size % 2 == 1 and size >= 2 * radius
    assert kernel.dtype == np.float32
    assert (kernel >= 0).all()
    assert abs(float(kernel.sum()) - 1) < 1e-5
    assert np.allclose(kernel, kernel[::-1]) and np.allclose(kernel, kernel[:, ::-1]) and np.allclose(kernel, kernel.T)
    assert kernel[size // 2, size // 2] == kernel.max()
    ys, xs = np.mgrid[0:size, 0:size] - size // 2
    assert (kernel[np.hypot(xs, ys) > radius + 0.5] == 0).all()  # nothing outside the disc
    assert (kernel[np.hypot(xs, ys) <= radius - 0.5] == kernel.max()).all()  # flat inside: a disc, not a bell


@settings(max_examples=25, deadline=None)
@given(length=st.floats(2.0, 7.0), angle=st.floats(0.0, math.pi))
def test_line_kernel_is_a_normalised_line_along_its_angle(length, angle):
    kernel = _line_kernel(length, angle)
    size = kernel.shape[0]
    assert kernel.shape == (size, size) and size % 2 == 1 and size >= length
    assert (kernel >= 0).all()
    assert abs(float(kernel.sum()) - 1) < 1e-5
    # As long as asked (a line, not a point): 8-connected, a diagonal needs length / sqrt(2) pixels.
    assert (kernel > 0).sum() >= math.floor(length / math.sqrt(2))
    if length >= 4:  # long enough for its direction to be resolved on the pixel grid
        _, _, axis = _moments(kernel)
        assert abs((axis - angle + math.pi / 2) % math.pi - math.pi / 2) < 0.4  # pixels: up to ~0.3 rad off


@pytest.mark.parametrize("length", [2.0, 3.0, 4.5, 6.9])
@pytest.mark.parametrize("angle", [0.0, math.pi])
def test_line_kernel_at_angle_0_is_horizontal(length, angle):
    kernel = _line_kernel(length, angle)
    centre = kernel.shape[0] // 2
    assert abs(float(kernel[centre].sum()) - 1) < 1e-6  # all of its mass in the centre row
    assert (kernel[centre] > 0).sum() >= math.floor(length)
    column = _line_kernel(length, math.pi / 2)
    assert abs(float(column[:, centre].sum()) - 1) < 1e-6  # and at 90 degrees, vertical


@pytest.mark.parametrize("length, angle", [(3.0, 0.0), (5.0, math.pi / 2), (7.0, 0.0)])
def test_line_kernel_is_centred(length, angle):
    mx, my, _ = _moments(_line_kernel(length, angle))
    assert abs(mx) < 0.05 and abs(my) < 0.05


# ----------------------------------------------------------------------------- options
@pytest.mark.parametrize(
    "options, message",
    [
        (dict(defocus=1.5), "defocus"),
        (dict(motion_blur=-0.1), "motion_blur"),
        (dict(vignetting=1.5), "vignetting"),
        (dict(exposure=-1.0), "exposure"),
        (dict(exposure=9.0), "exposure"),
    ],
)
def test_bad_camera_effect_options_are_refused_with_the_reason(options, message):
    with pytest.raises(InputError, match=message):
        AugmentOptions(**options)
