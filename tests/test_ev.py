"""The EV charging-gun transfer task: its scene (a hole under every pin, each pin colliding only with its own
hole's boxes), its press fit (tens of newtons to break in, measured in C MuJoCo), its instances, the twin
running it through the loop with a transfer line in the report, and (slow) the oracle and nonsemantic
sources on it in MJX under the full shield."""

from __future__ import annotations

import io

import jax
import mujoco
import numpy as np
import pytest

from envs.ev import EV_CHAMFER_M, EV_CLEARANCE_M, EV_DIFFICULTIES, EV_HOLE_DEPTH_M, sample_ev_tasks
from envs.scene import (EV_GUN_SCENE, EV_INLET, EV_MATERIAL, HOME_TIP_HEIGHT_M, MATERIALS, SceneConfig, build_mjcf,
                        compile_scene)
from hardware import robot_runs
from hardware.recorder import read_trial
from hardware.twin import TwinTask
from paco_jax.constants import EV_GUN_REFERENCE, MATERIAL_REGIME, TASK_REGIMES

SCENE = EV_GUN_SCENE


def ev_model(interference_m=EV_INLET.interference_m, chamfer_m=0.002):
    return compile_scene(SCENE, clearance_m=0.0004, hole_depth_m=EV_HOLE_DEPTH_M, chamfer_m=chamfer_m,
                         material=MATERIALS[EV_MATERIAL], interference_m=interference_m)


def geom(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def collides(model, a, b):
    return bool(model.geom_contype[a] & model.geom_conaffinity[b]) or bool(model.geom_contype[b] & model.geom_conaffinity[a])


def test_every_pin_stands_over_its_own_hole_and_meets_only_that_holes_five_boxes():
    model = ev_model()
    colliders = [geom(model, f"collider_g{g}") for g in range(SCENE.geoms_per_port)]
    assert SCENE.geoms_per_port == 4 + (len(SCENE.pins) + 4) + 8
    hole = SCENE.pin_hole_half_m
    nose = [g for g in colliders if collides(model, geom(model, "peg"), g)]
    assert len(nose) == 12  # four walls, four upper walls, four bevels; never the pin plate
    for k, x in enumerate(SCENE.pins):
        pin = geom(model, f"pin{k}")
        met = [g for g in colliders if collides(model, pin, g)]
        assert len(met) == 5
        # none of the boxes a pin meets covers its hole; the hole is pin_clearance wider than the pin
        for g in met:
            lo, hi = model.geom_pos[g] - model.geom_size[g], model.geom_pos[g] + model.geom_size[g]
            covers_hole = (lo[0] < x + hole - 1e-9 and hi[0] > x - hole + 1e-9 and lo[1] < hole - 1e-9
                           and hi[1] > -hole + 1e-9 and lo[2] > -(EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m) + 1e-9)
            assert not covers_hole, (k, g)
        assert hole - SCENE.pin_half_width_m == pytest.approx(SCENE.pin_clearance_m / 2)
    # and the plain connector keeps its one-peg scene: 13 boxes a port, every collider box meets the peg
    plain = compile_scene(SceneConfig())
    assert SceneConfig().geoms_per_port == 13
    assert all(collides(plain, geom(plain, "peg"), geom(plain, f"collider_g{g}")) for g in range(13))


def press(interference_m, chamfer_m=0.002, kz=2000.0, speed=0.02, seconds=3.0):
    """C MuJoCo: the gun hovering 4 mm above the mouth, its z servo softened to an axial spring `kz` whose
    target descends at `speed` to the EV reference's push goal; (depth (m), push (N): spring force on the
    contacts, i.e. the wrist reading minus the gun's weight) per step."""
    model = ev_model(interference_m, chamfer_m)
    data = mujoco.MjData(model)
    model.actuator_gainprm[2, 0], model.actuator_biasprm[2, 1] = kz, -kz
    model.actuator_biasprm[2, 2] = -2 * np.sqrt(kz * 1.5)
    start = EV_GUN_REFERENCE.hover_height_m - HOME_TIP_HEIGHT_M
    goal = -(EV_GUN_REFERENCE.insertion_depth_m + EV_GUN_REFERENCE.push_depth_m) - HOME_TIP_HEIGHT_M
    data.qpos[2] = data.ctrl[2] = start
    mujoco.mj_forward(model, data)
    weight = float(data.sensordata[2])  # hanging free: the gun's weight along +z
    force = int(model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "wrist_force")])
    depth, push = [], []
    for _ in range(int(seconds / model.opt.timestep)):
        data.ctrl[2] = max(goal, start - speed * data.time)
        mujoco.mj_step(model, data)
        depth.append(-(data.qpos[2] + HOME_TIP_HEIGHT_M))
        push.append(weight - data.sensordata[force + 2])
    return np.array(depth), np.array(push)


def test_the_press_fit_takes_tens_of_newtons_to_break_in_and_the_pins_bottom_in_their_holes():
    for chamfer in EV_CHAMFER_M:
        depth, push = press(EV_INLET.interference_m, chamfer)
        bottom = EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m
        assert depth[-1] == pytest.approx(bottom, abs=3e-4)  # the pins rest on their holes' bottoms
        engaged = (depth > SCENE.pin_length_m) & (depth < bottom - 0.001)  # the nose in the shroud, not bottomed
        assert 25.0 < push[engaged].max() < 60.0, push[engaged].max()  # "tens of N", below IEC 62196-1's 100 N
    depth, push = press(0.0)  # without the press fit the gun slides in on its chamfer and walls
    engaged = (depth > SCENE.pin_length_m) & (depth < EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m - 0.001)
    assert push[engaged].max() < 12.0
    # MuJoCo's regularised friction lets a contact creep below its Coulomb limit, so the press fit resists
    # with the push's rate: a 600 N/m spring slides the gun in at well under half the stiff push's peak
    stiff = press(EV_INLET.interference_m)
    depth, push = press(EV_INLET.interference_m, kz=600.0)
    engaged = (depth > SCENE.pin_length_m) & (depth < EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m - 0.001)
    stiff_engaged = (stiff[0] > SCENE.pin_length_m) & (stiff[0] < EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m - 0.001)
    assert push[engaged].max() < 0.5 * stiff[1][stiff_engaged].max()


def test_ev_instances_lie_in_their_ranges_and_count_inserted_with_the_pins_8_mm_in():
    for difficulty, level in EV_DIFFICULTIES.items():
        params = jax.device_get(sample_ev_tasks(jax.random.key(3), 64, difficulty))
        assert np.all(params.material == EV_MATERIAL) and TASK_REGIMES[MATERIAL_REGIME[EV_MATERIAL]] == "plug"
        np.testing.assert_allclose(params.hole_half[:, 0, 0], SCENE.peg_half_width_m - EV_INLET.interference_m, atol=1e-7)
        clearance = 2 * (params.hole_half[:, 0, 1] - SCENE.peg_half_width_m)
        assert EV_CLEARANCE_M[0] - 1e-7 <= clearance.min() and clearance.max() <= EV_CLEARANCE_M[1] + 1e-7
        assert EV_CHAMFER_M[0] <= params.chamfer.min() and params.chamfer.max() <= EV_CHAMFER_M[1]
        np.testing.assert_allclose(params.insertion_depth + params.chamfer[:, 0], EV_GUN_REFERENCE.insertion_depth_m,
                                   atol=1e-7)
        assert np.abs(params.belief_error[:, 0, :2]).max() <= level.belief_m
        assert np.abs(params.belief_error[:, 0, :2]).max() > 0.5 * level.belief_m
        assert np.abs(params.start_offset[:, :2]).max() <= level.lateral_m
    with pytest.raises(ValueError, match="difficulty must be one of"):
        sample_ev_tasks(jax.random.key(0), 2, "extreme")


def test_twin_tasks_of_the_gun_need_the_insertion_depth_inside_the_pin_holes():
    TwinTask(task="ev-gun", hole_depth_m=0.020, chamfer_m=0.002, material=EV_MATERIAL)
    with pytest.raises(ValueError, match="TwinTask.hole_depth_m must be such that the insertion depth 0.028"):
        TwinTask(task="ev-gun", hole_depth_m=0.012, chamfer_m=0.002, material=EV_MATERIAL)
    with pytest.raises(ValueError, match="TwinTask.task must be one of"):
        TwinTask(task="usb-c")


def test_the_twin_runs_the_gun_through_the_loop_and_the_report_gives_the_transfer_line(tmp_path):
    options = robot_runs.Options(action="run", out=tmp_path, robot="twin", direct=True, pace="fast",
                                 methods=("oracle",), trials=1, task="ev-gun")
    (path, result), = robot_runs.run_command(options)
    assert path.parent.name == "trials-ev-gun" and result.task_success, result.stop_reason
    assert result.final_depth_m >= EV_GUN_REFERENCE.insertion_depth_m
    trial = read_trial(path)
    assert trial.header["task"]["task"] == "ev-gun" and trial.header["loop_settings"]["reference"]["insertion_depth_m"] == 0.028
    push = trial.samples["wrench"][:, 2]  # the contact force on the tool, up the insertion axis
    assert 25.0 < np.nanmax(push) < 60.0  # the press fit's break-in, as the loop's calibrated wrench sees it
    assert (tmp_path / "calibration-ev-gun.json").exists() and not (tmp_path / "calibration.json").exists()
    # the report: Table 4 needs the connector's trials; the transfer line comes from trials-ev-gun/
    connector = robot_runs.Options(action="run", out=tmp_path, robot="twin", direct=True, pace="fast",
                                   methods=("oracle",), trials=1)
    robot_runs.run_command(connector)
    out = io.StringIO()
    robot_runs.report_command(robot_runs.Options(action="report", out=tmp_path), out=out)
    assert "Transfer task ev-gun" in out.getvalue()
    assert "- Oracle script (privileged) succeeds in 1/1 insertions" in out.getvalue()
    assert (tmp_path / "report" / "transfer_ev-gun.md").exists()


@pytest.mark.slow
def test_the_oracle_inserts_ev_instances_in_mjx_under_the_full_shield(tmp_path):
    from experiments import ev

    table = ev.run(ev.EvSettings(trials=2), tmp_path, progress=lambda *a: None)
    easy = table.rows[0]
    assert easy[0] == "easy" and easy[2].startswith("1.000")  # the oracle inserts both easy instances
    assert (tmp_path / "ev_gun.md").exists()


def test_the_connector_scene_is_unchanged_by_the_pin_options():
    text = build_mjcf(SceneConfig())
    assert "pin0" not in text and 'name="peg" size="0.004 0.004 0.01" pos="0 0 0.01"' in text


def test_mjx_holds_the_gun_in_its_press_fit_and_on_its_pin_bottoms_as_c_mujoco_does():
    """Physics parity, as tests/test_env_physics.py holds the connector: the per-instance MJX model of an EV
    instance (`InsertionEnv.model`) against the MJCF compiled afresh for it, stepped with the same servo
    targets from the same state: the gun deep in its press fit (pins 6 mm into their holes), pushed down
    to rest on the pin bottoms, then held. Measured (2-core CPU, float32 MJX): sliding in the press fit MJX
    resists more than C (its 8 box-box contact points against C's 4-6, soft contacts in parallel, as the
    connector's missed-hole press), so the stiff servo lags by up to ~0.15 mm more; once resting on the pin
    bottoms the depth agrees within 2 um and the axial force within 0.5 % (measured 0.2 %), and MJX's asymmetric contact set
    holds the gun 6 um aside and tilted by 1.3e-4 rad (0.04 N m on the 300 N m/rad servo), C's square."""
    import copy

    import jax.numpy as jnp
    from mujoco import mjx

    from envs.ev import ev_env_config
    from envs.insertion import InsertionEnv
    from envs.tasks import nominal_task

    env = InsertionEnv(ev_env_config())
    clearance, chamfer = 0.0005, 0.0018
    params = nominal_task(SCENE, clearance_m=clearance, chamfer_m=chamfer, hole_depth_m=EV_HOLE_DEPTH_M,
                          material=EV_MATERIAL)
    params = params._replace(hole_half=params.hole_half.at[0, 0].set(SCENE.peg_half_width_m - EV_INLET.interference_m))
    model = env.model(params)
    c_model = compile_scene(SCENE, clearance_m=clearance, chamfer_m=chamfer, hole_depth_m=EV_HOLE_DEPTH_M,
                            material=MATERIALS[EV_MATERIAL], interference_m=EV_INLET.interference_m)
    np.testing.assert_allclose(np.asarray(model.geom_size), c_model.geom_size, atol=1e-7)
    np.testing.assert_allclose(np.asarray(model.geom_pos), c_model.geom_pos, atol=1e-7)
    q_at = lambda depth: np.array([0, 0, -depth - HOME_TIP_HEIGHT_M, 0, 0, 0.0])  # noqa: E731
    q0, bottom = q_at(0.026), q_at(EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m + 0.0008)
    ramp, hold = 400, 200
    controls = np.repeat(q0[None], ramp + hold, axis=0)
    controls[:ramp, 2] = np.linspace(q0[2], bottom[2], ramp)
    controls[ramp:, 2] = bottom[2]
    c_data = mujoco.MjData(c_model)
    c_data.qpos[:] = c_data.ctrl[:] = q0
    mujoco.mj_forward(c_model, c_data)
    m_data = mjx.put_data(c_model, copy.copy(c_data))
    step = jax.jit(mjx.step)
    c_trace, m_trace = [], []
    for u in controls:
        c_data.ctrl[:] = u
        mujoco.mj_step(c_model, c_data)
        m_data = step(model, m_data.replace(ctrl=jnp.asarray(u, m_data.ctrl.dtype)))
        c_trace.append(np.concatenate([c_data.qpos, c_data.sensordata]))
        m_trace.append(np.concatenate([np.asarray(m_data.qpos), np.asarray(m_data.sensordata)]))
    c_trace, m_trace = np.array(c_trace), np.array(m_trace)
    assert np.abs(c_trace[:, :6] - m_trace[:, :6]).max() < 3e-4
    settled = slice(-100, None)
    error = np.abs(c_trace[settled, :6] - m_trace[settled, :6]).max(axis=0)
    assert error[2] < 3e-6 and error[:3].max() < 1e-5 and error[3:].max() < 3e-4, error  # m, m, rad
    depth = -(c_trace[-1, 2] + HOME_TIP_HEIGHT_M)
    assert depth == pytest.approx(EV_HOLE_DEPTH_M + SCENE.pin_hole_depth_m, abs=3e-4)  # resting on the pin bottoms
    press_n = abs(c_trace[-1, 8])
    assert press_n > 40.0 and abs(m_trace[-1, 8] - c_trace[-1, 8]) < 5e-3 * press_n
