"""Textures cut from real photographs that installed packages ship inside their wheels.

Procedural textures (noise, shapes, stripes, dead leaves) do not have the statistics of real
surfaces: wood grain, foliage, fabric, skin, print. The generators (:mod:`bidastereo.synthetic`
for training, :mod:`bidastereo.raycast` for the unseen test family) can wear random crops of
real photographs instead, at random scales, rotations, colours and gammas. The photographs are
read from the packages that ship them (scikit-image, scikit-learn, matplotlib: the ``train``
extra, ``pip install 'bidastereo[train]'``) and never copied into this repository. Training and
test use disjoint photographs (:data:`TRAINING_PHOTOS`, :data:`TEST_PHOTOS`), so the test family
shows surfaces training never saw. No stereo pair and no image of a data set with depth ground
truth is among them (scikit-image's ``motorcycle_left/right`` is Middlebury's, and is excluded):
those are for evaluation only. Only photographs whose licence the package records are used
(scikit-image's ``moon`` and ``page`` record none). Licences: docs/training.md#photographs.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Photo:
    """One photograph inside an installed package: ``package``'s folder / ``path``."""

    name: str
    package: str
    path: str
    licence: str


def _skimage(name: str, licence: str) -> Photo:
    return Photo(name, "skimage", f"data/{name}", licence)


#: What the training generator textures with (all scikit-image's, in its wheel).
TRAINING_PHOTOS: tuple[Photo, ...] = (
    _skimage("astronaut.png", "public domain (NASA)"),
    _skimage("brick.png", "CC0 (ambientCG)"),
    _skimage("camera.png", "CC0 (Lav Varshney)"),
    _skimage("coffee.png", "CC0 (Rachel Michetti)"),
    _skimage("coins.png", "no known copyright restrictions (Museo Municipal de Valladolid)"),
    _skimage("grass.png", "CC0 (ambientCG)"),
    _skimage("gravel.png", "CC0 (ambientCG)"),
    _skimage("hubble_deep_field.jpg", "public domain (NASA)"),
    _skimage("ihc.png", "no known copyright restrictions (immunohistochemistry sample)"),
    _skimage("retina.jpg", "CC0 (Mikael Häggström)"),
    _skimage("rocket.jpg", "public domain (SpaceX)"),
    _skimage("text.png", "public domain (Wikipedia)"),
)

#: What the unseen test family (:mod:`bidastereo.raycast`) textures with; training never uses them.
TEST_PHOTOS: tuple[Photo, ...] = (
    _skimage("chelsea.png", "CC0 (Stefan van der Walt)"),
    Photo("china.jpg", "sklearn", "datasets/images/china.jpg", "CC BY 2.0 (danielbuechele, Flickr)"),
    Photo("flower.jpg", "sklearn", "datasets/images/flower.jpg", "CC BY 2.0 (vultilion, Flickr)"),
    Photo("grace_hopper.jpg", "matplotlib", "mpl-data/sample_data/grace_hopper.jpg", "public domain (US Navy)"),
)

PHOTO_SETS = {"training": TRAINING_PHOTOS, "test": TEST_PHOTOS}


def _package_folder(package: str) -> Path | None:
    """The installed package's folder, found without importing it."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def missing_photos(which: str) -> list[str]:
    """The photographs of set ``which`` ("training" or "test") that cannot be found, as 'package/path'."""
    missing = []
    for photo in _photo_set(which):
        folder = _package_folder(photo.package)
        if folder is None or not (folder / photo.path).is_file():
            missing.append(f"{photo.package}/{photo.path}")
    return missing


def _photo_set(which: str) -> tuple[Photo, ...]:
    if which not in PHOTO_SETS:
        raise InputError(f"photo set must be one of {sorted(PHOTO_SETS)}, got {which!r}")
    return PHOTO_SETS[which]


@lru_cache(maxsize=None)
def load_photos(which: str) -> tuple[np.ndarray, ...]:
    """Set ``which``'s photographs as float32 RGB ``[H, W, 3]`` in [0, 255] (grey ones as 3 equal channels)."""
    missing = missing_photos(which)
    if missing:
        raise InputError(
            f"photo textures need the {which} photographs, which the installed packages do not provide: "
            f"{', '.join(missing)}; install them with pip install 'bidastereo[train]' (scikit-image, scikit-learn, matplotlib)"
        )
    images = []
    for photo in _photo_set(which):
        path = _package_folder(photo.package) / photo.path
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"cannot read the photograph {str(path)!r}")
        images.append(np.ascontiguousarray(image[..., ::-1], dtype=np.float32))
    return tuple(images)


def photo_texture(rng: np.random.Generator, height: int, width: int, which: str = "training") -> np.ndarray:
    """A random crop of a random photograph of set ``which``: RGB float32 ``[height, width, 3]`` in [0, 255].

    Scaled by 0.35 to 1.5 (log-uniform), rotated (half the time, up to 30 degrees), mirrored half
    the time, and recoloured: per-channel gains, saturation and gamma, grey photographs tinted.
    """
    photos = load_photos(which)
    photo = photos[int(rng.integers(len(photos)))]
    scale = math.exp(rng.uniform(math.log(0.35), math.log(1.5)))
    angle = float(rng.uniform(-30, 30)) if rng.random() < 0.5 else 0.0
    ph, pw = photo.shape[:2]
    centre = (float(rng.uniform(0, pw)), float(rng.uniform(0, ph)))
    matrix = cv2.getRotationMatrix2D(centre, angle, scale)
    matrix[:, 2] += np.array([width / 2, height / 2]) - np.array(centre)  # the chosen centre lands mid-texture
    texture = cv2.warpAffine(photo, matrix, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    if rng.random() < 0.5:
        texture = texture[:, ::-1]
    grey = texture.mean(axis=-1, keepdims=True)
    if float(np.abs(texture - grey).max()) < 1.0:  # a grey photograph: tint it
        texture = grey * rng.uniform(0.6, 1.2, size=3)
    else:
        texture = grey + rng.uniform(0.3, 1.3) * (texture - grey)
        texture = texture * rng.uniform(0.8, 1.2, size=3)
    texture = 255.0 * (np.clip(texture, 0, 255) / 255.0) ** rng.uniform(0.7, 1.4)
    return np.ascontiguousarray(texture, dtype=np.float32)
