"""A batched RGB-D + segmentation camera: a JAX ray caster of the scene's own box and plane geoms.

Owns `CameraConfig` (static: resolution, vertical field of view, clipping, lighting, background), `Frame`
(rgb, depth, segmentation) and the pure functions `pixel_rays`, `project`, `cast` (nearest hit per pixel)
and `render` (one shaded view of one instance from plain arrays); for the insertion scene, `SceneCameras`
(what its two MJCF cameras, `overview` and `wrist`, need from the compiled model; static) with
`render_camera` / `render_views` (from an `(mjx.Model, mjx.Data)` pair of one instance; vmap for a batch)
and the part's surface finish by material (`MATERIAL_FINISH`, `part_finish`); what a source sees of it
(`SensedFrame`, `sensed`) and the rollout's camera settings (`RolloutCamera`). The checks against C MuJoCo's
GL renderer and the pixel size of a fixture shift are `envs.camera_check`. It must not import proposals,
experiments or the environment, hold state, or do I/O.

Why a ray caster of our own: `mujoco.mjx.render` needs MuJoCo Warp, which is not available, and `mjx.ray`
casts one ray per call. Every collision geom of the scene is a box and the table is a plane, so exact
ray-box (slab test in the box's frame) and ray-plane intersection is the whole renderer.

Conventions (MuJoCo's, so that `mujoco.Renderer` and `mujoco.mj_ray` agree with it pixel for pixel):

* the camera looks along -z of its frame with +y up; `camera_xmat`'s columns are its axes in the world;
  the vertical field of view is `fovy_deg`, the horizontal one follows from width / height (or a pinhole's
  own `CameraConfig.intrinsics`, fx, fy, cx, cy as a RealSense reports them: the digital twin's cameras);
* row 0 is the top of the image; a pixel's ray passes through its centre;
* `depth` is the distance **along the optical axis** (as MuJoCo's depth buffer), not along the ray: each
  pixel's direction from `pixel_rays` has a unit component along the optical axis, so the ray parameter
  of a hit is its depth, and `mujoco.mj_ray` with the same direction returns the same number;
* a surface is drawn where its entry point lies in `[near_m, far_m]` of depth (a box the near plane cuts
  is not capped); background pixels have depth `far_m` (MuJoCo's depth buffer there) and id -1;
* planes are one-sided and finite where their size is > 0 (size 0: infinite), as in `mj_ray`;
* geoms with alpha == 0 are never hit (as `mj_ray` and MuJoCo's renderer skip them); `skip_geoms` drops
  geoms statically (they cost nothing);
* ties in distance go to the lower geom id, as in `mj_ray`.

Shading: one directional light (Lambert), ambient, and an optional Blinn-Phong highlight per geom
(`specular` in [0, 1], `shininess` in [0, 1] mapped to the exponent 128 x shininess as MuJoCo's OpenGL
materials do), so a metal part can look shiny and a rubber one matte. No shadows, textures or
reflections: a textured material is drawn in its texture's mean colour.

Memory and speed, measured with `benchmarks/camera_throughput.py` on the 2-core Xeon VM (CPU time per
frame, so that other jobs on the machine do not count; 64 x 64, batch 1024):

* Intersecting every ray with every geom at once (`cast(..., all_at_once=True)`: a (geoms, rays) block
  per instance, (batch, geoms, rays) under `vmap`, then its argmin) needs XLA temporaries that grow with
  the geom count: 1.3 MB per instance with the 80 geoms of six ports (1.3 GB at batch 1024), against
  0.10 MB for the scan, and it was slower there too (2.0 against 1.45 ms per frame); with one port (15
  geoms) it was faster (0.21 against 0.29 ms) at 2.8x the memory. The scan's memory does not grow with
  the geom count, so it is the one used.
* So the geoms are folded in a `lax.scan` carrying only the nearest depth and geom id per ray (two (R,)
  arrays), `geoms_per_pass` geoms unrolled per step, each geom one fused elementwise loop over the rays.
  1, 2, 4 and 8 per pass were within 10% of each other on the CPU and compile time grows with it; 16
  and 80 (everything unrolled) were 1.7x and 16x slower than 1 in an earlier sweep. 2 is the default.
* A second pass shades each ray from its winning geom alone: per-geom columns gathered by id, the face
  normal from the hit point, Lambert + ambient + Blinn-Phong. With few geoms it dominates on the CPU
  (one port, 64 x 64: 0.15 ms cast, 0.5 ms shading per frame), because XLA's CPU backend materialises
  each vmapped gather; with 80 geoms the cast does (1.45 of 2.0 ms).
* Per-frame cost grows with the batch on the CPU (six ports, 64 x 64: 1.3 ms at 64 instances, 2.0 ms
  at 1024) as the per-ray carries leave the cache; a CPU caller that renders large batches can split
  them with `jax.lax.map(..., batch_size=...)`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.scene import MATERIALS

GEOM_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
GEOM_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SUPPORTED_GEOM_TYPES = (GEOM_PLANE, GEOM_BOX)
BACKGROUND_ID = -1

# MuJoCo's default material (a geom without one): specular 0.5, shininess 0.5.
DEFAULT_SPECULAR = 0.5
DEFAULT_SHININESS = 0.5
_SHININESS_EXPONENT = 128.0  # OpenGL's GL_SHININESS range, as MuJoCo maps its shininess in [0, 1]
# A direction component this small is replaced by it (with its sign) before the slab test's division, so
# that a ray parallel to a face gives +-huge, never 0 x inf = NaN.
_TINY_DIRECTION = 1e-30


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """One camera's image and optics. Hashable: a static argument of jitted code.

    `light_direction` is the direction the light travels, in world axes (it need not be unit length);
    `ambient` and `diffuse` weight the base colour, and a pixel is clipped to 1 before it becomes uint8.
    `geoms_per_pass` is how many geoms one step of the intersection loop tests at once: it changes speed
    and memory, never the image.
    """

    width: int = 64  # pixels
    height: int = 64
    fovy_deg: float = 45.0  # vertical field of view
    near_m: float = 0.005  # clipping, along the optical axis
    far_m: float = 2.0
    light_direction: tuple = (0.3, 0.5, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    background_rgb: tuple = (0.0, 0.0, 0.0)  # in [0, 1]
    geoms_per_pass: int = 2
    # A pinhole camera's own intrinsics instead of the symmetric field of view: (fx, fy, cx, cy) in pixels,
    # OpenCV's and librealsense's convention (the principal point measured from the centre of the top-left
    # pixel), no distortion. None: `fovy_deg` with the principal point at the image centre (MuJoCo's cameras).
    intrinsics: tuple | None = None

    def __post_init__(self):
        def fail(field, limit, value):
            raise ValueError(f"CameraConfig.{field} must be {limit}, got {value!r}")

        def is_int(value):
            return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))

        def is_real(value):
            return (isinstance(value, (int, float, np.integer, np.floating))
                    and not isinstance(value, (bool, np.bool_)) and math.isfinite(value))

        for name in ("width", "height"):
            value = getattr(self, name)
            if not (is_int(value) and 4 <= value <= 1024):
                fail(name, "an integer in [4, 1024]", value)
        if not (is_real(self.fovy_deg) and 0 < self.fovy_deg < 170):
            fail("fovy_deg", "a number of degrees in (0, 170)", self.fovy_deg)
        if not (is_real(self.near_m) and self.near_m > 0):
            fail("near_m", "a finite number > 0", self.near_m)
        if not (is_real(self.far_m) and self.far_m > self.near_m):
            fail("far_m", f"a finite number > near_m = {self.near_m!r}", self.far_m)
        light = self.light_direction
        if not (isinstance(light, tuple) and len(light) == 3 and all(is_real(v) for v in light)
                and math.hypot(*light) > 1e-9):
            fail("light_direction", "a tuple of 3 finite numbers, not all 0", light)
        for name in ("ambient", "diffuse"):
            value = getattr(self, name)
            if not (is_real(value) and 0 <= value <= 1):
                fail(name, "a number in [0, 1]", value)
        background = self.background_rgb
        if not (isinstance(background, tuple) and len(background) == 3
                and all(is_real(v) and 0 <= v <= 1 for v in background)):
            fail("background_rgb", "a tuple of 3 numbers in [0, 1]", background)
        if not (is_int(self.geoms_per_pass) and 1 <= self.geoms_per_pass <= 4096):
            fail("geoms_per_pass", "an integer in [1, 4096]", self.geoms_per_pass)
        if self.intrinsics is not None:
            k = self.intrinsics
            if not (isinstance(k, tuple) and len(k) == 4 and all(is_real(v) for v in k) and k[0] > 0 and k[1] > 0):
                fail("intrinsics", "None or a tuple (fx, fy, cx, cy) of finite numbers in pixels, fx and fy > 0", k)

    @property
    def tan_half_fovy(self) -> float:
        return math.tan(math.radians(self.fovy_deg) / 2)

    @property
    def pinhole(self) -> tuple:
        """(fx, fy, cx, cy) in pixels (OpenCV's convention): `intrinsics`, or those of `fovy_deg` with square
        pixels and the principal point at the image centre."""
        if self.intrinsics is not None:
            return tuple(float(v) for v in self.intrinsics)
        tan_y = self.tan_half_fovy
        tan_x = tan_y * self.width / self.height
        return (self.width / (2 * tan_x), self.height / (2 * tan_y), (self.width - 1) / 2, (self.height - 1) / 2)


class Frame(NamedTuple):
    """One view. Under `vmap` every field gains the batch axes in front."""

    rgb: jax.Array  # (H, W, 3) uint8
    depth: jax.Array  # (H, W) float32, m along the optical axis; far_m where nothing is hit
    segmentation: jax.Array  # (H, W) int32, the geom id hit; -1 where nothing is


class SensedFrame(NamedTuple):
    """What a proposal source sees of one view: colour and depth, never the segmentation (that is the
    renderer's ground truth)."""

    rgb: jax.Array  # (H, W, 3) uint8
    depth: jax.Array  # (H, W) float32, m along the optical axis; far_m where nothing is hit


def sensed(views: "Views") -> "Views":
    """The views as a source may see them: `SensedFrame`s (segmentation dropped)."""
    return Views(*(SensedFrame(rgb=frame.rgb, depth=frame.depth) for frame in views))


@dataclasses.dataclass(frozen=True)
class RolloutCamera:
    """The scene's two cameras inside the rollout (`envs.insertion.EnvConfig.camera`): both views'
    resolution and how often they are rendered. The rate must divide the control rate (frames are rendered at
    the first sample of every `control rate / rate_hz` samples). Hashable: part of the static config."""

    width: int = 32  # pixels; >= 64 on an accelerator (the fixture shift spans several pixels there)
    height: int = 32
    rate_hz: float = 10.0

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and 4 <= value <= 1024):
                raise ValueError(f"RolloutCamera.{name} must be an integer in [4, 1024], got {value!r}")
        rate = self.rate_hz
        if not (isinstance(rate, (int, float)) and not isinstance(rate, bool) and math.isfinite(rate)
                and 0 < rate <= 1000):
            raise ValueError(f"RolloutCamera.rate_hz must be a number in (0, 1000] Hz, got {rate!r}")

    def period_samples(self, control_dt_s: float) -> int:
        """Control samples per frame; the rate must divide the control rate."""
        period = 1.0 / (self.rate_hz * control_dt_s)
        samples = int(round(period))
        if samples < 1 or abs(period - samples) > 1e-6 * max(period, 1.0):
            raise ValueError(f"RolloutCamera.rate_hz must divide the control rate {1 / control_dt_s:g} Hz "
                             f"(a whole number of samples per frame), got {self.rate_hz!r} Hz")
        return samples


# --------------------------------------------------------------------------------------------- geometry


def _pixel_offsets(config: CameraConfig, dtype) -> np.ndarray:
    """(H, W, 2) each pixel centre's (u, v): its ray in the camera's frame is (u, v, -1). Row 0 is the top."""
    if config.intrinsics is None:
        tan_y = config.tan_half_fovy
        tan_x = tan_y * config.width / config.height
        u = (2 * (np.arange(config.width) + 0.5) / config.width - 1) * tan_x
        v = (1 - 2 * (np.arange(config.height) + 0.5) / config.height) * tan_y
    else:  # x right and y down in the optical frame are +x and -y of MuJoCo's camera frame
        fx, fy, cx, cy = config.pinhole
        u = (np.arange(config.width) - cx) / fx
        v = -(np.arange(config.height) - cy) / fy
    grid_u, grid_v = np.meshgrid(u, v)
    return np.stack([grid_u, grid_v], axis=-1).astype(dtype)


def pixel_rays(config: CameraConfig, camera_xmat) -> jax.Array:
    """(H, W, 3) world directions of every pixel's ray through its centre; each has a unit component along
    the optical axis, so `origin + depth * direction` is the point at that depth."""
    camera_xmat = jnp.asarray(camera_xmat)
    pixels = jnp.asarray(_pixel_offsets(config, np.dtype(camera_xmat.dtype)))
    return pixels[..., :1] * camera_xmat[:, 0] + pixels[..., 1:] * camera_xmat[:, 1] - camera_xmat[:, 2]


def project(config: CameraConfig, camera_pos, camera_xmat, points) -> jax.Array:
    """(..., 2) continuous pixel coordinates (column, row) of world `points` (..., 3); pixel (c, r) covers
    [c, c + 1) x [r, r + 1), so a point on pixel c's ray projects to c + 0.5. Points behind the camera give
    meaningless values (their depth, `-(camera frame z)`, is <= 0)."""
    local = (jnp.asarray(points) - camera_pos) @ camera_xmat  # camera frame: R^T (p - c)
    depth = -local[..., 2]
    if config.intrinsics is None:
        tan_y = config.tan_half_fovy
        tan_x = tan_y * config.width / config.height
        column = (local[..., 0] / (depth * tan_x) + 1) * config.width / 2
        row = (1 - local[..., 1] / (depth * tan_y)) * config.height / 2
    else:
        fx, fy, cx, cy = config.pinhole
        column = fx * local[..., 0] / depth + cx + 0.5
        row = -fy * local[..., 1] / depth + cy + 0.5
    return jnp.stack([column, row], axis=-1)


def _safe(component):
    return jnp.where(jnp.abs(component) < _TINY_DIRECTION, jnp.where(component < 0, -_TINY_DIRECTION,
                                                                      _TINY_DIRECTION), component)


class _Rays(NamedTuple):
    """Every pixel's ray, `origin + t (u x + v y - z)` with (x, y, z) the camera's axes in the world: the
    pixel offsets u, v (R,) are static, so a ray's component along any world vector `a` costs two
    multiply-adds per ray, `u (x . a) + v (y . a) - z . a`, with the dot products once per geom."""

    origin: jax.Array  # (3,)
    axes: jax.Array  # (3, 3) camera_xmat: columns x, y, z
    u: np.ndarray  # (R,)
    v: np.ndarray  # (R,)

    def along(self, vector):
        x_dot, y_dot, z_dot = vector @ self.axes
        return self.u * x_dot + self.v * y_dot - z_dot


def _rays(config: CameraConfig, camera_pos, camera_xmat, dtype) -> _Rays:
    pixels = _pixel_offsets(config, np.dtype(dtype))
    return _Rays(jnp.asarray(camera_pos, dtype), jnp.asarray(camera_xmat, dtype), pixels[..., 0].reshape(-1),
                 pixels[..., 1].reshape(-1))


def _box_distance(rays: _Rays, center, rotation, half_size, visible, near, far):
    """(R,) entry distance of every ray into one box (inf: no hit in [near, far]): the slab test.

    The box's own numbers are scalars (per-instance values under `vmap`); the expression is one fused
    elementwise loop over the rays.
    """
    offset = rays.origin - center
    t_enter, t_exit = None, None
    for axis in range(3):
        face = rotation[:, axis]  # the box's axis in the world
        origin_along = jnp.dot(offset, face)
        inverse = 1 / _safe(rays.along(face))
        t_low = (-half_size[axis] - origin_along) * inverse
        t_high = (half_size[axis] - origin_along) * inverse
        near_face, far_face = jnp.minimum(t_low, t_high), jnp.maximum(t_low, t_high)
        t_enter = near_face if t_enter is None else jnp.maximum(t_enter, near_face)
        t_exit = far_face if t_exit is None else jnp.minimum(t_exit, far_face)
    hit = (t_enter <= t_exit) & (t_enter >= near) & (t_enter <= far) & visible
    return jnp.where(hit, t_enter, jnp.inf)


def _plane_distance(rays: _Rays, center, rotation, half_size, visible, near, far):
    """(R,) distance of every ray to one plane, hit from its +z side only, inside its size where > 0."""
    offset = rays.origin - center
    height = jnp.dot(offset, rotation[:, 2])
    approach = rays.along(rotation[:, 2])  # < 0 toward the plane's front
    t = -height / jnp.where(approach < 0, approach, -1.0)
    inside = True
    for axis in range(2):
        local = jnp.dot(offset, rotation[:, axis]) + t * rays.along(rotation[:, axis])
        inside = inside & ((half_size[axis] <= 0) | (jnp.abs(local) <= half_size[axis]))
    hit = (approach < 0) & (height > 0) & inside & (t >= near) & (t <= far) & visible
    return jnp.where(hit, t, jnp.inf)


def _nearest(rays: _Rays, distance_fn, geom_ids, geoms_per_pass, center, rotation, half_size, visible,
             near, far, best_distance, best_id):
    """Fold the geoms `geom_ids` (static, ascending) into the running nearest hit per ray.

    A `lax.scan` over passes of `geoms_per_pass` geoms, unrolled inside a pass: each geom's distances are
    one fused elementwise expression over the rays, compared with the running best at once, so no
    (rays, geoms) block exists. A strictly smaller distance wins, so ties keep the lower id, as `mj_ray`.
    """
    per_pass = min(geoms_per_pass, len(geom_ids))
    passes = -(-len(geom_ids) // per_pass)
    padded = np.full(passes * per_pass, geom_ids[-1])
    padded[:len(geom_ids)] = geom_ids
    real = np.arange(passes * per_pass) < len(geom_ids)  # padding repeats the last geom, never hit
    ids = padded.reshape(passes, per_pass)
    xs = (jnp.asarray(ids, jnp.int32), center[ids], rotation[ids], half_size[ids],
          visible[ids] & jnp.asarray(real.reshape(passes, per_pass)))

    def one_pass(carry, pass_geoms):
        best_distance, best_id = carry
        for j in range(per_pass):
            geom, geom_center, geom_rotation, geom_half, geom_visible = (x[j] for x in pass_geoms)
            distance = distance_fn(rays, geom_center, geom_rotation, geom_half, geom_visible, near, far)
            closer = distance < best_distance
            best_distance = jnp.where(closer, distance, best_distance)
            best_id = jnp.where(closer, geom, best_id)
        return (best_distance, best_id), None

    (best_distance, best_id), _ = jax.lax.scan(one_pass, (best_distance, best_id), xs)
    return best_distance, best_id


def _static_geom_types(geom_types, num_geoms: int) -> np.ndarray:
    try:
        types = np.asarray([int(t) for t in geom_types], np.int64)
    except (TypeError, jax.errors.ConcretizationTypeError) as error:
        raise TypeError("geom_types must be a static sequence of ints (the compiled model's geom_type), "
                        f"not a traced array: {error}") from None
    if types.shape != (num_geoms,):
        raise ValueError(f"geom_types must have one entry per geom ({num_geoms}), got {types.shape[0]}")
    for geom, kind in enumerate(types):
        if kind not in SUPPORTED_GEOM_TYPES:
            try:
                name = mujoco.mjtGeom(int(kind)).name
            except ValueError:
                name = str(kind)
            raise ValueError(f"geom {geom} has type {name}; the camera renders only mjGEOM_BOX and mjGEOM_PLANE")
    return types


def cast(config: CameraConfig, *, camera_pos, camera_xmat, geom_types: Sequence[int], geom_size, geom_xpos,
         geom_xmat, geom_visible, skip_geoms: Sequence[int] = (), all_at_once: bool = False):
    """The nearest hit of every pixel's ray: `(depth (H, W) in the input dtype, inf where none; geom id (H, W)
    int32, -1 where none)`. `geom_visible` (G,) bool masks geoms per instance (traced); `skip_geoms` and
    `geom_types` are static.

    `all_at_once` intersects every ray with every geom in one (geoms, rays) block and takes its argmin: the
    formulation the scan replaces, kept as a cross-check (same ids, same ties) and for the memory and speed
    comparison in `benchmarks/camera_throughput.py`.
    """
    geom_xpos = jnp.asarray(geom_xpos)
    dtype = geom_xpos.dtype
    num_geoms = geom_xpos.shape[0]
    types = _static_geom_types(geom_types, num_geoms)
    skipped = {int(g) for g in skip_geoms}
    if any(not 0 <= g < num_geoms for g in skipped):
        raise ValueError(f"skip_geoms must be geom ids in [0, {num_geoms}), got {sorted(skipped)}")
    rays = _rays(config, camera_pos, camera_xmat, dtype)
    best_distance = jnp.full((rays.u.size,), jnp.inf, dtype)
    best_id = jnp.full((rays.u.size,), BACKGROUND_ID, jnp.int32)
    arrays = (geom_xpos, jnp.asarray(geom_xmat, dtype), jnp.asarray(geom_size, dtype), jnp.asarray(geom_visible))
    near, far = jnp.asarray(config.near_m, dtype), jnp.asarray(config.far_m, dtype)
    # Boxes and planes in one pass over ascending ids would need both tests per geom; instead each kind has
    # its own loop, and a tie across kinds (a box face lying on a plane) goes to the kind folded first.
    blocks, block_ids = [], []
    for kind, distance_fn in ((GEOM_PLANE, _plane_distance), (GEOM_BOX, _box_distance)):
        ids = np.asarray([g for g in np.flatnonzero(types == kind) if g not in skipped], np.int64)
        if ids.size and all_at_once:
            every = jax.vmap(distance_fn, in_axes=(None, 0, 0, 0, 0, None, None))
            blocks.append(every(rays, *(a[ids] for a in arrays), near, far))  # (n, R)
            block_ids.append(ids)
        elif ids.size:
            best_distance, best_id = _nearest(rays, distance_fn, ids, config.geoms_per_pass, *arrays,
                                              near, far, best_distance, best_id)
    if blocks:
        distances = jnp.concatenate(blocks)
        winner = jnp.argmin(distances, axis=0)  # the first of equals: planes, then boxes, each by id
        best_distance = jnp.take_along_axis(distances, winner[None], axis=0)[0]
        best_id = jnp.where(jnp.isfinite(best_distance), jnp.asarray(np.concatenate(block_ids), jnp.int32)[winner],
                            BACKGROUND_ID)
    shape = (config.height, config.width)
    return best_distance.reshape(shape), best_id.reshape(shape)


# ---------------------------------------------------------------------------------------------- shading


def _shade(config: CameraConfig, rays: _Rays, distance, geom_id, types, geom_xmat, geom_size, geom_xpos, base_rgb,
           specular, shininess):
    """(R, 3) colour in [0, 1] of each ray's winning geom (background where there is none).

    `distance` (R,) is each ray's depth from `cast`. Each per-geom number is gathered on its own, a (G,)
    column indexed by the ray's geom (gathering (G, 21) rows under `vmap` instead was 14x slower on the
    CPU), then everything is columns of (R,) values. The face normal is found from the hit point rather
    than by a second slab test (the same images, without its six divisions per ray): a plane's +z.
    """
    dtype = geom_xpos.dtype
    origin = rays.origin
    geom = jnp.maximum(geom_id, 0)
    pick = lambda column: column[geom]  # noqa: E731
    center = tuple(pick(geom_xpos[:, i]) for i in range(3))
    rotation = tuple(tuple(pick(geom_xmat[:, i, j]) for j in range(3)) for i in range(3))  # rotation[i][j]
    half = tuple(pick(geom_size[:, i]) for i in range(3))
    rgb = jnp.stack([pick(base_rgb[:, i]) for i in range(3)], axis=-1)
    finish_specular, finish_shininess = pick(specular), pick(shininess)
    plane = jnp.asarray(types == GEOM_PLANE)[geom]
    ray = tuple(rays.u * rays.axes[i, 0] + rays.v * rays.axes[i, 1] - rays.axes[i, 2] for i in range(3))
    offset = tuple(origin[i] - center[i] for i in range(3))

    def axis_of(j):  # column j of the rotation: the geom's axis j in the world
        return rotation[0][j], rotation[1][j], rotation[2][j]

    # The face hit is the box axis along which the hit point lies farthest out relative to the half size:
    # |q_i| / s_i largest, compared as |q_i| s_j > |q_j| s_i (no division).
    point = tuple(offset[i] + distance * ray[i] for i in range(3))  # hit point minus the centre
    local = [point[0] * axis_of(j)[0] + point[1] * axis_of(j)[1] + point[2] * axis_of(j)[2] for j in range(3)]
    best, best_half, normal = jnp.abs(local[0]), half[0], tuple(jnp.sign(local[0]) * f for f in axis_of(0))
    for j in (1, 2):
        farther = jnp.abs(local[j]) * best_half > best * half[j]
        best, best_half = jnp.where(farther, jnp.abs(local[j]), best), jnp.where(farther, half[j], best_half)
        normal = tuple(jnp.where(farther, jnp.sign(local[j]) * f, n) for f, n in zip(axis_of(j), normal))
    normal = tuple(jnp.where(plane, p, n) for p, n in zip(axis_of(2), normal))

    to_light = -np.asarray(config.light_direction, float)
    to_light = to_light / np.linalg.norm(to_light)
    lambert = jnp.maximum(normal[0] * to_light[0] + normal[1] * to_light[1] + normal[2] * to_light[2], 0)
    ray_length = jnp.sqrt(ray[0] ** 2 + ray[1] ** 2 + ray[2] ** 2)
    halfway = tuple(to_light[i] - ray[i] / ray_length for i in range(3))  # light + eye directions
    halfway_length = jnp.maximum(jnp.sqrt(halfway[0] ** 2 + halfway[1] ** 2 + halfway[2] ** 2), 1e-12)
    cosine = (normal[0] * halfway[0] + normal[1] * halfway[1] + normal[2] * halfway[2]) / halfway_length
    exponent = jnp.maximum(_SHININESS_EXPONENT * finish_shininess, 1.0)
    highlight = finish_specular * jnp.where(lambert > 0, jnp.maximum(cosine, 0) ** exponent, 0)
    colour = rgb * (config.ambient + config.diffuse * lambert)[:, None] + highlight[:, None]
    background = jnp.asarray(config.background_rgb, dtype)
    return jnp.where((geom_id >= 0)[:, None], jnp.clip(colour, 0, 1), background)


def render(config: CameraConfig, *, camera_pos, camera_xmat, geom_types: Sequence[int], geom_size, geom_xpos,
           geom_xmat, geom_rgba, geom_specular=None, geom_shininess=None,
           skip_geoms: Sequence[int] = ()) -> Frame:
    """One view of one instance; pure, `jit`/`vmap`-able over every array argument.

    camera_pos (3,) m and camera_xmat (3, 3) (columns: the camera's axes in the world; it looks along -z);
    geom_types: static, one MuJoCo `mjtGeom` per geom (box or plane, else a ValueError naming the geom);
    geom_size (G, 3) half sizes (a plane's are its half extents, 0: infinite), geom_xpos (G, 3),
    geom_xmat (G, 3, 3) as in `mjx.Data`, geom_rgba (G, 4) (alpha 0: never hit, else ignored);
    geom_specular and geom_shininess (G,) in [0, 1] (default MuJoCo's 0.5 and 0.5); skip_geoms: static ids
    never drawn. Computes in the dtype of geom_xpos; depth comes back as float32 whatever that dtype.
    """
    geom_rgba = jnp.asarray(geom_rgba)
    dtype = jnp.asarray(geom_xpos).dtype
    num_geoms = geom_rgba.shape[0]
    depth, geom_id = cast(config, camera_pos=camera_pos, camera_xmat=camera_xmat, geom_types=geom_types,
                          geom_size=geom_size, geom_xpos=geom_xpos, geom_xmat=geom_xmat,
                          geom_visible=geom_rgba[:, 3] > 0, skip_geoms=skip_geoms)
    types = _static_geom_types(geom_types, num_geoms)
    specular = (jnp.full((num_geoms,), DEFAULT_SPECULAR, dtype) if geom_specular is None
                else jnp.asarray(geom_specular, dtype))
    shininess = (jnp.full((num_geoms,), DEFAULT_SHININESS, dtype) if geom_shininess is None
                 else jnp.asarray(geom_shininess, dtype))
    rays = _rays(config, camera_pos, camera_xmat, dtype)
    hit_depth = jnp.where(geom_id >= 0, depth, 0).reshape(-1)
    colour = _shade(config, rays, hit_depth, geom_id.reshape(-1), types, jnp.asarray(geom_xmat, dtype),
                    jnp.asarray(geom_size, dtype), jnp.asarray(geom_xpos, dtype), geom_rgba[:, :3].astype(dtype),
                    specular, shininess)
    rgb = jnp.round(colour * 255).astype(jnp.uint8).reshape(config.height, config.width, 3)
    depth = jnp.where(geom_id >= 0, depth, config.far_m).astype(jnp.float32)
    return Frame(rgb=rgb, depth=depth, segmentation=geom_id)


# ------------------------------------------------------------------------------------- the scene's cameras

# The part's finish for the cameras, (specular, shininess) by material name: the specular is the scene's
# `Material.specular` (one definition); the highlight tightens with it (a polished metal's is small, a
# rubber's broad and faint).
MATERIAL_FINISH = {m.name: (m.specular, 0.05 + 0.8 * m.specular) for m in MATERIALS}
_MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # a geom rgba equal to this defers to the geom's material


class Views(NamedTuple):
    """Both views of one instance (batch axes in front under `vmap`)."""

    overview: Frame
    wrist: Frame


@dataclasses.dataclass(frozen=True)
class SceneCameras:
    """What `render_views` needs from the compiled scene, all static (hashable): build once per scene.

    The colour of a geom follows MuJoCo's renderer: its own rgba unless that is MuJoCo's default
    (0.5, 0.5, 0.5, 1) and it has a material, whose rgba (times its texture's mean colour) is used then.
    Geoms in groups 3-5 are skipped, as MuJoCo's renderer hides them by default.
    """

    overview: CameraConfig
    wrist: CameraConfig
    overview_id: int
    wrist_id: int
    geom_types: tuple  # mjtGeom per geom
    geom_material: tuple  # material id per geom, -1: none
    material_rgba: tuple  # per material: rgba, its rgb multiplied by its texture's mean colour
    geom_specular: tuple  # per geom, from its material (MuJoCo's default without one)
    geom_shininess: tuple
    skip_geoms: tuple  # geom ids never drawn

    @classmethod
    def of(cls, mj_model: mujoco.MjModel, *, width: int = 64, height: int = 64, **options) -> "SceneCameras":
        """From the compiled scene (`envs.scene.compile_scene`); `options` are further `CameraConfig`
        fields for both cameras. The field of view is each MJCF camera's own `fovy`."""
        if "fovy_deg" in options:
            raise ValueError("SceneCameras.of takes fovy_deg from the MJCF cameras (envs.scene.camera_mounts), "
                             "not from options")
        ids = {}
        for name in Views._fields:
            ids[name] = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if ids[name] < 0:
                raise ValueError(f"the model has no camera named {name!r} (envs.scene.build_mjcf writes it)")
        configs = {name: CameraConfig(width=width, height=height, fovy_deg=float(mj_model.cam_fovy[i]), **options)
                   for name, i in ids.items()}
        types = tuple(int(t) for t in mj_model.geom_type)
        _static_geom_types(types, mj_model.ngeom)  # unsupported types fail here, when the scene is set up
        material_rgba = []
        for material in range(mj_model.nmat):
            rgba = np.array(mj_model.mat_rgba[material], float)
            texture = int(mj_model.mat_texid[material, mujoco.mjtTextureRole.mjTEXROLE_RGB])
            if texture >= 0:
                start = int(mj_model.tex_adr[texture])
                channels = int(mj_model.tex_nchannel[texture])
                count = int(mj_model.tex_width[texture] * mj_model.tex_height[texture]) * channels
                texels = mj_model.tex_data[start:start + count].reshape(-1, channels)[:, :3]
                rgba[:3] *= texels.mean(axis=0) / 255
            material_rgba.append(tuple(rgba.tolist()))
        matid = tuple(int(m) for m in mj_model.geom_matid)
        specular = tuple(float(mj_model.mat_specular[m]) if m >= 0 else DEFAULT_SPECULAR for m in matid)
        shininess = tuple(float(mj_model.mat_shininess[m]) if m >= 0 else DEFAULT_SHININESS for m in matid)
        skip = tuple(int(g) for g in np.flatnonzero(mj_model.geom_group >= 3))
        return cls(overview=configs["overview"], wrist=configs["wrist"], overview_id=ids["overview"],
                   wrist_id=ids["wrist"], geom_types=types, geom_material=matid, material_rgba=tuple(material_rgba),
                   geom_specular=specular, geom_shininess=shininess, skip_geoms=skip)

    def geom_rgba(self, geom_rgba) -> jax.Array:
        """(G, 4) the colour each geom is drawn in, from the (per-instance) model's geom_rgba."""
        geom_rgba = jnp.asarray(geom_rgba)
        matid = np.asarray(self.geom_material)
        if not self.material_rgba:
            return geom_rgba
        table = np.asarray(self.material_rgba)[np.maximum(matid, 0)]
        defers = (matid >= 0)[:, None] & jnp.all(geom_rgba == jnp.asarray(_MUJOCO_DEFAULT_RGBA, geom_rgba.dtype),
                                                 axis=-1, keepdims=True)
        return jnp.where(defers, jnp.asarray(table, geom_rgba.dtype), geom_rgba)


def part_finish(cameras: SceneCameras, part_geoms: Sequence[int], material, dtype=jnp.float32):
    """(specular (G,), shininess (G,)): the finish of `MATERIALS[material]` (traced int) on `part_geoms`
    (static ids: the connector and the ports' boxes), the scene's own elsewhere."""
    finish = jnp.asarray([MATERIAL_FINISH[m.name] for m in MATERIALS], dtype)[material]
    part = np.zeros(len(cameras.geom_types), bool)
    part[np.asarray(part_geoms, np.int64)] = True
    specular = jnp.where(part, finish[0], jnp.asarray(cameras.geom_specular, dtype))
    shininess = jnp.where(part, finish[1], jnp.asarray(cameras.geom_shininess, dtype))
    return specular, shininess


def render_camera(cameras: SceneCameras, name: str, model, data, *, geom_specular=None,
                  geom_shininess=None) -> Frame:
    """One of the scene's views (`name`: "overview" or "wrist") of one instance from its `mjx.Model`
    (per-instance geometry and colour) and `mjx.Data` (after `mjx.step` or `mjx.forward`, or just
    `mjx.kinematics` then `mjx.camlight`, which set geom_xpos/xmat and cam_xpos/xmat). vmap for a batch."""
    if name not in Views._fields:
        raise ValueError(f"name must be one of {Views._fields}, got {name!r}")
    config, camera = getattr(cameras, name), getattr(cameras, f"{name}_id")
    dtype = data.geom_xpos.dtype
    specular = jnp.asarray(cameras.geom_specular, dtype) if geom_specular is None else geom_specular
    shininess = jnp.asarray(cameras.geom_shininess, dtype) if geom_shininess is None else geom_shininess
    return render(config, camera_pos=data.cam_xpos[camera], camera_xmat=data.cam_xmat[camera],
                  geom_types=cameras.geom_types, geom_size=model.geom_size, geom_xpos=data.geom_xpos,
                  geom_xmat=data.geom_xmat, geom_rgba=cameras.geom_rgba(model.geom_rgba), geom_specular=specular,
                  geom_shininess=shininess, skip_geoms=cameras.skip_geoms)


def render_views(cameras: SceneCameras, model, data, *, geom_specular=None, geom_shininess=None) -> Views:
    """Both views of one instance (`render_camera` for each). vmap for a batch."""
    return Views(*(render_camera(cameras, name, model, data, geom_specular=geom_specular,
                                 geom_shininess=geom_shininess) for name in Views._fields))
