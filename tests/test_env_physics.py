"""Physics of the insertion scene: MJX against C MuJoCo, and the wrist sensor against statics.

As MuJoCo MJX's own tests hold `mjx.step` to `mujoco.mj_step` (forward_test.py, sensor_test.py): one
model, one initial state, one control sequence, and qpos, qvel and sensordata compared step by step at
stated tolerances. The MJX side is always the batched per-instance path (`InsertionEnv.model(params)`,
i.e. `envs.model.instance_model`) at non-default clearance, chamfer and material; the C side is the MJCF
compiled afresh for that same instance (`compile_scene(scene, clearance_m=..., chamfer_m=...,
material=...)`), an independent route to the same geometry. `c_model_with_params` is held to that fresh
compile separately.

Tolerances (MJX float32 against C float64, 1 ms steps, servo kp 1e5 N/m):

* Free space, 400 steps of a 6-axis sinusoidal command: qpos 1e-7 (m, rad), qvel 1e-5, sensors 1e-4 N
  and N m. float32 carries ~1.2e-7 relative: qpos ~0.03 m rounds at ~4e-9 per operation and the servo
  forces (~1e2 N on the carrier) at ~1e-5 N; measured: 6e-9, 1e-6, 1.2e-5.
* Contact, the peg pressed onto the hole floor (soft rubber, ~19 N, quasi-static ramp then hold): a
  contact is a stiff spring that both sides resolve with a 4-iteration solver and different contact
  point sets (C's box-box gives 4-6 points, MJX's 8), so the impact step differs; over the whole
  trajectory qpos within 1e-5 m (1.4 % of the 0.7 mm travel; measured 3e-6), and once settled (the last
  100 steps) qpos within 1e-6 m (the servo turns 1 um into 0.1 N) and the wrist force within 0.5 % of the
  press (measured 0.08 %).
* One step from states taken along a C trajectory (free and in contact): qpos 1e-6, qvel 1e-3 m/s,
  sensors 0.5 % of the press + 0.02 N. In free space and pressed the one-step errors are ~1e-9 m,
  ~1e-6 m/s, ~1e-2 N; the bound is set by the touch-down step, where MJX ignores contact points shallower
  than 1 um (its box-box clipping tolerance, see the top-face test) and C does not: 5e-7 m, 5e-4 m/s,
  1.3e-2 N there.

Sensor statics (C MuJoCo, float64, at rest after the critically damped servo settles): the force sensor
reads the force the carrier exerts on the connector, in the wrist site's frame. Hanging free it is the
weight m g (m from the model, g = 9.81) along world +z, and the torque (com - site) x m g; pressed onto the
floor, the reading rotated to world equals m g z minus the sum of the contact forces MuJoCo reports
(`mj_contactForce`, rotated by each contact frame), and the torque balances theirs about the site. The
residual is the connector's inertial term (m a, I alpha), bounded from the measured qacc at rest (a
chamfer press on metal still creeps at ~1e-5 m/s), plus 1e-6 relative.
"""

from __future__ import annotations

import copy
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.insertion import InsertionEnv, c_model_with_params
from envs.scene import HOME_TIP_HEIGHT_M, MATERIAL_NAMES, MATERIALS, compile_scene
from envs.tasks import nominal_task

GRAVITY = 9.81
RUBBER, METAL, PLASTIC = (MATERIAL_NAMES.index(name) for name in ("soft_rubber", "metal", "rigid_plastic"))


@pytest.fixture(scope="module")
def env():
    return InsertionEnv()


@pytest.fixture(scope="module")
def mjx_step(env):
    """The environment's physics step (`mjx.step`, or the culled step of `envs.contact` where the scene sets
    `collide_pairs`), jitted once for the scene (every instance model has the same structure)."""
    step = jax.jit(env.physics_step)
    model, c_model = instance(env, 0.0006, 0.0007, RUBBER)
    jax.block_until_ready(step(model, to_mjx(c_model, mujoco.MjData(c_model))))
    return step


def instance(env, clearance_m, chamfer_m, material):
    """(the MJX per-instance model, the C model compiled from the MJCF of that same instance)."""
    params = nominal_task(env.config.scene, clearance_m=clearance_m, chamfer_m=chamfer_m, material=material)
    c_model = compile_scene(env.config.scene, clearance_m=clearance_m, chamfer_m=chamfer_m,
                            material=MATERIALS[material])
    return env.model(params), c_model


def to_mjx(c_model, c_data):
    """An MJX copy of a C state (from a snapshot: `put_data` may share the C buffers that `mj_step` mutates)."""
    return mjx.put_data(c_model, copy.copy(c_data))


def joints(tip_x=0.0, tip_y=0.0, tip_z=0.0, rx=0.0, ry=0.0, rz=0.0):
    """Joint coordinates for a tip (connector end) at world (x, y, z) with a small rotation (rx, ry, rz)."""
    return np.array([tip_x, tip_y, tip_z - HOME_TIP_HEIGHT_M, rx, ry, rz])


def c_start(c_model, q):
    data = mujoco.MjData(c_model)
    data.qpos[:] = q
    data.ctrl[:] = q
    mujoco.mj_forward(c_model, data)
    return data


def run_both(step, model, c_model, q0, controls):
    """Step C and MJX from the same state with the same controls; per-step (qpos, qvel, sensordata) of each."""
    c_data = c_start(c_model, q0)
    m_data = to_mjx(c_model, c_data)
    c_trace, m_trace = [], []
    for u in controls:
        c_data.ctrl[:] = u
        mujoco.mj_step(c_model, c_data)
        m_data = step(model, m_data.replace(ctrl=jnp.asarray(u, m_data.ctrl.dtype)))
        c_trace.append(np.concatenate([c_data.qpos, c_data.qvel, c_data.sensordata]))
        m_trace.append(np.concatenate([np.asarray(m_data.qpos), np.asarray(m_data.qvel), np.asarray(m_data.sensordata)]))
    return np.array(c_trace), np.array(m_trace)


def free_space_controls(n, dt):
    t = np.arange(n) * dt
    wave = lambda amp, hz, phase=0.0: amp * np.sin(2 * np.pi * hz * t + phase)  # noqa: E731
    return np.stack([wave(0.003, 3), wave(0.002, 2, 0.5), 0.02 - HOME_TIP_HEIGHT_M + wave(0.004, 4),
                     wave(0.03, 3), wave(-0.02, 5), wave(0.05, 2)], axis=1)


def press_controls(q0, target_tip_z, ramp, hold):
    """Lower the tip's target linearly to `target_tip_z` over `ramp` steps, then hold it."""
    controls = np.repeat(q0[None], ramp + hold, axis=0)
    z0, z1 = q0[2], target_tip_z - HOME_TIP_HEIGHT_M
    controls[:, 2] = z0 + (z1 - z0) * np.minimum(1.0, np.arange(ramp + hold) / ramp)
    return controls


def settle(c_model, data, steps):
    for _ in range(steps):
        mujoco.mj_step(c_model, data)
    mujoco.mj_forward(c_model, data)
    return data


def peg_contact_wrench(c_model, data, peg_geom, about):
    """Sum of the contact forces on the peg in world axes, and their torque about the point `about`."""
    force, torque = np.zeros(3), np.zeros(3)
    local = np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        if peg_geom not in (contact.geom1, contact.geom2):
            continue
        mujoco.mj_contactForce(c_model, data, i, local)
        # mj_contactForce is the force of geom1 on geom2 in the contact frame (rows: normal, tangents).
        on_geom2 = contact.frame.reshape(3, 3).T @ local[:3]
        f = on_geom2 if contact.geom2 == peg_geom else -on_geom2
        force += f
        torque += np.cross(contact.pos - about, f)
    return force, torque


def wrist_reading(env, data):
    i = env.index
    return np.concatenate([data.sensordata[i.force_adr:i.force_adr + 3], data.sensordata[i.torque_adr:i.torque_adr + 3]])


# ------------------------------------------------------------------------------------------ geometry


COLLISION_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_friction", "geom_solref", "geom_solimp")


def collision_geoms(env):
    """The peg and the collider (the one port of collision boxes, on the target here)."""
    i = env.index
    return [i.peg_geom, *range(i.collider_geom_start, i.collider_geom_start + i.geoms_per_port)]


def visual_geoms(env):
    i = env.index
    return list(range(i.port_geom_start, i.port_geom_start + i.num_ports * i.geoms_per_port))


@pytest.mark.parametrize("clearance_m, chamfer_m, material", [(0.0002, 0.0005, METAL), (0.0006, 0.0008, RUBBER)])
def test_instance_model_has_the_geometry_and_material_of_the_mjcf_compiled_for_that_instance(
        env, clearance_m, chamfer_m, material):
    model, c_model = instance(env, clearance_m, chamfer_m, material)
    geoms = collision_geoms(env)
    for field in COLLISION_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(model, field))[geoms], getattr(c_model, field)[geoms],
                                   atol=1e-7, rtol=1e-6, err_msg=field)
    # what the cameras see is the same geometry as what collides
    for field in ("geom_size", "geom_pos", "geom_quat"):
        np.testing.assert_allclose(np.asarray(getattr(model, field))[visual_geoms(env)],
                                   np.asarray(getattr(model, field))[geoms[1:]], atol=1e-7, err_msg=field)


def box_corners(pos, size, quat):
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(quat, float))
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    return np.asarray(pos) + (signs * np.asarray(size)) @ rotation.reshape(3, 3).T


def uncovered_geoms(c_model):
    """Port and peg geoms (all boxes) whose corners stick out of their own bounding volumes: geom_aabb and
    geom_rbound (geom frame) and the leaf of the body's BVH that holds the geom (bvh_aabb, in the body's
    inertial frame)."""
    out = set()
    for g in range(c_model.ngeom):
        if c_model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        size = c_model.geom_size[g]
        aabb = c_model.geom_aabb[g]
        if np.any(size > aabb[3:] + np.abs(aabb[:3]) + 1e-9) or np.linalg.norm(size) > c_model.geom_rbound[g] + 1e-9:
            out.add(g)
        body = c_model.geom_bodyid[g]
        start, count = c_model.body_bvhadr[body], c_model.body_bvhnum[body]
        for node in range(start, start + count):
            if c_model.bvh_nodeid[node] == g:
                centre, half = c_model.bvh_aabb[node, :3], c_model.bvh_aabb[node, 3:]
                inertial = np.zeros(9)
                mujoco.mju_quat2Mat(inertial, c_model.body_iquat[body])
                points = (box_corners(c_model.geom_pos[g], size, c_model.geom_quat[g]) - c_model.body_ipos[body]) \
                    @ inertial.reshape(3, 3)
                if np.any(np.abs(points - centre) > half + 1e-9):
                    out.add(g)
    return out


def test_fresh_compile_bounds_every_geom(env):
    fresh = compile_scene(env.config.scene, clearance_m=0.0002, chamfer_m=0.0008, material=MATERIALS[METAL])
    assert uncovered_geoms(fresh) == set()


def test_c_model_with_params_bounds_every_geom(env):
    """C MuJoCo culls collision pairs with geom_aabb / geom_rbound and the body BVH (bvh_aabb), which the
    compiler derived from the default geometry; writing new sizes without them leaves stale bounds that
    smaller clearance or a larger chamfer outgrow."""
    params = nominal_task(env.config.scene, clearance_m=0.0002, chamfer_m=0.0008, material=METAL)
    copied = c_model_with_params(env, params)
    fresh = compile_scene(env.config.scene, clearance_m=0.0002, chamfer_m=0.0008, material=MATERIALS[METAL])
    geoms = collision_geoms(env)
    np.testing.assert_allclose(copied.geom_size[geoms], fresh.geom_size[geoms], atol=1e-7)  # the new geometry
    assert uncovered_geoms(copied) == set()


def test_c_model_with_params_sees_the_wall_contact_that_mjx_and_the_compiled_instance_see(env, mjx_step):
    """Clearance 0.2 mm (walls 0.1 mm closer than the compiled default's 0.4 mm): the peg, 4 mm deep,
    pressed 0.05 mm into the +x lower wall."""
    clearance = 0.0002
    params = nominal_task(env.config.scene, clearance_m=clearance, chamfer_m=0.0005, material=METAL)
    q = joints(tip_x=clearance / 2 + 5e-5, tip_z=-0.004)
    model, fresh = instance(env, clearance, 0.0005, METAL)
    wall = env.index.collider_geom_start  # collider_g0, the +x lower wall of the port it stands on
    touched = lambda m: {int(c.geom2) for c in c_start(m, q).contact if c.geom1 == env.index.peg_geom}  # noqa: E731
    stepped = mjx_step(model, to_mjx(fresh, c_start(fresh, q)))
    mjx_geoms = np.asarray(stepped._impl.contact.geom)[np.asarray(stepped._impl.contact.dist) < 0][:, 1]
    assert wall in set(mjx_geoms.tolist()) and wall in touched(fresh)
    assert wall in touched(c_model_with_params(env, params))


# ------------------------------------------------------------------------------------ MJX against C


def test_free_space_trajectory_agrees_with_c_mujoco_for_400_steps(env, mjx_step):
    model, c_model = instance(env, 0.0006, 0.0007, RUBBER)
    controls = free_space_controls(400, env.config.scene.timestep_s)
    c_trace, m_trace = run_both(mjx_step, model, c_model, joints(tip_z=0.02), controls)
    nq, nv = c_model.nq, c_model.nv
    assert np.abs(c_trace[:, nq:nq + nv]).max() > 0.1  # it moved (tip speeds ~0.1 m/s)
    np.testing.assert_allclose(m_trace[:, :nq], c_trace[:, :nq], atol=1e-7, rtol=0)
    np.testing.assert_allclose(m_trace[:, nq:nq + nv], c_trace[:, nq:nq + nv], atol=1e-5, rtol=0)
    np.testing.assert_allclose(m_trace[:, nq + nv:], c_trace[:, nq + nv:], atol=1e-4, rtol=0)


def test_floor_press_trajectory_agrees_with_c_mujoco(env, mjx_step):
    """Peg centred in a 0.6 mm clearance hole, 0.5 mm above the floor, its target ramped 0.2 mm below the
    floor over 150 steps (4.7 mm/s) and held 150: a ~19 N quasi-static press."""
    model, c_model = instance(env, 0.0006, 0.0007, RUBBER)
    floor = -0.008
    q0 = joints(tip_z=floor + 0.0005)
    c_trace, m_trace = run_both(mjx_step, model, c_model, q0, press_controls(q0, floor - 0.0002, 150, 150))
    nq, i = c_model.nq, env.index
    force = slice(c_model.nq + c_model.nv + i.force_adr, c_model.nq + c_model.nv + i.force_adr + 3)
    press = np.abs(c_trace[-1, force]).max()
    assert 15.0 < press < 25.0  # the servo's 0.2 mm at 1e5 N/m, less the weight
    np.testing.assert_allclose(m_trace[:, :nq], c_trace[:, :nq], atol=1e-5, rtol=0)
    np.testing.assert_allclose(m_trace[-100:, :nq], c_trace[-100:, :nq], atol=1e-6, rtol=0)
    np.testing.assert_allclose(m_trace[-100:, force], c_trace[-100:, force], atol=5e-3 * press, rtol=0)


def test_one_step_from_states_along_a_c_trajectory_agrees_with_c_mujoco(env, mjx_step):
    """From 30 states of a C trajectory (approach in free space, impact, press on the floor), one MJX step
    and one C step from the same state: the error one step makes, which is what must be small."""
    model, c_model = instance(env, 0.0006, 0.0007, RUBBER)
    floor = -0.008
    q0 = joints(tip_x=0.0001, tip_z=floor + 0.0005, ry=0.002)
    controls = press_controls(q0, floor - 0.0002, 150, 150)
    c_data = c_start(c_model, q0)
    checked_in_contact = 0
    for k, u in enumerate(controls):
        c_data.ctrl[:] = u
        if k % 10 == 5:
            m_next = mjx_step(model, to_mjx(c_model, c_data))
            c_next = copy.copy(c_data)
            mujoco.mj_step(c_model, c_next)
            press = np.abs(c_next.sensordata[:3]).max()
            checked_in_contact += c_next.ncon > 0
            np.testing.assert_allclose(np.asarray(m_next.qpos), c_next.qpos, atol=1e-6, rtol=0, err_msg=f"step {k}")
            np.testing.assert_allclose(np.asarray(m_next.qvel), c_next.qvel, atol=1e-3, rtol=0, err_msg=f"step {k}")
            np.testing.assert_allclose(np.asarray(m_next.sensordata), c_next.sensordata, atol=5e-3 * press + 2e-2,
                                       rtol=0, err_msg=f"step {k}")
        mujoco.mj_step(c_model, c_data)
    assert checked_in_contact >= 15


@pytest.mark.parametrize("material", [PLASTIC, METAL])
def test_top_face_press_with_a_stiff_material_settles_in_mjx_near_c(env, mjx_step, material):
    """The peg 1.5 mm off the hole (its bottom on the rim's flat top), target 0.3 mm into the top: both settle
    (no chatter; MJX's box-box clipping drops contact points shallower than its absolute 1e-6 m thresholds,
    mjx/_src/collision_convex.py, and `envs.scene.MATERIALS` is soft enough to rest at 100+ um), but not at
    the same force. Where parity stops: MJX's box-box makes 8 contact points on this face (4 of them on the
    chamfer, duplicated) where C makes 6, and soft contacts at one penetration add like springs in parallel,
    so MJX rests stiffer (measured: plastic 15.2 N vs C 11.8 N, metal 23.5 N vs 21.1 N). A missed-hole press
    therefore reads up to ~30% higher in the engine than on the C twin; in-hole insertion (above) agrees."""
    model, c_model = instance(env, 0.0003, 0.0004, material)
    q0 = joints(tip_x=0.0015, tip_z=0.0005)
    c_trace, m_trace = run_both(mjx_step, model, c_model, q0, press_controls(q0, -0.0003, 150, 400))
    fz = c_model.nq + c_model.nv + env.index.force_adr + 2
    hold_c, hold_m = c_trace[-100:, fz], m_trace[-100:, fz]
    assert np.ptp(hold_c) < 1e-3 * np.abs(hold_c).mean()  # C is at rest
    assert np.ptp(hold_m) < 0.10 * np.abs(hold_m).mean()  # MJX rests too, with a slow wobble of ~1 N
    assert np.abs(hold_c).mean() < np.abs(hold_m).mean() < 1.35 * np.abs(hold_c).mean()  # stiffer, bounded


# ---------------------------------------------------------------------------------- the wrist sensor


def test_connector_mass_is_what_the_scene_config_says(env):
    assert env.connector_mass_kg == pytest.approx(env.config.scene.connector_mass_kg, rel=1e-12)
    np.testing.assert_allclose(env.mj_model.opt.gravity, [0, 0, -GRAVITY])


@pytest.mark.parametrize("tilt", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.4)], ids=["upright", "tilted"])
def test_wrist_sensor_reads_the_connector_weight_in_its_own_frame_at_rest(env, mjx_step, tilt):
    model, c_model = instance(env, 0.0006, 0.0007, RUBBER)
    data = settle(c_model, c_start(c_model, joints(tip_z=0.01, rx=tilt[0], ry=tilt[1], rz=tilt[2])), 400)
    i = env.index
    weight = env.connector_mass_kg * GRAVITY * np.array([0.0, 0.0, 1.0])  # what holds the connector up
    rotation = data.site_xmat[i.wrist_site].reshape(3, 3)
    lever = data.xipos[i.connector_body] - data.site_xpos[i.wrist_site]
    expected = np.concatenate([rotation.T @ weight, rotation.T @ np.cross(lever, weight)])
    reading = wrist_reading(env, data)
    np.testing.assert_allclose(reading, expected, atol=1e-6, rtol=1e-6)
    if any(tilt):  # the site turned with the hinge targets (within the servo's sag under the weight)
        assert np.linalg.norm(reading[:3] - weight) > 0.1 * np.linalg.norm(weight)
        assert np.abs(data.qpos[3:6] - np.asarray(tilt)).max() < 1e-4
    m_reading = np.asarray(mjx_step(model, to_mjx(c_model, data)).sensordata)
    np.testing.assert_allclose(m_reading, data.sensordata, atol=1e-5, rtol=0)


def _settled_press(env, c_model, q0, target_tip_z):
    data = c_start(c_model, q0)
    for u in press_controls(q0, target_tip_z, 150, 250):
        data.ctrl[:] = u
        mujoco.mj_step(c_model, data)
    mujoco.mj_forward(c_model, data)
    assert np.abs(data.qvel).max() < 1e-4 and np.abs(data.qacc).max() < 1e-3, "not at rest"
    return data


def inertial_bound(env, data):
    """(force, torque) bounds on the connector's inertial terms (m a, I alpha + m r x a), twice over."""
    m, length = env.connector_mass_kg, env.config.scene.peg_length_m
    linear = np.abs(data.qacc[:3]).max() + np.abs(data.qacc[3:]).max() * length
    inertia = float(np.max(env.mj_model.body_inertia[env.index.connector_body]))
    return 2 * m * linear + 1e-6, 2 * (m * linear * length + inertia * np.abs(data.qacc[3:]).max()) + 1e-8


PRESSES = {
    # the hole floor, peg centred, soft rubber
    "floor": dict(material=RUBBER, clearance=0.0006, chamfer=0.0007, q0=joints(tip_z=-0.0075), target=-0.0082),
    # the +x chamfer, peg 0.6 mm off-centre, metal (mu 0.2 < tan 45 deg: it slides down the bevel)
    "chamfer": dict(material=METAL, clearance=0.0006, chamfer=0.0007, q0=joints(tip_x=0.0006, tip_z=0.0005),
                    target=-0.0006),
}


@pytest.mark.parametrize("case", sorted(PRESSES))
def test_wrist_reading_balances_the_contact_forces_mujoco_reports(env, case):
    spec = PRESSES[case]
    _, c_model = instance(env, spec["clearance"], spec["chamfer"], spec["material"])
    data = _settled_press(env, c_model, spec["q0"], spec["target"])
    i = env.index
    site = data.site_xpos[i.wrist_site]
    contact_force, contact_torque = peg_contact_wrench(c_model, data, i.peg_geom, site)
    assert np.linalg.norm(contact_force) > 5.0
    m = env.connector_mass_kg
    gravity = np.array([0.0, 0.0, -GRAVITY])
    rotation = data.site_xmat[i.wrist_site].reshape(3, 3)
    reading = wrist_reading(env, data)
    lever = data.xipos[i.connector_body] - site
    # statics of the connector: carrier's force + contacts + weight = 0, and the same for torques about the site
    force_bound, torque_bound = inertial_bound(env, data)
    np.testing.assert_allclose(rotation @ reading[:3], -contact_force - m * gravity, atol=force_bound, rtol=1e-6)
    np.testing.assert_allclose(rotation @ reading[3:], -contact_torque - np.cross(lever, m * gravity),
                               atol=torque_bound, rtol=1e-6)
    # and of the whole carrier along z (gravity-compensated carrier, connector weight, servo spring and
    # damper): the contacts carry what the servo pushes plus the weight
    kp = env.config.scene.servo_stiffness[2]
    spring = kp * (data.ctrl[2] - data.qpos[2])
    assert data.actuator_force[2] == pytest.approx(spring, abs=1e3 * abs(data.qvel[2]) + 1e-9)  # kv < 1e3
    z_inertia = c_model.body_subtreemass[1] + c_model.dof_armature[2]  # carrier + connector + armature
    assert contact_force[2] == pytest.approx(m * GRAVITY - data.actuator_force[2],
                                             abs=2 * z_inertia * abs(data.qacc[2]) + 1e-6)


def _pressed_with_tare(env, case):
    spec = PRESSES[case]
    model, c_model = instance(env, spec["clearance"], spec["chamfer"], spec["material"])
    free = settle(c_model, c_start(c_model, spec["q0"]), 300)
    return model, c_model, wrist_reading(env, free), _settled_press(env, c_model, spec["q0"], spec["target"])


@pytest.mark.parametrize("case", sorted(PRESSES))
def test_contact_wrench_is_the_contact_force_moved_to_the_tip(env, case):
    """`InsertionEnv.contact_wrench` with the free-space tare at the start pose: the contact forces, and
    their torque about the tip, in world axes."""
    _, c_model, tare, data = _pressed_with_tare(env, case)
    i = env.index
    force, torque = peg_contact_wrench(c_model, data, i.peg_geom, data.site_xpos[i.tip_site])
    wrench = np.asarray(env.contact_wrench(data, wrist_reading(env, data), tare))
    # the tare holds the weight as seen at the start orientation; the press turns the peg by < 1e-3 rad,
    # which turns 0.49 N of weight by < 5e-4 N
    scale = np.linalg.norm(force)
    np.testing.assert_allclose(wrench[:3], force, atol=1e-3 + 1e-4 * scale, rtol=0)
    np.testing.assert_allclose(wrench[3:], torque, atol=2e-5 + 1e-4 * scale * env.config.scene.peg_length_m, rtol=0)


@pytest.mark.parametrize("case", sorted(PRESSES))
def test_mjx_contact_wrench_matches_c_at_the_same_pressed_state(env, mjx_step, case):
    """MJX's wrist reading, through `contact_wrench`, at a C state pressed at rest. On the chamfer (metal)
    MJX's box-box clips 8 points where C finds 4-6 along the edge: 1.3 % of the press was measured there."""
    model, c_model, tare, data = _pressed_with_tare(env, case)
    wrench = np.asarray(env.contact_wrench(data, wrist_reading(env, data), tare))
    scale = np.linalg.norm(wrench[:3])
    m_data = mjx_step(model, to_mjx(c_model, data))  # its sensordata is the reading at the input state
    m_wrench = np.asarray(env.contact_wrench(m_data, wrist_reading(env, m_data), jnp.asarray(tare, jnp.float32)))
    # float32 MJX, 8 contact points against C's 4-6 at the same state: 2 % of the press. On a line contact
    # (the chamfer edge) the two spread their points differently along the edge, which moves the centroid
    # by ~0.8 mm (0.011 N m at 14 N measured): the torque gets 5 % of the press at the 2 cm lever.
    np.testing.assert_allclose(m_wrench[:3], wrench[:3], atol=2e-2 * scale + 1e-4, rtol=0)
    np.testing.assert_allclose(m_wrench[3:], wrench[3:], atol=5e-2 * scale * env.config.scene.peg_length_m + 1e-5,
                               rtol=0)
