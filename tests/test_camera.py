"""The JAX camera (`envs.camera`) against C MuJoCo: `mj_ray` per pixel on random box scenes and on the
insertion scene at random states, MuJoCo's GL renderer where EGL exists, float32 against float64 under
`jit` and `vmap`, the depth and shading conventions, the scene's two cameras (framing, the pixel size of
a 2 mm fixture shift) and configuration errors that name the field."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.camera import (
    GEOM_PLANE,
    MATERIAL_FINISH,
    CameraConfig,
    SceneCameras,
    cast,
    part_finish,
    pixel_rays,
    project,
    render,
    render_views,
)
from envs.camera_check import agree_up_to_silhouettes
from envs.insertion import EnvConfig, InsertionEnv, c_model_with_params
from envs.model import SceneIndex
from envs.scene import (
    HOME_TIP_HEIGHT_M,
    MATERIAL_NAMES,
    OVERVIEW_MARGIN_M,
    SceneConfig,
    compile_scene,
)
from envs.tasks import sample_task

REPO = Path(__file__).resolve().parents[1]
# Depth tolerance against mj_ray (float64): our depth is returned as float32, so a few float32 ulps of the
# depth, plus the float32 geometry of a float32 run (MJX kinematics, our slab test).
DEPTH_RELATIVE_TOLERANCE = 4e-6
DEPTH_ABSOLUTE_TOLERANCE_M = 2e-8


# ---------------------------------------------------------------------------------------------- helpers


def mj_ray_image(model, data, config: CameraConfig, origin, camera_xmat, geomgroup=None):
    """(depth (H, W), id (H, W)) of `mujoco.mj_ray` along our pixel rays (float64): the same origin and
    direction per pixel. Our directions have a unit component along the optical axis, so mj_ray's distance
    (in units of the direction's length) is the depth along that axis, comparable with ours directly.
    flg_static=1 includes the world's geoms (the table, a random scene's ground); bodyexclude=-1 excludes no
    body (the wrist camera sees the connector it rides with); geomgroup=None includes every group."""
    directions = np.asarray(pixel_rays(config, np.asarray(camera_xmat, np.float64)), np.float64).reshape(-1, 3)
    origin = np.asarray(origin, np.float64)
    hit_id = np.zeros(1, np.int32)
    depth, ids = np.empty(len(directions)), np.empty(len(directions), np.int64)
    for k, direction in enumerate(directions):
        depth[k] = mujoco.mj_ray(model, data, origin, direction, geomgroup, 1, -1, hit_id)
        ids[k] = hit_id[0]
    shape = (config.height, config.width)
    return depth.reshape(shape), ids.reshape(shape)


def assert_parity(frame_depth, frame_ids, ray_depth, ray_ids, context=""):
    ids_ok = agree_up_to_silhouettes(frame_ids, ray_ids)
    assert ids_ok.all(), f"{context}: ids differ away from silhouettes at {np.argwhere(~ids_ok)[:5].tolist()}"
    same = (frame_ids == ray_ids) & (ray_ids >= 0)
    error = np.abs(np.asarray(frame_depth, np.float64)[same] - ray_depth[same])
    limit = DEPTH_RELATIVE_TOLERANCE * ray_depth[same] + DEPTH_ABSOLUTE_TOLERANCE_M
    assert (error <= limit).all(), f"{context}: depth error {error.max():.3g} m"
    return float(np.mean(frame_ids == ray_ids)), float(error.max(initial=0.0))


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def random_box_scene(seed: int) -> mujoco.MjModel:
    """Boxes of random sizes, poses and colours (some overlapping, one invisible, one in group 4), a finite
    tilted plane, an infinite ground, and a camera looking at the middle from a random direction."""
    rng = np.random.default_rng(seed)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.2)
    position = 0.3 * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                               np.sin(elevation)])
    forward = -position / np.linalg.norm(position)
    right = np.cross(forward, [0, 0, 1])
    right /= np.linalg.norm(right)
    camera = f'<camera name="eye" pos="{_fmt(position)}" xyaxes="{_fmt(np.r_[right, np.cross(right, forward)])}"/>'
    geoms = ['<geom name="ground" type="plane" size="0 0 1" pos="0 0 -0.12" rgba=".4 .4 .4 1"/>']
    for i in range(14):
        quat = rng.normal(size=4)
        pos, size = rng.uniform(-0.06, 0.06, 3), rng.uniform(0.002, 0.03, 3)
        rgba = np.append(rng.uniform(0.1, 1.0, 3), 1.0)
        if i == 3:  # invisible, halfway to the camera: in front of everything in the middle of the view
            pos, size, rgba[3] = position / 2, np.full(3, 0.01), 0.0
        group = 4 if i == 5 else 0
        geoms.append(f'<geom name="box{i}" type="box" pos="{_fmt(pos)}" size="{_fmt(size)}" '
                     f'quat="{_fmt(quat / np.linalg.norm(quat))}" rgba="{_fmt(rgba)}" group="{group}"/>')
    geoms.append(f'<geom name="panel" type="plane" size="0.03 0.05 1" pos="{_fmt(rng.uniform(-0.05, 0.05, 3))}" '
                 f'euler="{_fmt(rng.uniform(-40, 40, 3))}" rgba="1 0 0 1"/>')
    return mujoco.MjModel.from_xml_string(f'<mujoco><worldbody>{camera}{"".join(geoms)}</worldbody></mujoco>')


@pytest.fixture(scope="module")
def env3():
    return InsertionEnv(EnvConfig(scene=SceneConfig(num_ports=3)))


@functools.lru_cache(maxsize=None)
def instance_forward(env: InsertionEnv):
    """jit((params, carrier qpos (6,)) -> (mjx.Model, mjx.Data)) for `env`, compiled once: MJX's kinematics
    and camera poses (`mjx.kinematics`, `mjx.camlight`: the part of `mjx.forward` a camera reads; the whole
    of it compiles for 16 s here)."""

    def forward(params, qpos):
        model = env.model(params)
        data = mjx.make_data(model)
        data = data.replace(qpos=data.qpos.at[:6].set(qpos.astype(data.qpos.dtype)), mocap_pos=env.mocap_positions(params, 0.0, params.target_port).astype(data.qpos.dtype))
        return model, mjx.camlight(model, mjx.kinematics(model, data))

    return jax.jit(forward)


@functools.lru_cache(maxsize=None)
def task_sampler(scene: SceneConfig, difficulty: str):
    return jax.jit(lambda key: sample_task(key, scene, difficulty))


@functools.lru_cache(maxsize=None)
def views_of(cameras: SceneCameras):
    return jax.jit(lambda model, data: render_views(cameras, model, data))


def random_state(env: InsertionEnv, seed: int):
    """(params, mjx.Model, mjx.Data with kinematics): a random task, the fixture shifted a few mm and the tip
    somewhere between hovering above the target and full insertion depth, slightly tilted."""
    rng = np.random.default_rng(seed)
    params = task_sampler(env.config.scene, "hard")(jax.random.key(seed))
    shift = np.append(rng.uniform(-0.004, 0.004, 2), 0.0)
    params = params._replace(port_pos=params.port_pos + jnp.asarray(shift, params.port_pos.dtype))
    target = np.asarray(params.port_pos)[int(params.target_port)]
    qpos = np.concatenate([target[:2] + rng.uniform(-0.003, 0.003, 2),
                           [rng.uniform(-0.0045, 0.004) - HOME_TIP_HEIGHT_M], rng.uniform(-0.03, 0.03, 3)])
    model, data = instance_forward(env)(params, jnp.asarray(qpos))
    return params, model, data


def c_state(mj_model: mujoco.MjModel, qpos, mocap_pos) -> mujoco.MjData:
    data = mujoco.MjData(mj_model)
    data.qpos[:6] = qpos
    data.mocap_pos[:] = mocap_pos
    mujoco.mj_forward(mj_model, data)
    return data


def render_c(config: CameraConfig, mj_model, data, camera: int, dtype=np.float32):
    """Our frame of a C MuJoCo state (its geometry and camera pose), through `render` under jit."""
    return jit_render(config, tuple(int(t) for t in mj_model.geom_type))(
        camera_pos=data.cam_xpos[camera].astype(dtype), camera_xmat=data.cam_xmat[camera].reshape(3, 3).astype(dtype),
        geom_size=mj_model.geom_size.astype(dtype), geom_xpos=data.geom_xpos.astype(dtype),
        geom_xmat=data.geom_xmat.reshape(-1, 3, 3).astype(dtype), geom_rgba=mj_model.geom_rgba.astype(dtype))


@functools.lru_cache(maxsize=None)
def jit_render(config: CameraConfig, geom_types: tuple, skip_geoms: tuple = ()):
    """`render` with its static arguments bound, jitted once per combination (eager dispatch is slow)."""
    return jax.jit(functools.partial(render, config, geom_types=geom_types, skip_geoms=skip_geoms))


# ------------------------------------------------------------------------------------------ configuration


@pytest.mark.parametrize("field, value, limit", [
    ("width", 0, "an integer in [4, 1024]"),
    ("width", 2048, "an integer in [4, 1024]"),
    ("height", 32.0, "an integer in [4, 1024]"),
    ("height", True, "an integer in [4, 1024]"),
    ("fovy_deg", 0.0, "a number of degrees in (0, 170)"),
    ("fovy_deg", float("nan"), "a number of degrees in (0, 170)"),
    ("near_m", -0.01, "a finite number > 0"),
    ("far_m", 0.001, "a finite number > near_m = 0.005"),
    ("light_direction", (0.0, 0.0, 0.0), "a tuple of 3 finite numbers, not all 0"),
    ("light_direction", [0.0, 0.0, -1.0], "a tuple of 3 finite numbers, not all 0"),
    ("ambient", 1.5, "a number in [0, 1]"),
    ("diffuse", -0.1, "a number in [0, 1]"),
    ("background_rgb", (0.0, 0.0, 2.0), "a tuple of 3 numbers in [0, 1]"),
    ("geoms_per_pass", 0, "an integer in [1, 4096]"),
    ("intrinsics", (100.0, 0.0, 8.0, 6.0), "None or a tuple (fx, fy, cx, cy) of finite numbers in pixels, fx and fy > 0"),
    ("intrinsics", [100.0, 100.0, 8.0, 6.0], "None or a tuple (fx, fy, cx, cy) of finite numbers in pixels, fx and fy > 0"),
])
def test_bad_config_values_raise_errors_naming_the_field_and_its_limit(field, value, limit):
    with pytest.raises(ValueError) as error:
        CameraConfig(**{field: value})
    assert str(error.value) == f"CameraConfig.{field} must be {limit}, got {value!r}"


def test_unsupported_geom_types_are_refused_naming_the_geom():
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="box" size=".1 .1 .1"/>'
                                           '<geom type="sphere" size=".1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="geom 1 has type mjGEOM_SPHERE; the camera renders only mjGEOM_BOX"):
        render(CameraConfig(width=4, height=4), camera_pos=np.zeros(3), camera_xmat=np.eye(3),
               geom_types=tuple(model.geom_type), geom_size=model.geom_size, geom_xpos=np.zeros((2, 3)),
               geom_xmat=np.tile(np.eye(3), (2, 1, 1)), geom_rgba=model.geom_rgba)
    with pytest.raises(ValueError, match="SceneCameras.of takes fovy_deg from the MJCF cameras"):
        SceneCameras.of(InsertionEnv().mj_model, fovy_deg=30.0)


# ------------------------------------------------------------------------------------------------ parity


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_box_scenes_match_mj_ray_per_pixel(seed, x64):
    model = random_box_scene(seed)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    dtype = np.float64 if x64 else np.float32
    config = CameraConfig(width=40, height=24, fovy_deg=50.0, far_m=5.0)
    group4 = [g for g in range(model.ngeom) if model.geom_group[g] == 4]
    arrays = dict(camera_pos=data.cam_xpos[0].astype(dtype), camera_xmat=data.cam_xmat[0].reshape(3, 3).astype(dtype),
                  geom_size=model.geom_size.astype(dtype), geom_xpos=data.geom_xpos.astype(dtype),
                  geom_xmat=data.geom_xmat.reshape(-1, 3, 3).astype(dtype))
    render_scene = jit_render(config, tuple(int(t) for t in model.geom_type), tuple(group4))
    draw = lambda rgba, arrays: render_scene(geom_rgba=rgba, **arrays)  # noqa: E731
    frame = draw(model.geom_rgba.astype(dtype), arrays)
    # mj_ray's geomgroup leaves group 4 out, as our skip_geoms does; it skips alpha-0 geoms itself.
    depth, ids = mj_ray_image(model, data, config, data.cam_xpos[0], data.cam_xmat[0].reshape(3, 3),
                              geomgroup=np.array([1, 1, 1, 1, 0, 1], np.uint8))
    exact, _ = assert_parity(frame.depth, frame.segmentation, depth, ids, f"seed {seed}")
    assert exact >= 0.99
    assert len(np.unique(ids)) >= 6, "the scene must show several geoms for the test to mean anything"
    invisible = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "box3")
    assert invisible not in np.asarray(frame.segmentation) and group4[0] not in np.asarray(frame.segmentation)
    opaque = draw(model.geom_rgba.astype(dtype).copy() + np.eye(1, model.ngeom, invisible).T * [0, 0, 0, 1], arrays)
    assert invisible in np.asarray(opaque.segmentation), "the invisible box is not in view: the test means nothing"
    assert (np.asarray(frame.depth)[ids < 0] == np.float32(config.far_m)).all()


@pytest.mark.parametrize("seed", [11, 12])
def test_insertion_scene_matches_mj_ray_at_random_states(env3, seed):
    cameras = SceneCameras.of(env3.mj_model, width=32, height=32)
    params, model, data = random_state(env3, seed)
    views = views_of(cameras)(model, data)
    c_model = c_model_with_params(env3, params)
    c_data = mujoco.MjData(c_model)
    c_data.qpos[:] = np.asarray(data.qpos, np.float64)
    c_data.mocap_pos[:] = np.asarray(data.mocap_pos, np.float64)
    mujoco.mj_forward(c_model, c_data)
    for name, frame in zip(views._fields, views):
        camera = getattr(cameras, f"{name}_id")
        # the same ray origin and direction per pixel as ours: MJX's camera pose, in float64
        depth, ids = mj_ray_image(c_model, c_data, getattr(cameras, name), np.asarray(data.cam_xpos[camera]),
                                  np.asarray(data.cam_xmat[camera]))
        exact, _ = assert_parity(frame.depth, frame.segmentation, depth, ids, f"{name}, seed {seed}")
        assert exact >= 0.98, name
        assert len(np.unique(ids)) >= 4, f"{name} sees almost nothing"


class Geometry(NamedTuple):
    """What `render_views` reads of an `mjx.Model`, from a C model."""

    geom_size: np.ndarray
    geom_rgba: np.ndarray


class Poses(NamedTuple):
    """What `render_views` reads of an `mjx.Data`, from C MuJoCo's kinematics."""

    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    cam_xpos: np.ndarray
    cam_xmat: np.ndarray


def test_float32_and_float64_give_the_same_ids_under_jit_and_vmap(env3):
    """A batch of insertion-scene states (C MuJoCo kinematics) through jit(vmap(render_views)) in both
    dtypes, and the batched frames against the unbatched ones."""
    scene_model = env3.mj_model
    rng = np.random.default_rng(21)
    ports = scene_model.body_pos[1 + np.flatnonzero(scene_model.body_mocapid[1:] >= 0)]
    datas = [c_state(scene_model, np.r_[rng.uniform(-0.045, 0.045), rng.uniform(-0.004, 0.004),
                                        rng.uniform(-0.0045, 0.004) - HOME_TIP_HEIGHT_M, rng.uniform(-0.03, 0.03, 3)],
                     ports + np.append(rng.uniform(-0.004, 0.004, 2), 0)) for _ in range(4)]
    cameras = SceneCameras.of(scene_model, width=24, height=24)
    previous = jax.config.jax_enable_x64
    ids = {}
    try:
        for x64 in (False, True):
            jax.config.update("jax_enable_x64", x64)
            dtype = np.float64 if x64 else np.float32
            geometry = Geometry(scene_model.geom_size.astype(dtype), scene_model.geom_rgba.astype(dtype))
            poses = Poses(*(np.stack([getattr(d, field).reshape(shape) for d in datas]).astype(dtype)
                            for field, shape in (("geom_xpos", (-1, 3)), ("geom_xmat", (-1, 3, 3)),
                                                 ("cam_xpos", (-1, 3)), ("cam_xmat", (-1, 3, 3)))))
            views = jax.jit(jax.vmap(lambda pose: render_views(cameras, geometry, pose)))(poses)
            for frame in views:
                assert frame.depth.dtype == jnp.float32 and frame.segmentation.dtype == jnp.int32
                assert frame.segmentation.shape == frame.depth.shape == (len(datas), 24, 24)
                assert frame.rgb.dtype == jnp.uint8 and frame.rgb.shape == (len(datas), 24, 24, 3)
            if not x64:  # a batched frame is the unbatched one
                third = jax.tree.map(lambda a: a[2], poses)
                single = jax.jit(lambda pose: render_views(cameras, geometry, pose))(third)
                for one, batched in zip(single, views):
                    for field in one._fields:
                        np.testing.assert_array_equal(np.asarray(getattr(one, field)),
                                                      np.asarray(getattr(batched, field))[2])
            ids[x64] = np.stack([np.asarray(frame.segmentation) for frame in views])
    finally:
        jax.config.update("jax_enable_x64", previous)
    np.testing.assert_array_equal(ids[False], ids[True])
    assert len(np.unique(ids[False])) >= 8


def test_all_at_once_cast_gives_the_scanned_ids_and_depths(env3):
    cameras = SceneCameras.of(env3.mj_model, width=24, height=24, geoms_per_pass=3)
    _, model, data = random_state(env3, 31)
    results = []
    for all_at_once in (False, True):
        camera = cameras.wrist_id
        results.append(jax.jit(lambda m, d, flag=all_at_once: cast(
            cameras.wrist, camera_pos=d.cam_xpos[camera], camera_xmat=d.cam_xmat[camera],
            geom_types=cameras.geom_types, geom_size=m.geom_size, geom_xpos=d.geom_xpos, geom_xmat=d.geom_xmat,
            geom_visible=m.geom_rgba[:, 3] > 0, all_at_once=flag))(model, data))
    np.testing.assert_array_equal(np.asarray(results[0][1]), np.asarray(results[1][1]))
    # the same arithmetic, fused differently by XLA: equal to a float32 ulp or two
    np.testing.assert_allclose(np.asarray(results[0][0]), np.asarray(results[1][0]), rtol=4e-7)
    assert len(np.unique(np.asarray(results[0][1]))) >= 4


# ------------------------------------------------------------------------------------- conventions


def _single_box_frame(config, *, box_rgba=(0.8, 0.4, 0.2, 1.0), specular=0.0, extra=()):
    """A 2 x 2 x 0.02 m box whose top face is at z = 0, seen from 0.5 m straight above."""
    geoms = [((0, 0, -0.01), (1.0, 1.0, 0.01), box_rgba)] + list(extra)
    return jit_render(config, (int(mujoco.mjtGeom.mjGEOM_BOX),) * len(geoms))(
                  camera_pos=np.array([0.0, 0.0, 0.5], np.float32), camera_xmat=np.eye(3, dtype=np.float32),
                  geom_size=np.array([g[1] for g in geoms], np.float32),
                  geom_xpos=np.array([g[0] for g in geoms], np.float32),
                  geom_xmat=np.tile(np.eye(3, dtype=np.float32), (len(geoms), 1, 1)),
                  geom_rgba=np.array([g[2] for g in geoms], np.float32),
                  geom_specular=np.full(len(geoms), specular, np.float32),
                  geom_shininess=np.full(len(geoms), 0.5, np.float32))


def test_depth_is_along_the_optical_axis_not_along_the_ray():
    frame = _single_box_frame(CameraConfig(width=16, height=12, fovy_deg=60.0))
    assert (np.asarray(frame.segmentation) == 0).all()
    np.testing.assert_allclose(np.asarray(frame.depth), 0.5, rtol=1e-6)  # a face square to the axis: flat depth


def test_project_is_the_inverse_of_pixel_rays():
    """A point on pixel (c, r)'s ray, at any depth, projects to the pixel's centre (c + 0.5, r + 0.5): the
    pixel sizes reported for a 2 mm shift use the renderer's own geometry."""
    config = CameraConfig(width=12, height=7, fovy_deg=33.0)
    angle = 0.7
    xmat = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    position = np.array([0.1, -0.2, 0.3])
    rays = np.asarray(pixel_rays(config, xmat))
    np.testing.assert_allclose(-(rays @ xmat)[..., 2], 1.0, rtol=1e-6)  # unit component along the optical axis
    points = position + np.array([0.05, 1.3])[:, None, None, None] * rays[None]
    pixels = np.asarray(project(config, position, xmat, points))
    rows, columns = np.mgrid[0:7, 0:12]
    for at_depth in pixels:
        np.testing.assert_allclose(at_depth[..., 0], columns + 0.5, atol=1e-4)
        np.testing.assert_allclose(at_depth[..., 1], rows + 0.5, atol=1e-4)


def test_pinhole_intrinsics_give_the_field_of_views_rays_and_an_offset_principal_point_projects_back():
    """`CameraConfig.intrinsics` (a RealSense's fx, fy, cx, cy, OpenCV's convention) equal to the field of view's
    own pinhole casts the same rays; an off-centre principal point and unequal focal lengths still invert, and
    a point on the optical axis lands on (cx, cy) in OpenCV's pixel-centre coordinates."""
    by_fov = CameraConfig(width=12, height=8, fovy_deg=40.0)
    by_pinhole = CameraConfig(width=12, height=8, intrinsics=by_fov.pinhole)
    xmat = np.eye(3)
    np.testing.assert_allclose(np.asarray(pixel_rays(by_pinhole, xmat)), np.asarray(pixel_rays(by_fov, xmat)),
                               atol=1e-6)
    config = CameraConfig(width=12, height=8, intrinsics=(15.0, 13.0, 4.3, 5.1))
    rays = np.asarray(pixel_rays(config, xmat))
    points = np.array([0.2, 0.9])[:, None, None, None] * rays[None]
    pixels = np.asarray(project(config, np.zeros(3), xmat, points))
    rows, columns = np.mgrid[0:8, 0:12]
    for at_depth in pixels:
        np.testing.assert_allclose(at_depth[..., 0], columns + 0.5, atol=1e-4)
        np.testing.assert_allclose(at_depth[..., 1], rows + 0.5, atol=1e-4)
    on_axis = np.asarray(project(config, np.zeros(3), xmat, np.array([0.0, 0.0, -1.0])))
    np.testing.assert_allclose(on_axis - 0.5, (4.3, 5.1), atol=1e-6)


def test_shading_is_ambient_plus_lambert_of_the_face_normal():
    tilt = np.radians(35.0)
    config = CameraConfig(width=8, height=8, light_direction=(float(np.sin(tilt)), 0.0, float(-np.cos(tilt))),
                          ambient=0.2, diffuse=0.7)
    frame = _single_box_frame(config)
    expected = np.round(np.array([0.8, 0.4, 0.2]) * (0.2 + 0.7 * np.cos(tilt)) * 255)
    np.testing.assert_array_equal(np.asarray(frame.rgb).reshape(-1, 3), np.tile(expected, (64, 1)))
    # a face turned away from the light gets the ambient term only: light from below
    unlit = _single_box_frame(dataclasses.replace(config, light_direction=(0.0, 0.0, 1.0)))
    np.testing.assert_array_equal(np.asarray(unlit.rgb)[0, 0], np.round(np.array([0.8, 0.4, 0.2]) * 0.2 * 255))
    # a specular surface is brighter where the highlight is, never darker
    shiny = _single_box_frame(dataclasses.replace(config, light_direction=(0.0, 0.0, -1.0)), specular=0.9)
    matte = _single_box_frame(dataclasses.replace(config, light_direction=(0.0, 0.0, -1.0)), specular=0.0)
    assert (np.asarray(shiny.rgb, int) >= np.asarray(matte.rgb, int)).all()
    assert (np.asarray(shiny.rgb, int) > np.asarray(matte.rgb, int)).any()


def test_invisible_and_skipped_geoms_are_never_hit():
    small = ((0, 0, 0.1), (0.5, 0.5, 0.01), (0.0, 1.0, 0.0, 0.0))  # above the big box, alpha 0
    frame = _single_box_frame(CameraConfig(width=8, height=8), extra=[small])
    assert (np.asarray(frame.segmentation) == 0).all()
    visible = ((0, 0, 0.1), (0.5, 0.5, 0.01), (0.0, 1.0, 0.0, 1.0))
    seen = _single_box_frame(CameraConfig(width=8, height=8), extra=[visible])
    assert (np.asarray(seen.segmentation) == 1).any()
    config = CameraConfig(width=8, height=8)
    skipped = jit_render(config, (6, 6), (1,))(camera_pos=np.array([0, 0, 0.5]), camera_xmat=np.eye(3),
                     geom_size=np.array([[1.0, 1.0, 0.01], [0.5, 0.5, 0.01]]),
                     geom_xpos=np.array([[0, 0, -0.01], [0, 0, 0.1]]), geom_xmat=np.tile(np.eye(3), (2, 1, 1)),
                     geom_rgba=np.ones((2, 4)))
    assert (np.asarray(skipped.segmentation) == 0).all()


def test_planes_are_one_sided_and_finite_where_their_size_is_positive():
    config = CameraConfig(width=8, height=8, fovy_deg=90.0)
    kwargs = dict(camera_xmat=np.eye(3), geom_xpos=np.zeros((1, 3)), geom_xmat=np.eye(3)[None],
                  geom_rgba=np.ones((1, 4)))
    plane = jit_render(config, (GEOM_PLANE,))
    above = plane( camera_pos=np.array([0, 0, 1.0]), geom_size=np.array([[0.0, 0.0, 1.0]]), **kwargs)
    assert (np.asarray(above.segmentation) == 0).all()
    below = plane(camera_pos=np.array([0, 0, -1.0]), geom_size=np.array([[0.0, 0.0, 1.0]]),
                   **dict(kwargs, camera_xmat=np.diag([1.0, -1.0, -1.0])))  # looking up at its back
    assert (np.asarray(below.segmentation) == -1).all()
    finite = plane(camera_pos=np.array([0, 0, 1.0]), geom_size=np.array([[0.5, 0.5, 1.0]]), **kwargs)
    seen = np.asarray(finite.segmentation) == 0
    assert seen[3:5, 3:5].all() and not seen[0, 0]  # a 1 m square filling the middle of a 2 m field


# ----------------------------------------------------------------------------------- the scene's cameras


@pytest.mark.parametrize("num_ports", [1, 6])
def test_overview_sees_every_port_with_a_margin_for_fixture_shifts(num_ports):
    """Every corner of every port's block, shifted by the margin in x and y, projects inside the image;
    and the rendered overview shows a geom of every port."""
    scene = SceneConfig(num_ports=num_ports)
    mj_model = compile_scene(scene)
    index = SceneIndex.of(mj_model, scene)
    cameras = SceneCameras.of(mj_model, width=32, height=32)
    data = c_state(mj_model, np.zeros(6), np.vstack([scene.default_port_positions(), scene.default_port_positions()[:1]]))
    camera = cameras.overview_id
    L, bottom = scene.block_half_width_m, -(scene.max_hole_depth_m + scene.floor_thickness_m)
    reach = L + OVERVIEW_MARGIN_M
    corners = np.array([[x, y, z] for x in (-reach, reach) for y in (-reach, reach) for z in (0.0, bottom)])
    points = (scene.default_port_positions()[:, None, :] + corners[None]).reshape(-1, 3)
    pixels = np.asarray(project(cameras.overview, data.cam_xpos[camera], data.cam_xmat[camera].reshape(3, 3), points))
    inside = (pixels >= -1e-3).all() and (pixels <= 32 + 1e-3).all()  # the framing is exact: corners touch edges
    assert inside, pixels.min(axis=0).tolist() + pixels.max(axis=0).tolist()
    seen = np.asarray(render_c(cameras.overview, mj_model, data, camera).segmentation)
    for port in range(num_ports):
        start = index.port_geom_start + port * index.geoms_per_port
        assert np.isin(np.arange(start, start + index.geoms_per_port), seen).any(), port


def test_a_two_millimetre_fixture_shift_spans_several_wrist_camera_pixels(env3):
    """Projected at the mouth, hovering (4 mm above) and aligned (0.5 mm above), along x and y; then shown
    on the rendered frame: the shifted port changes the ids of at least that many pixels in a row."""
    params = task_sampler(env3.config.scene, "hard")(jax.random.key(5))
    params = params._replace(target_port=jnp.int32(0))
    mouth = np.asarray(params.port_pos)[0]
    for size, minimum in ((64, 4.5), (32, 2.2)):
        cameras = SceneCameras.of(env3.mj_model, width=size, height=size)
        for height in (env3.config.reference.hover_height_m, env3.config.reference.mouth_gap_m):
            data = mujoco.MjData(env3.mj_model)
            data.qpos[:3] = mouth + [0.0, 0.0, height - HOME_TIP_HEIGHT_M]
            mujoco.mj_forward(env3.mj_model, data)
            camera = cameras.wrist_id
            for shift in ([0.002, 0, 0], [0, 0.002, 0]):
                ends = np.asarray(project(cameras.wrist, data.cam_xpos[camera], data.cam_xmat[camera].reshape(3, 3),
                                          np.stack([mouth, mouth + shift])))
                assert np.linalg.norm(ends[1] - ends[0]) >= minimum, (size, height, shift)
    cameras = SceneCameras.of(env3.mj_model, width=32, height=32)
    frames = []
    hover = jnp.asarray(np.r_[mouth + [0.0, 0.0, env3.config.reference.hover_height_m - HOME_TIP_HEIGHT_M], np.zeros(3)])
    for shift in (0.0, 0.002):
        moved = params._replace(port_pos=params.port_pos.at[:, 0].add(shift))
        model, data = instance_forward(env3)(moved, hover)
        frames.append(np.asarray(views_of(cameras)(model, data).wrist.segmentation))
    changed = frames[0] != frames[1]
    assert changed.sum(axis=1).max() >= 2, "a 2 mm shift should move an edge by 2+ pixels (32 x 32) in some row"


def test_part_finish_puts_each_materials_finish_on_the_part_geoms(env3):
    assert set(MATERIAL_FINISH) == set(MATERIAL_NAMES)
    cameras = SceneCameras.of(env3.mj_model, width=8, height=8)
    index = env3.index
    part = [index.peg_geom, *range(index.port_geom_start, index.port_geom_start + 3 * index.geoms_per_port)]
    for material, name in enumerate(MATERIAL_NAMES):
        specular, shininess = part_finish(cameras, part, jnp.int32(material))
        np.testing.assert_allclose(np.asarray(specular)[part], MATERIAL_FINISH[name][0], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(shininess)[part], MATERIAL_FINISH[name][1], rtol=1e-6)
        table = [g for g in range(env3.mj_model.ngeom) if g not in part]
        np.testing.assert_allclose(np.asarray(specular)[table], np.asarray(cameras.geom_specular)[table])
    assert MATERIAL_FINISH["metal"][0] > MATERIAL_FINISH["rigid_plastic"][0] > MATERIAL_FINISH["soft_rubber"][0]


# ---------------------------------------------------------------------------------------- GL renderer


def test_mujoco_gl_renderer_shows_the_same_segmentation_and_depth_where_egl_exists(tmp_path):
    """MuJoCo picks its GL backend at import (and aborts the process on a second context after a failed
    one), so the comparison runs in a fresh interpreter: `python -m envs.camera_check --compare`."""
    image = tmp_path / "compare.png"
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-m", "envs.camera_check", "--compare", str(image), "--size", "32",
                           "--ports", "2"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=180, check=False)
    lines = done.stdout.strip().splitlines()
    assert lines, done.stderr[-2000:]
    result = json.loads(lines[-1])
    if result.get("skipped"):
        pytest.skip(f"no GL context here: {result['skipped']}")
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("overview", "wrist"):
        view = result[name]
        assert view["segmentation_agreement"] >= 0.97, (name, view)
        assert view["segmentation_agreement_off_silhouettes"] == 1.0, (name, view)
        assert view["depth_relative_error_p99"] <= 1e-4, (name, view)
    assert image.stat().st_size > 0
