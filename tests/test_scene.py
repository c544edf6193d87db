"""The scene's geometry and validation: `port_geometry` in numpy and jax.numpy, where its boxes lie, the
MJCF compiling for every port count, and bad configs rejected with the field named."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.scene import PORT_COLOURS, SceneConfig, build_mjcf, compile_scene, port_geometry
from envs.tasks import nominal_task

SCENE = SceneConfig()
CASES = list(itertools.product([0.0002, 0.0004, 0.0009], [0.0003, 0.0005, 0.0012], [0.004, 0.008, 0.012]))


def boxes(clearance, chamfer, depth, xp=np, chamfered=True):
    half = SCENE.peg_half_width_m + clearance / 2
    return port_geometry(half, half, depth, chamfer, block_half=SCENE.block_half_width_m,
                         floor_thickness=SCENE.floor_thickness_m, chamfered=chamfered, xp=xp)


def corners(pos, size, quat):
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(quat, float))
    signs = np.array(list(itertools.product([-1, 1], repeat=3)), float)
    return np.asarray(pos) + (signs * np.asarray(size)) @ rotation.reshape(3, 3).T


@pytest.mark.parametrize("chamfered", [True, False])
def test_port_geometry_is_the_same_in_numpy_and_jax(chamfered):
    for clearance, chamfer, depth in CASES:
        expected = boxes(clearance, chamfer, depth, np, chamfered)
        got = boxes(jnp.float32(clearance), jnp.float32(chamfer), jnp.float32(depth), jnp, chamfered)
        for field in ("pos", "size", "quat"):
            np.testing.assert_allclose(np.asarray(getattr(got, field)), getattr(expected, field), atol=2e-8,
                                       err_msg=f"{field} at {clearance, chamfer, depth}")


@pytest.mark.parametrize("chamfered", [True, False])
def test_no_box_rises_above_the_top_face_or_enters_the_hole(chamfered):
    for clearance, chamfer, depth in CASES:
        geometry = boxes(clearance, chamfer, depth, chamfered=chamfered)
        half = SCENE.peg_half_width_m + clearance / 2
        assert geometry.pos.shape[0] == (13 if chamfered else 5)
        for g, (pos, size, quat) in enumerate(zip(geometry.pos, geometry.size, geometry.quat)):
            points = corners(pos, size, quat)
            assert points[:, 2].max() <= 1e-12, f"box {g} above the top face at {clearance, chamfer, depth}"
            if g == 4:  # the floor, under the hole
                assert points[:, 2].max() == pytest.approx(-depth, abs=1e-12)
                continue
            # a convex box lies outside the open hole |x| < half, |y| < half iff all its corners lie in
            # one of the four half-spaces beyond a hole face
            outside = [points[:, 0].min() >= half - 1e-12, points[:, 0].max() <= -half + 1e-12,
                       points[:, 1].min() >= half - 1e-12, points[:, 1].max() <= -half + 1e-12]
            assert any(outside), f"box {g} enters the hole at {clearance, chamfer, depth}"


def test_bevel_faces_lie_on_the_45_degree_plane_from_the_rim_to_the_wall():
    clearance, chamfer, depth = 0.0004, 0.0005, 0.008
    geometry = boxes(clearance, chamfer, depth)
    half = SCENE.peg_half_width_m + clearance / 2
    for g, (axis, sign) in zip(range(9, 13), [(0, 1), (0, -1), (1, 1), (1, -1)]):
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, geometry.quat[g])
        face_centre = geometry.pos[g] + rotation.reshape(3, 3)[:, 2] * geometry.size[g, 2]
        # on the plane through (half, -chamfer) and (half + chamfer, 0), across this rim
        assert face_centre[2] == pytest.approx(sign * face_centre[axis] - half - chamfer, abs=1e-12)
        assert half <= sign * face_centre[axis] <= half + chamfer


@pytest.mark.parametrize("num_ports, chamfered", list(itertools.product(range(1, 7), [True, False])))
def test_mjcf_compiles_for_every_port_count(num_ports, chamfered):
    scene = SceneConfig(num_ports=num_ports, chamfered=chamfered)
    model = compile_scene(scene)
    per_port = scene.geoms_per_port
    assert model.nmocap == num_ports + 1 and model.nu == 6 and model.nq == 6  # the ports and the collider
    assert model.ngeom == 2 + (num_ports + 1) * per_port  # table, peg, ports, collider
    for p in range(num_ports):
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"port{p}")
        np.testing.assert_allclose(model.body_pos[body], scene.default_port_positions()[p])
        first = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"port{p}_g0")
        np.testing.assert_allclose(model.geom_rgba[first], PORT_COLOURS[p], atol=1e-6)
        # a port slot is what the cameras see: it never collides
        geoms = range(first, first + per_port)
        assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in geoms)
    collider = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "collider_g0")
    geoms = range(collider, collider + per_port)
    assert all(model.geom_conaffinity[g] == 1 and model.geom_rgba[g][3] == 0 for g in geoms)  # collides, unseen


@pytest.mark.parametrize("kwargs, field", [
    (dict(num_ports=0), "num_ports"), (dict(num_ports=7), "num_ports"), (dict(num_ports=1.0), "num_ports"),
    (dict(peg_half_width_m=0.0), "peg_half_width_m"), (dict(timestep_s=float("nan")), "timestep_s"),
    (dict(block_half_width_m=0.005), "block_half_width_m"), (dict(port_spacing_m=0.01), "port_spacing_m"),
    (dict(servo_stiffness=(1.0,) * 5), "servo_stiffness"), (dict(carrier_armature=(1, 1, 1, 0, 1, 1)), "carrier_armature"),
    (dict(solver_iterations=0), "solver_iterations"), (dict(max_contact_points=0), "max_contact_points"),
])
def test_scene_config_rejects_bad_fields_by_name(kwargs, field):
    with pytest.raises(ValueError, match=f"SceneConfig.{field} must be"):
        SceneConfig(**kwargs)


@pytest.mark.parametrize("kwargs, field", [
    (dict(target_port=1), "target_port"), (dict(material=3), "material"), (dict(clearance_m=0.0), "clearance_m"),
    (dict(clearance_m=0.02), "clearance_m"), (dict(hole_depth_m=0.02), "hole_depth_m"),
    (dict(chamfer_m=0.0), "chamfer_m"), (dict(chamfer_m=0.005, hole_depth_m=0.004), "chamfer_m"),
    (dict(port_pos=np.zeros((2, 3))), "port_pos"),
])
def test_nominal_task_rejects_bad_arguments_by_name(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field} must"):
        nominal_task(SCENE, **kwargs)


def test_build_mjcf_rejects_a_hole_deeper_than_the_scene_allows():
    with pytest.raises(ValueError, match="^hole_depth_m must be in"):
        build_mjcf(SCENE, hole_depth_m=SCENE.max_hole_depth_m * 1.01)
