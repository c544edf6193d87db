"""The culled contact step (`envs.contact`, `SceneConfig.collide_pairs`) against `mjx.step` over every pair.

* `separation` is a lower bound on the gap between two boxes: random box pairs that it calls apart have no
  contact point in MJX's own box-box (all distances > 0), and boxes whose centres lie inside each other are
  never called apart.
* One step from states in contact (the peg on the hole floor, pressed into a lower wall, on the chamfer, on
  the rim beside the hole; C MuJoCo states, as tests/test_env_physics.py makes them) gives the same qpos,
  qvel and wrist sensor as `mjx.step` with all 13 boxes, to float32 rounding (the zero rows it leaves out are
  summed in another order), and no box beyond the k nearest could touch in any of them.
* The scene refuses settings it cannot honour, naming the field.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import contact
from envs.insertion import EnvConfig, InsertionEnv
from envs.scene import HOME_TIP_HEIGHT_M, MATERIAL_NAMES, MATERIALS, SceneConfig, compile_scene
from envs.tasks import nominal_task

METAL = MATERIAL_NAMES.index("metal")
PAIRS = 6


def random_rotation(rng):
    q = rng.normal(size=4)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
    return mat.reshape(3, 3)


def test_separation_is_a_lower_bound_on_the_gap_between_boxes():
    rng = np.random.default_rng(7)
    model = mujoco.MjModel.from_xml_string("""<mujoco><worldbody>
      <body mocap="true"><geom name="a" type="box" size="1 1 1"/></body>
      <body mocap="true"><geom name="b" type="box" size="1 1 1"/></body></worldbody></mujoco>""")
    data = mujoco.MjData(model)
    apart = inside = 0
    for _ in range(300):
        size = rng.uniform(0.1, 1.0, (2, 3))
        pos = np.stack([np.zeros(3), rng.uniform(-2.0, 2.0, 3)])
        mats = [random_rotation(rng), random_rotation(rng)]
        gap = float(contact.separation(*(jnp.asarray(v) for v in (pos[0], mats[0], size[0], pos[1], mats[1], size[1]))))
        model.geom_size[:] = size
        data.mocap_pos[:] = pos
        for i in range(2):
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, mats[i].ravel())
            data.mocap_quat[i] = quat
        mujoco.mj_forward(model, data)
        if gap > 1e-6:
            apart += 1
            # C MuJoCo's own distance between the two geoms (within a cutoff) is at least the bound
            distance = mujoco.mj_geomDistance(model, data, 0, 1, 10.0, None)
            assert distance >= gap - 1e-6, (gap, distance)
        if np.all(np.abs(mats[1].T @ (pos[0] - pos[1])) < size[1]):
            inside += 1
            assert gap <= 0
    assert apart > 50 and inside > 5  # both kinds were drawn


def joints(tip_x=0.0, tip_y=0.0, tip_z=0.0, rx=0.0, ry=0.0, rz=0.0):
    return np.array([tip_x, tip_y, tip_z - HOME_TIP_HEIGHT_M, rx, ry, rz])


# (clearance, chamfer, start joints, control target): the peg pressed where each kind of box is touched
PRESSES = {
    "floor": (0.0006, 0.0007, joints(tip_x=0.0001, tip_z=-0.0079, ry=0.002), joints(tip_z=-0.0085)),
    "wall": (0.0002, 0.0005, joints(tip_x=0.00015, tip_z=-0.004), joints(tip_x=0.0006, tip_z=-0.004)),
    "chamfer": (0.0006, 0.0007, joints(tip_x=0.0006, tip_y=0.0005, tip_z=0.0003), joints(tip_x=0.0008, tip_z=-0.001)),
    "rim": (0.0003, 0.0004, joints(tip_x=0.0015, tip_y=-0.0012, tip_z=0.0002), joints(tip_x=0.0015, tip_z=-0.0005)),
}


def pressed_states(c_model, start, target, steps=60):
    """C MuJoCo states along a press (every 10th step), each as an MJX Data of `mjx_model`'s layout."""
    data = mujoco.MjData(c_model)
    data.qpos[:] = start
    data.ctrl[:] = target
    mujoco.mj_forward(c_model, data)
    states = []
    for k in range(steps):
        mujoco.mj_step(c_model, data)
        if k % 10 == 9:
            states.append(copy.copy(data))
    return states


@pytest.fixture(scope="module")
def envs():
    full = InsertionEnv(EnvConfig(scene=SceneConfig(collide_pairs=0)))
    culled = InsertionEnv(EnvConfig(scene=SceneConfig(collide_pairs=PAIRS)))
    return full, culled


@pytest.mark.parametrize("case", sorted(PRESSES))
def test_culled_step_matches_mjx_step_over_every_pair_in_contact(envs, case):
    full, culled = envs
    clearance, chamfer, start, target = PRESSES[case]
    params = nominal_task(full.config.scene, clearance_m=clearance, chamfer_m=chamfer, material=METAL)
    c_full = compile_scene(full.config.scene, clearance_m=clearance, chamfer_m=chamfer, material=MATERIALS[METAL])
    c_culled = compile_scene(culled.config.scene, clearance_m=clearance, chamfer_m=chamfer, material=MATERIALS[METAL])
    peg = culled.index.peg_geom
    boxes = tuple(range(culled.index.collider_geom_start, culled.index.collider_geom_start + culled.index.geoms_per_port))
    full_step = jax.jit(mjx.step)
    culled_step = jax.jit(lambda m, d: contact.step(m, d, peg, PAIRS))
    unchecked = jax.jit(lambda m, d, k: contact.unchecked_boxes(m, d, peg, boxes, k), static_argnums=2)
    in_contact = 0
    for state in pressed_states(c_full, start, target):
        a = full_step(full.model(params), mjx.put_data(c_full, state))
        b = culled_step(culled.model(params), mjx.put_data(c_culled, state))
        active = int(np.sum(np.asarray(a._impl.contact.dist) < 0))
        in_contact += active > 0
        assert int(np.sum(np.asarray(b._impl.contact.dist) < 0)) == active
        assert int(unchecked(culled.model(params), b, PAIRS)) == 0
        if case == "rim":  # beside the hole, off both axes: an upper wall and a bevel on each side are near
            assert int(unchecked(culled.model(params), b, 1)) >= 1  # so the counter fires for a k too small
        np.testing.assert_allclose(np.asarray(b.qpos), np.asarray(a.qpos), atol=1e-8, rtol=0)
        np.testing.assert_allclose(np.asarray(b.qvel), np.asarray(a.qvel), atol=1e-5, rtol=0)
        press = np.abs(np.asarray(a.sensordata[:3])).max()
        np.testing.assert_allclose(np.asarray(b.sensordata), np.asarray(a.sensordata), atol=1e-4 * press + 1e-4, rtol=0)
    assert in_contact >= 3, f"{case}: the press never touched"


def test_the_culled_step_is_the_default_only_where_the_scene_allows_it():
    from envs.scene import AUTO_COLLIDE_PAIRS, EV_GUN_SCENE

    assert SceneConfig().pairs_collided == AUTO_COLLIDE_PAIRS
    assert SceneConfig(collide_pairs=0).pairs_collided == 0
    assert SceneConfig(chamfered=False).pairs_collided == 0  # 5 boxes: nothing to leave out
    assert EV_GUN_SCENE.pairs_collided == 0  # the pins' pairs go through MJX's own driver
    assert SceneConfig(max_contact_points=8).pairs_collided == 0


def test_scene_refuses_collide_pairs_it_cannot_honour():
    with pytest.raises(ValueError, match="collide_pairs"):
        SceneConfig(collide_pairs=14)
    with pytest.raises(ValueError, match="collide_pairs"):
        SceneConfig(collide_pairs=4, max_contact_points=8)
    with pytest.raises(ValueError, match="collide_pairs"):
        dataclasses.replace(SceneConfig(), collide_pairs=4, pins=(0.0,))
    with pytest.raises(ValueError, match="cone"):
        SceneConfig(cone="conic")
