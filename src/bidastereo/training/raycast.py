"""Stereo video of ray-cast 3D scenes, with exact ground truth: a test family apart from training.

:mod:`bidastereo.synthetic` (what the shipped model is trained on) stacks flat, textured image
layers. This module is built on a different idea, so that a model trained on one is tested on
the other for generalization, not interpolation: a perspective camera pair moves through a 3D
world (a ground plane, walls, boxes, spheres and vertical cylinders, some of them moving) and
every pixel is a ray cast into it. Depth varies continuously along the ground and over curved
surfaces, perspective foreshortens textures, a forward-moving and turning camera gives
expanding flow, and surfaces are shaded by a light, so colour edges come from texture, shape
and shading alike. Textures are solid (a function of the point in the object's own frame), so
both views see exactly the same colour of a point, and moving objects carry theirs.

The ground truth is exact: a left pixel's disparity is ``f * B / z`` with ``z`` the depth of the
surface its ray hits, and the right view is ray-cast from the right camera, not warped.
Colour is 2x2 supersampled (anti-aliased) while disparity is the pixel centre's.

Conventions are :mod:`bidastereo.synthetic`'s, and :func:`generate_scene_clip` returns its
:class:`~bidastereo.synthetic.SyntheticClip`. Nothing in the library trains on these clips:
they are for benchmarks and tests (``benchmarks/quality.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .photos import PHOTO_SETS, load_photos
from .synthetic import SyntheticClip


@dataclass(frozen=True)
class RaycastOptions:
    """What a ray-cast clip looks like; distances in metres, disparities in pixels."""

    height: int = 256
    width: int = 320
    frames: int = 20
    objects: tuple[int, int] = (3, 8)  # fewest and most boxes, spheres and cylinders
    near_disparity: tuple[float, float] = (0.06, 0.14)  # disparity 2 m ahead, a fraction of the width (the baseline)
    noise: float = 1.5  # std of the per-frame sensor noise, grey levels
    # Real surfaces: probability that a shape wears a real photograph (bidastereo.photos, the
    # "test" set, which training never sees; needs the train extra) instead of a solid texture.
    photo_textures: float = 0.0
    photos: str = "test"

    def __post_init__(self) -> None:
        if self.height < 16 or self.width < 16:
            raise InputError(f"ray-cast frames must be at least 16x16 pixels, got {self.height}x{self.width}")
        if self.frames < 1:
            raise InputError(f"a ray-cast clip needs at least 1 frame, got {self.frames}")
        if not 0 <= self.objects[0] <= self.objects[1]:
            raise InputError(f"objects must be (fewest, most) with 0 <= fewest <= most, got {self.objects}")
        if not 0 <= self.photo_textures <= 1:
            raise InputError(f"photo_textures must be a probability in [0, 1], got {self.photo_textures}")
        if self.photos not in PHOTO_SETS:
            raise InputError(f"photos must be one of {sorted(PHOTO_SETS)}, got {self.photos!r}")
        low, high = self.near_disparity
        if not 0 < low <= high < 0.5:
            raise InputError(f"near_disparity must be (low, high) with 0 < low <= high < 0.5, got {self.near_disparity}")


@dataclass(frozen=True)
class _Shape:
    kind: str  # "plane", "box", "sphere", "cylinder"
    centre: np.ndarray  # world position at frame 0 (a point on the plane)
    velocity: np.ndarray  # metres per frame
    size: np.ndarray  # plane: normal; box: half extents; sphere: (r, 0, 0); cylinder: (r, half height, 0)
    yaw: float  # rotation about the vertical axis (boxes)
    texture: tuple  # (kind, scale, palette [k, 3], seed)

    def origin(self, t: int) -> np.ndarray:
        return self.centre + self.velocity * t


def generate_scene_clip(seed: int, options: RaycastOptions | None = None) -> SyntheticClip:
    """Render the ray-cast clip of ``seed``: the same seed and options always give the same clip."""
    options = options or RaycastOptions()
    rng = np.random.default_rng([seed, 3])
    height, width, frames = options.height, options.width, options.frames
    focal = width * rng.uniform(0.8, 1.25)
    baseline = rng.uniform(*options.near_disparity) * width * 2.0 / focal  # d = f B / z at z = 2 m
    camera_height = rng.uniform(0.8, 2.0)  # the ground is the plane y = camera_height (y points down)
    cameras = _camera_path(rng, frames)
    travel = float(np.linalg.norm(cameras[-1][0]))
    shapes = _make_world(rng, options, camera_height, travel)
    light = _unit(np.array([rng.uniform(-1, 1), -1.0, rng.uniform(-1, 0.5)]))
    gain = rng.uniform(0.9, 1.1, size=(2, 3))  # per-view colour response
    left_images, right_images, disparities, visible = [], [], [], []
    right_hits = []
    for t, (position, yaw) in enumerate(cameras):
        rotation = _yaw_matrix(yaw)
        views = []
        for view, offset in enumerate((0.0, baseline)):
            centre = position + rotation @ np.array([offset, 0.0, 0.0])
            colour = _render_colour(shapes, t, centre, rotation, focal, height, width, light)
            colour = colour * gain[view] + rng.normal(0, options.noise, colour.shape)
            views.append(np.clip(np.round(colour), 0, 255).astype(np.uint8))
            depth, ids, local = _cast(shapes, t, centre, rotation, focal, (height, width), *_pixel_grid(height, width, 1))
            if view == 0:
                left_depth, left_ids = depth, ids
            else:
                right_hits.append((depth, ids, local, centre, rotation))
        left_images.append(views[0])
        right_images.append(views[1])
        disparity = (focal * baseline / left_depth).astype(np.float32)
        disparities.append(disparity)
        visible.append(_seen_in_right(disparity, left_depth, left_ids, right_hits[-1][0], right_hits[-1][1]))
    flows, flow_valid = _right_flows(shapes, right_hits, focal, height, width)
    return SyntheticClip(
        left=np.stack(left_images), right=np.stack(right_images), disparity=np.stack(disparities),
        visible=np.stack(visible), flow=flows, flow_valid=flow_valid,
    )


# ----------------------------------------------------------------------------- world
def _make_world(rng: np.random.Generator, options: RaycastOptions, camera_height: float, travel: float) -> list[_Shape]:
    """A ground plane, a far wall, maybe side walls, and boxes, spheres and cylinders on the ground,
    all at least 2 m ahead of where the camera ends (``travel`` metres from its start)."""
    still = np.zeros(3)
    shapes = [
        _Shape("plane", np.array([0.0, camera_height, 0.0]), still, np.array([0.0, -1.0, 0.0]), 0.0, _texture(rng, options, ground=True)),
        _Shape("plane", np.array([0.0, 0.0, travel + rng.uniform(12, 40)]), still, np.array([0.0, 0.0, -1.0]), 0.0, _texture(rng, options)),
    ]
    for side in (-1.0, 1.0):
        if rng.random() < 0.5:
            shapes.append(_Shape("plane", np.array([side * rng.uniform(2.5, 6), 0.0, 0.0]), still,
                                 np.array([-side, 0.0, 0.0]), 0.0, _texture(rng, options)))
    for _ in range(int(rng.integers(options.objects[0], options.objects[1] + 1))):
        kind = str(rng.choice(["box", "sphere", "cylinder"]))
        distance = travel + 2.0 * (15.0 / 2.0) ** rng.random()  # log-uniform from 2 to 15 m ahead of the end
        x = rng.uniform(-0.8, 0.8) * distance * 0.6
        moving = rng.random() < 0.35
        velocity = np.array([rng.normal(0, 0.04), 0.0, rng.normal(0, 0.04)]) if moving else still
        if kind == "box":
            half = rng.uniform(0.2, 1.0, size=3) * np.array([1.0, 1.2, 1.0])
            centre = np.array([x, camera_height - half[1] * rng.uniform(0.6, 1.0), distance])
            size = half
        elif kind == "sphere":
            radius = rng.uniform(0.2, 0.9)
            centre = np.array([x, camera_height - radius * rng.uniform(0.7, 1.0), distance])
            size = np.array([radius, 0.0, 0.0])
        else:
            radius, half_height = rng.uniform(0.1, 0.6), rng.uniform(0.3, 1.5)
            centre = np.array([x, camera_height - half_height, distance])
            size = np.array([radius, half_height, 0.0])
        shapes.append(_Shape(kind, centre, velocity, size, float(rng.uniform(0, math.pi)), _texture(rng, options)))
    return shapes


def _camera_path(rng: np.random.Generator, frames: int) -> list[tuple[np.ndarray, float]]:
    """Camera position and yaw per frame: forward motion, a slow turn, a sideways drift, a bob."""
    forward = rng.uniform(0.0, 0.12)
    turn = rng.normal(0, 0.008)
    drift = rng.normal(0, 0.02)
    bob = rng.uniform(0, 0.01)
    path, position, yaw = [], np.array([0.0, 0.0, 0.0]), float(rng.normal(0, 0.1))
    for t in range(frames):
        path.append((position + np.array([0.0, bob * math.sin(t * 0.9), 0.0]), yaw))
        position = position + _yaw_matrix(yaw) @ np.array([drift, 0.0, forward])
        yaw += turn
    return path


def _texture(rng: np.random.Generator, options: RaycastOptions, ground: bool = False) -> tuple:
    """A solid texture: kind, spatial scale (metres), a colour palette and a noise seed; or a
    photograph: ``("photo", metres per photo pixel, the recoloured photo, 0)``."""
    kinds = ["noise", "marble", "tiles", "rings", "plain"]
    kind = str(rng.choice(kinds, p=[0.35, 0.2, 0.25 if not ground else 0.35, 0.1, 0.1 if not ground else 0.0]))
    muted = rng.uniform(0.2, 1.0)
    palette = rng.uniform(20, 235, size=(3, 3))
    palette = muted * palette + (1 - muted) * palette.mean(axis=1, keepdims=True)
    texture = kind, float(rng.uniform(0.05, 0.6)), palette, int(rng.integers(1 << 30))
    if options.photo_textures and rng.random() < options.photo_textures:
        photos = load_photos(options.photos)
        photo = photos[int(rng.integers(len(photos)))]
        grey = photo.mean(axis=-1, keepdims=True)
        recoloured = np.clip((grey + rng.uniform(0.5, 1.2) * (photo - grey)) * rng.uniform(0.8, 1.2, size=3), 0, 255)
        texture = "photo", float(rng.uniform(0.004, 0.015)), recoloured.astype(np.float32), 0
    return texture


# ----------------------------------------------------------------------------- ray casting
def _pixel_grid(height: int, width: int, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-plane coordinates of ``samples x samples`` points per pixel (at the centre for 1)."""
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    ys = (np.arange(height)[:, None] + offsets[None, :]).reshape(-1)
    xs = (np.arange(width)[:, None] + offsets[None, :]).reshape(-1)
    grid_y, grid_x = np.meshgrid(ys, xs, indexing="ij")
    return grid_x, grid_y


def _cast(shapes, t, centre, rotation, focal, image_size, xs, ys):
    """Depth along the optical axis, shape id and hit point in the shape's frame, per ray
    through the image points ``xs``/``ys`` of an image of ``image_size`` (height, width)."""
    principal_y, principal_x = (image_size[0] - 1) / 2, (image_size[1] - 1) / 2
    directions = np.stack([(xs - principal_x) / focal, (ys - principal_y) / focal, np.ones_like(xs)], -1)
    world = directions @ rotation.T  # camera -> world; the camera-frame z of a hit is its ray parameter
    best = np.full(xs.shape, np.inf)
    ids = np.full(xs.shape, -1, np.int32)
    for index, shape in enumerate(shapes):
        distance = _intersect(shape, centre - shape.origin(t), world)
        closer = distance < best
        best[closer] = distance[closer]
        ids[closer] = index
    local = centre + best[..., None] * world  # world hit points ...
    for index, shape in enumerate(shapes):
        where = ids == index
        local[where] -= shape.origin(t)  # ... in each shape's own (translated) frame
    if np.any(ids < 0):  # cannot happen with the far wall in front of the camera, but never return inf
        best[ids < 0] = 1e3
    return best, ids, local


def _intersect(shape: _Shape, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Smallest positive ray parameter of the hit with ``shape`` (``inf`` for none); the ray is
    ``origin + s * direction`` in the shape's frame (origin already relative to the shape)."""
    inf = np.full(directions.shape[:-1], np.inf)
    if shape.kind == "plane":
        normal = shape.size
        denominator = directions @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -(origin @ normal) / denominator
        return np.where((s > 1e-6) & np.isfinite(s), s, inf)
    if shape.kind == "sphere":
        radius = shape.size[0]
        a = np.einsum("...i,...i->...", directions, directions)
        b = 2 * directions @ origin
        c = origin @ origin - radius**2
        return _nearest_root(a, b, c, inf)
    if shape.kind == "cylinder":
        radius, half_height = shape.size[0], shape.size[1]
        dx, dy, dz = directions[..., 0], directions[..., 1], directions[..., 2]
        a = dx**2 + dz**2
        b = 2 * (origin[0] * dx + origin[2] * dz)
        c = origin[0] ** 2 + origin[2] ** 2 - radius**2
        side = _nearest_root(a, b, c, inf)
        side = np.where(np.abs(origin[1] + side * dy) <= half_height, side, inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            cap = (-half_height - origin[1]) / dy  # the top cap (y points down)
        on_cap = (cap > 1e-6) & ((origin[0] + cap * dx) ** 2 + (origin[2] + cap * dz) ** 2 <= radius**2)
        return np.minimum(side, np.where(on_cap, cap, inf))
    # box: slabs in the box's yawed frame
    turn = _yaw_matrix(shape.yaw).T
    o, d = turn @ origin, directions @ turn.T
    with np.errstate(divide="ignore", invalid="ignore"):
        low = (-shape.size - o) / d
        high = (shape.size - o) / d
    enter = np.nanmax(np.minimum(low, high), axis=-1)
    leave = np.nanmin(np.maximum(low, high), axis=-1)
    hit = (leave >= enter) & (leave > 1e-6)
    return np.where(hit, np.where(enter > 1e-6, enter, leave), inf)


def _nearest_root(a, b, c, inf):
    discriminant = b**2 - 4 * a * c
    root = np.sqrt(np.maximum(discriminant, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        near, far = (-b - root) / (2 * a), (-b + root) / (2 * a)
    s = np.where(near > 1e-6, near, far)
    return np.where((discriminant >= 0) & (s > 1e-6), s, inf)


def _normals(shapes, ids, local):
    """Unit surface normals (world frame) at hit points given in each shape's frame."""
    normals = np.zeros_like(local)
    for index, shape in enumerate(shapes):
        where = ids == index
        if not where.any():
            continue
        p = local[where]
        if shape.kind == "plane":
            n = np.broadcast_to(shape.size, p.shape)
        elif shape.kind == "sphere":
            n = p
        elif shape.kind == "cylinder":
            n = np.where((p[:, 1] < -shape.size[1] + 1e-4)[:, None], np.array([0.0, -1.0, 0.0]), p * np.array([1.0, 0.0, 1.0]))
        else:
            turn = _yaw_matrix(shape.yaw)
            q = p @ turn  # into the box frame
            face = np.argmax(np.abs(q) / shape.size, axis=1)
            n = np.zeros_like(q)
            n[np.arange(len(q)), face] = np.sign(q[np.arange(len(q)), face])
            n = n @ turn.T
        normals[where] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    return normals


def _render_colour(shapes, t, centre, rotation, focal, height, width, light) -> np.ndarray:
    """Anti-aliased colour ``[H, W, 3]`` float: 2x2 rays per pixel, Lambertian shading."""
    samples = 2
    xs, ys = _pixel_grid(height, width, samples)
    _, ids, local = _cast(shapes, t, centre, rotation, focal, (height, width), xs, ys)
    colour = np.zeros(local.shape, np.float64)
    normals = _normals(shapes, ids, local)
    for index, shape in enumerate(shapes):
        where = ids == index
        if where.any():
            colour[where] = _solid_texture(shape.texture, local[where])
    shading = 0.45 + 0.55 * np.clip(-(normals @ light), 0, 1)  # ambient plus a directional light
    colour = colour * shading[..., None]
    return colour.reshape(height, samples, width, samples, 3).mean(axis=(1, 3))


# ----------------------------------------------------------------------------- textures
def _solid_texture(texture: tuple, points: np.ndarray) -> np.ndarray:
    """RGB of a solid texture at points ``[N, 3]`` (metres, in the shape's frame)."""
    kind, scale, palette, seed = texture
    p = points / scale
    if kind == "photo":
        return _photo_at(palette, p)
    if kind == "plain":
        value = 0.5 + 0.1 * _noise3(p * 0.5, seed, 2)
    elif kind == "noise":
        value = _noise3(p, seed, 4)
    elif kind == "marble":
        value = 0.5 + 0.5 * np.sin(p[:, 0] * 2.0 + 6.0 * _noise3(p * 0.5, seed, 3))
    elif kind == "rings":
        value = 0.5 + 0.5 * np.sin(np.linalg.norm(p[:, [0, 2]], axis=1) * 4.0 + 3.0 * _noise3(p, seed, 2))
    else:  # tiles: a 3D checker with grout and a little noise
        cells = np.floor(p * 0.5).astype(np.int64)
        value = ((cells.sum(axis=1) % 2) * 0.7 + 0.15 + 0.15 * _noise3(p * 2, seed, 2))
    value = np.clip(value, 0, 1)
    stops = np.array([0.0, 0.5, 1.0])
    return np.stack([np.interp(value, stops, palette[:, c]) for c in range(3)], axis=-1)


def _photo_at(photo: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """RGB of ``photo`` at points ``[N, 3]`` in photo pixels: projected along (-0.7, -0.7, 1), which
    no axis-aligned plane contains, and the photo mirrored at its borders to tile space."""
    u = pixels[:, 0] + 0.7 * pixels[:, 2]
    v = pixels[:, 1] + 0.7 * pixels[:, 2]
    height, width = photo.shape[:2]
    xs, ys = _mirror(u, width), _mirror(v, height)
    x0 = np.minimum(np.floor(xs).astype(np.int64), width - 2)
    y0 = np.minimum(np.floor(ys).astype(np.int64), height - 2)
    fx, fy = (xs - x0)[:, None], (ys - y0)[:, None]
    top = photo[y0, x0] * (1 - fx) + photo[y0, x0 + 1] * fx
    bottom = photo[y0 + 1, x0] * (1 - fx) + photo[y0 + 1, x0 + 1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float64)  # bilinear


def _mirror(x: np.ndarray, size: int) -> np.ndarray:
    """``x`` folded into ``[0, size - 1]`` by mirroring at both ends (a triangle wave)."""
    period = 2.0 * (size - 1)
    return (size - 1) - np.abs(np.mod(x, period) - (size - 1))


def _noise3(points: np.ndarray, seed: int, octaves: int) -> np.ndarray:
    """Fractal value noise in [0, 1] on a hashed integer lattice, trilinearly interpolated."""
    total, weight_sum = np.zeros(len(points)), 0.0
    for octave in range(octaves):
        q = points * (2.0**octave)
        base = np.floor(q)
        f = q - base
        f = f * f * (3 - 2 * f)  # smoothstep: no creases at cell borders
        cell = base.astype(np.int64)
        weights = ((1 - f[:, 0], f[:, 0]), (1 - f[:, 1], f[:, 1]), (1 - f[:, 2], f[:, 2]))
        # The hash of a lattice point is (x * a) ^ (y * b) ^ (z * c) ^ seed: one term per axis and corner.
        terms = [(cell[:, axis] * prime, (cell[:, axis] + 1) * prime) for axis, prime in enumerate(_PRIMES)]
        value = np.zeros(len(points))
        for i in (0, 1):
            for j in (0, 1):
                xy = terms[0][i] ^ terms[1][j] ^ (seed + octave)
                w = weights[0][i] * weights[1][j]
                for k in (0, 1):
                    value += w * weights[2][k] * _mix(xy ^ terms[2][k])
        weight = 0.55**octave
        total += weight * value
        weight_sum += weight
    return total / weight_sum


_PRIMES = (73856093, 19349663, 83492791)


def _mix(h: np.ndarray) -> np.ndarray:
    """A value in [0, 1) from a combined lattice hash (bits mixed so neighbours are unrelated)."""
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFFFF) / float(0x1000000)


# ----------------------------------------------------------------------------- ground truth
def _seen_in_right(disparity, left_depth, left_ids, right_depth, right_ids) -> np.ndarray:
    """Left pixels whose surface point is the one the right view sees at ``x - d`` (same shape,
    same depth within 1%), inside the right frame."""
    height, width = disparity.shape
    xs = np.arange(width)[None, :] - disparity
    inside = (xs >= 0) & (xs <= width - 1)
    rows = np.arange(height)[:, None]
    column = np.clip(np.round(xs), 0, width - 1).astype(int)
    same = (right_ids[rows, column] == left_ids) & (np.abs(right_depth[rows, column] - left_depth) < 0.01 * left_depth + 0.02)
    return inside & same


def _right_flows(shapes, hits, focal, height, width) -> tuple[np.ndarray, np.ndarray]:
    """Right-view flow t -> t+1: each pixel's surface point (moving with its shape) reprojected."""
    pairs = max(len(hits) - 1, 0)
    flows = np.zeros((pairs, height, width, 2), np.float32)
    valid = np.zeros((pairs, height, width), bool)
    xs, ys = _pixel_grid(height, width, 1)
    for t in range(pairs):
        _, ids, local, _, _ = hits[t]
        next_depth, next_ids, _, next_centre, next_rotation = hits[t + 1]
        world = local.copy()
        for index, shape in enumerate(shapes):
            world[ids == index] += shape.origin(t + 1)
        camera = (world - next_centre) @ next_rotation  # world -> next right camera frame
        z = camera[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = focal * camera[..., 0] / z + (width - 1) / 2
            v = focal * camera[..., 1] / z + (height - 1) / 2
        flows[t, ..., 0] = u - xs
        flows[t, ..., 1] = v - ys
        inside = (z > 1e-3) & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        tu = np.clip(np.nan_to_num(np.round(u)), 0, width - 1).astype(int)
        tv = np.clip(np.nan_to_num(np.round(v)), 0, height - 1).astype(int)
        seen = (next_ids[tv, tu] == ids) & (np.abs(next_depth[tv, tu] - z) < 0.02 * np.abs(z) + 0.02)
        valid[t] = inside & seen
        flows[t][~np.isfinite(flows[t])] = 0.0
    return flows, valid


def _yaw_matrix(yaw: float) -> np.ndarray:
    cos, sin = math.cos(yaw), math.sin(yaw)
    return np.array([[cos, 0.0, sin], [0.0, 1.0, 0.0], [-sin, 0.0, cos]])


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)
