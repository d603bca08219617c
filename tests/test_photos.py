"""Photo textures: the two sets, loading them, the crops, and clips that wear them or shading."""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bidastereo.training.photos as photos
from bidastereo.errors import InputError
from bidastereo.training.photos import PHOTO_SETS, TEST_PHOTOS, TRAINING_PHOTOS, load_photos, missing_photos, photo_texture
from bidastereo.training.synthetic import SceneOptions, _flat, generate_clip
from test_synthetic import _warp_right_to_left
from requirements import skip_unless_required

EXACT = dict(photometric=False, noise=0.0)  # views differ only by geometry
SMALL = dict(height=96, width=128)


def _require_photos(which: str) -> None:
    """Skip, naming what to install, where the packages that ship set ``which`` are missing."""
    missing = missing_photos(which)
    if missing:
        packages = sorted({name.split("/")[0] for name in missing})
        skip_unless_required(
            f"the {which} photographs need {', '.join(packages)} (missing: {', '.join(missing)}); "
            "install them with pip install 'bidastereo[train]'",
            "BIDASTEREO_REQUIRE_PHOTOS",
        )


@pytest.fixture
def no_photo_cache():
    """``load_photos`` is cached: start and end with an empty cache, so that a patched package
    folder is really looked at and the real photographs come back afterwards."""
    load_photos.cache_clear()
    yield
    load_photos.cache_clear()


def _assert_ground_truth_is_exact(clip) -> None:
    """The right view warped by the left view's disparity gives the left view back on visible
    pixels, better than a quarter pixel either way, and far better than 1 px off either way.

    (Photographs are sharper than the procedural textures, so their error of resampling twice,
    texture -> view -> warp, has a heavier tail: the median is bounded, and the mean relatively.)
    """
    for t in range(clip.left.shape[0]):
        visible = clip.visible[t]
        assert visible.mean() > 0.5
        error = {}
        for offset in (-1.0, -0.25, 0.0, 0.25, 1.0):
            warped = _warp_right_to_left(clip.right[t], clip.disparity[t] + offset)
            error[offset] = np.abs(warped - clip.left[t]).mean(-1)[visible]
        assert np.median(error[0.0]) < 1.0
        assert error[0.0].mean() < min(error[-0.25].mean(), error[0.25].mean())
        for offset in (-1.0, 1.0):
            assert error[offset].mean() > 2 * error[0.0].mean() + 0.5


# ----------------------------------------------------------------------------- the sets
def test_training_and_test_photographs_are_disjoint():
    def keys(which):
        return {(photo.package, photo.path) for photo in PHOTO_SETS[which]}

    assert set(PHOTO_SETS) == {"training", "test"}
    assert PHOTO_SETS["training"] is TRAINING_PHOTOS and PHOTO_SETS["test"] is TEST_PHOTOS
    assert TRAINING_PHOTOS and TEST_PHOTOS
    assert not keys("training") & keys("test")
    assert not {photo.name for photo in TRAINING_PHOTOS} & {photo.name for photo in TEST_PHOTOS}
    for photos_of_set in (TRAINING_PHOTOS, TEST_PHOTOS):
        assert len({photo.name for photo in photos_of_set}) == len(photos_of_set)  # no photograph twice


@pytest.mark.parametrize("photo", TRAINING_PHOTOS + TEST_PHOTOS, ids=lambda photo: photo.name)
def test_no_stereo_pair_or_depth_ground_truth_is_a_texture(photo):
    # scikit-image's motorcycle_left/right/disp are Middlebury's: evaluation data, never a texture.
    text = f"{photo.name} {photo.path}".lower()
    for word in ("motorcycle", "_left", "_right", "disp", "stereo", "depth"):
        assert word not in text
    assert photo.path.endswith(photo.name) and photo.licence


@pytest.mark.parametrize("photo", TRAINING_PHOTOS + TEST_PHOTOS, ids=lambda photo: photo.name)
def test_every_photograph_is_found_where_its_package_is_installed(photo):
    spec = importlib.util.find_spec(photo.package)
    if spec is None:
        skip_unless_required(
            f"{photo.package} is not installed; install it with pip install 'bidastereo[train]'",
            "BIDASTEREO_REQUIRE_PHOTOS",
        )
    path = Path(next(iter(spec.submodule_search_locations))) / photo.path
    assert path.is_file(), f"{photo.package} is installed but has no {photo.path}"
    which = "training" if photo in TRAINING_PHOTOS else "test"
    assert f"{photo.package}/{photo.path}" not in missing_photos(which)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and min(image.shape[:2]) >= 128


@pytest.mark.parametrize("which", ["training", "test"])
def test_nothing_is_missing_with_the_packages_installed(which):
    _require_photos(which)
    assert missing_photos(which) == []


# ----------------------------------------------------------------------------- loading
@pytest.mark.parametrize("which", ["training", "test"])
def test_load_photos_gives_float32_rgb_in_0_255(which):
    _require_photos(which)
    images = load_photos(which)
    assert len(images) == len(PHOTO_SETS[which])
    for photo, image in zip(PHOTO_SETS[which], images):
        assert image.dtype == np.float32 and image.ndim == 3 and image.shape[2] == 3, photo.name
        assert image.flags.c_contiguous
        assert 0 <= image.min() and image.max() <= 255
        assert image.std() > 5, photo.name  # a photograph, not an empty file
    assert load_photos(which) is images  # read once


def test_load_photos_is_rgb_and_greys_have_equal_channels():
    _require_photos("training")
    images = dict(zip((photo.name for photo in TRAINING_PHOTOS), load_photos("training")))
    greys = [name for name in ("camera.png", "coins.png", "text.png", "moon.png", "page.png") if name in images]
    assert greys  # scikit-image's grey photographs
    for grey in greys:
        assert np.array_equal(images[grey][..., 0], images[grey][..., 1])
        assert np.array_equal(images[grey][..., 0], images[grey][..., 2])
    # Coffee is brown: red above blue (channels in RGB order, not OpenCV's BGR).
    coffee = images["coffee.png"]
    assert coffee[..., 0].mean() > coffee[..., 2].mean() + 10


# ----------------------------------------------------------------------------- crops
@pytest.mark.parametrize("which", ["training", "test"])
def test_photo_texture_shape_range_and_determinism(which):
    _require_photos(which)
    for seed in range(6):
        first = photo_texture(np.random.default_rng(seed), 50, 70, which)
        again = photo_texture(np.random.default_rng(seed), 50, 70, which)
        other = photo_texture(np.random.default_rng(seed + 100), 50, 70, which)
        assert first.shape == (50, 70, 3) and first.dtype == np.float32
        assert 0 <= first.min() and first.max() <= 255
        assert np.array_equal(first, again)
        assert not np.array_equal(first, other)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    height=st.integers(1, 300),
    width=st.integers(1, 300),
    which=st.sampled_from(["training", "test"]),
)
def test_photo_texture_of_any_size_is_finite_rgb_in_range(seed, height, width, which):
    _require_photos(which)
    texture = photo_texture(np.random.default_rng(seed), height, width, which)
    assert texture.shape == (height, width, 3) and texture.dtype == np.float32
    assert np.isfinite(texture).all()
    assert 0 <= texture.min() and texture.max() <= 255


@pytest.mark.parametrize("which", ["training", "test"])
def test_photo_textures_have_real_texture(which):
    # Far more detail than a nearly textureless surface: in spread and in fine gradients.
    _require_photos(which)

    def detail(texture):
        grey = texture.mean(-1)
        return float(grey.std()), float(np.abs(np.diff(grey, axis=1)).mean() + np.abs(np.diff(grey, axis=0)).mean())

    photo = np.array([detail(photo_texture(np.random.default_rng(seed), 96, 128, which)) for seed in range(12)])
    flat = np.array([detail(_flat(np.random.default_rng(seed), 96, 128)) for seed in range(12)])
    assert np.median(photo[:, 0]) > 3 * np.median(flat[:, 0])
    assert np.median(photo[:, 1]) > 5 * np.median(flat[:, 1])
    assert (photo[:, 1] > flat[:, 1].max()).mean() >= 0.75


# ----------------------------------------------------------------------------- errors
def test_a_missing_package_is_one_clear_error(monkeypatch, no_photo_cache):
    _require_photos("test")  # then only what the patch hides is missing
    real = photos._package_folder
    monkeypatch.setattr(photos, "_package_folder", lambda package: None if package == "sklearn" else real(package))
    sklearn = [f"sklearn/{photo.path}" for photo in TEST_PHOTOS if photo.package == "sklearn"]
    others = [photo.name for photo in TEST_PHOTOS if photo.package != "sklearn"]
    assert sklearn and others
    assert "sklearn/datasets/images/china.jpg" in sklearn
    assert missing_photos("test") == sklearn
    with pytest.raises(InputError) as error:
        load_photos("test")
    message = str(error.value)
    assert all(name in message for name in sklearn)
    assert not any(name in message for name in others)  # only what is missing
    assert "bidastereo[train]" in message
    with pytest.raises(InputError, match=r"bidastereo\[train\]"):
        photo_texture(np.random.default_rng(0), 16, 16, "test")
    if not missing_photos("training"):  # the other set does not need scikit-learn
        assert len(load_photos("training")) == len(TRAINING_PHOTOS)


def test_no_package_at_all_names_every_photograph(monkeypatch, no_photo_cache):
    monkeypatch.setattr(photos, "_package_folder", lambda package: None)
    with pytest.raises(InputError) as error:
        load_photos("training")
    message = str(error.value)
    for photo in TRAINING_PHOTOS:
        assert f"{photo.package}/{photo.path}" in message
    assert "pip install 'bidastereo[train]'" in message
    # A clip that wears photographs says the same, not some error from deep inside.
    options = SceneOptions(**SMALL, frames=1, photo_textures=1.0, textureless=0.0)
    with pytest.raises(InputError, match=r"bidastereo\[train\]"):
        generate_clip(0, options)
    # Nor is a clip without photographs affected by their absence.
    assert generate_clip(0, SceneOptions(**SMALL, frames=1)).left.shape == (1, 96, 128, 3)


def test_a_clip_of_one_set_does_not_need_the_other(monkeypatch, no_photo_cache):
    _require_photos("training")
    real = photos._package_folder
    monkeypatch.setattr(photos, "_package_folder", lambda package: real(package) if package == "skimage" else None)
    generate_clip(0, SceneOptions(**SMALL, frames=1, photo_textures=1.0, photos="training"))
    if importlib.util.find_spec("skimage") is not None:  # chelsea is scikit-image's, the rest not
        with pytest.raises(InputError, match="china.jpg"):
            generate_clip(0, SceneOptions(**SMALL, frames=1, photo_textures=1.0, textureless=0.0, photos="test"))


def _crop_of(which):
    return photo_texture(np.random.default_rng(0), 8, 8, which)


@pytest.mark.parametrize("call", [missing_photos, load_photos, _crop_of])
def test_a_bad_set_name_is_an_input_error(call):
    with pytest.raises(InputError, match="'nope'"):
        call("nope")


# ----------------------------------------------------------------------------- clips
@pytest.mark.parametrize("which", ["training", "test"])
@pytest.mark.parametrize("seed", range(3))
def test_photo_textures_keep_the_ground_truth_exact(seed, which):
    _require_photos(which)
    options = SceneOptions(**SMALL, frames=2, photo_textures=1.0, photos=which, textureless=0.0, **EXACT)
    _assert_ground_truth_is_exact(generate_clip(seed, options))


def test_photo_textures_change_the_clip_and_the_set_matters():
    _require_photos("training")
    _require_photos("test")
    base = dict(**SMALL, frames=1, textureless=0.0, **EXACT)
    procedural = generate_clip(2, SceneOptions(**base))
    training = generate_clip(2, SceneOptions(**base, photo_textures=1.0))
    test = generate_clip(2, SceneOptions(**base, photo_textures=1.0, photos="test"))
    assert not np.array_equal(procedural.left, training.left)
    assert not np.array_equal(training.left, test.left)


#: sha256 of ``generate_clip(seed, SceneOptions(height=96, width=128, frames=2)).disparity``, as
#: the generator gave them before photo textures and shading existed (the disparity is numpy
#: arithmetic, so its bytes are stable; test_synthetic pins QUICK_START's the same way).
_OLD_DISPARITY_DIGESTS = {
    0: "af1e7c33d3fe70df2d0e35e01440f7f25f09d16aeb23939e73f83f16c513a2a5",
    1: "1f5bb9c944b220e794423045f972208e060054dd0178bddb56616701dbbb4d44",
    2: "0790ede89f87f43efd49fc52477e137cbf45e3119617c5ea00c1798258ebb205",
}


@pytest.mark.parametrize("seed", sorted(_OLD_DISPARITY_DIGESTS))
def test_photo_textures_and_shading_off_keep_old_seeds(seed):
    # Off, the new options draw nothing from the generator: every old seed gives its old clip,
    # and spelling the defaults out (or naming the other set) changes no byte.
    old = generate_clip(seed, SceneOptions(**SMALL, frames=2))
    assert hashlib.sha256(old.disparity.tobytes()).hexdigest() == _OLD_DISPARITY_DIGESTS[seed]
    new = generate_clip(seed, SceneOptions(**SMALL, frames=2, photo_textures=0.0, shading=0.0, photos="test"))
    for name in ("left", "right", "disparity", "visible", "flow", "flow_valid"):
        assert getattr(old, name).tobytes() == getattr(new, name).tobytes(), name


def _surface_detail(clip) -> tuple[float, float]:
    """Fine detail (what a 2-px blur removes) and smooth variation (the blurred image's gradient)
    of the left view's first frame, inside surfaces (away from depth edges)."""
    grey = clip.left[0].astype(np.float32).mean(-1)
    inside = np.hypot(*np.gradient(clip.disparity[0])) < 0.3
    inside = cv2.erode(inside.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    smooth = cv2.GaussianBlur(grey, (0, 0), 2.0)
    return float(np.abs(grey - smooth)[inside].mean()), float(np.hypot(*np.gradient(smooth))[inside].mean())


def test_shading_gives_smooth_lit_surfaces():
    base = dict(**SMALL, frames=1, **EXACT)
    def details(**options):
        return np.array([_surface_detail(generate_clip(seed, SceneOptions(**base, **options))) for seed in range(6)])

    shaded, flat, textured = details(textureless=1.0, shading=1.0), details(textureless=1.0), details(textureless=0.0)
    # Lit: the light on the relief varies across a surface, more than a faint gradient does.
    assert shaded[:, 1].mean() > 2 * flat[:, 1].mean()
    # Smooth: little fine detail, far less than textured surfaces have.
    assert shaded[:, 0].max() < 1.0
    assert shaded[:, 0].mean() < 0.35 * textured[:, 0].mean()


@pytest.mark.parametrize("seed", range(3))
def test_shading_keeps_the_ground_truth_exact(seed):
    options = SceneOptions(**SMALL, frames=2, textureless=1.0, shading=1.0, **EXACT)
    _assert_ground_truth_is_exact(generate_clip(seed, options))


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(photo_textures=1.5), "photo_textures"),
        (dict(photo_textures=-0.1), "photo_textures"),
        (dict(shading=-0.1), "shading"),
        (dict(shading=1.01), "shading"),
        (dict(photos="nope"), "photos must be one of"),
    ],
)
def test_bad_photo_and_shading_options_are_one_clear_error(options, message):
    with pytest.raises(InputError, match=message):
        SceneOptions(**options)
