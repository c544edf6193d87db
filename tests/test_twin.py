"""The digital twin: its kinematics, its flange sensor, its protective stop, its clocks and its calibration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import mujoco  # noqa: E402, F401  (the dev extra installs it: missing, the run fails rather than skips)

from hardware.aubo import rotvec_to_matrix  # noqa: E402
from hardware.calibration import calibrate  # noqa: E402
from hardware.interfaces import CommandStatus, ForceTorqueSensor, Robot  # noqa: E402
from hardware.loop import LockstepPacer, collect_static_poses, static_pose_set  # noqa: E402
from hardware.twin import (SensorModel, Twin, TwinBackend, TwinRobot, TwinSensor, TwinTask,  # noqa: E402
                           matrix_to_xyz_euler)
from hardware.aubo_emulator import ControllerBackend  # noqa: E402

GRAVITY = 9.81  # MuJoCo's default gravity, which the scene keeps


def quiet_sensor(**changes) -> SensorModel:
    return SensorModel(**{"noise_std": (0.0,) * 6, **changes})


def test_xyz_euler_angles_rebuild_the_rotation_in_the_carriers_hinge_order():
    rng = np.random.default_rng(3)
    for _ in range(200):
        rotvec = rng.uniform(-0.7, 0.7, 3)
        a, b, c = matrix_to_xyz_euler(rotvec_to_matrix(rotvec))
        rx = rotvec_to_matrix([a, 0, 0])
        ry = rotvec_to_matrix([0, b, 0])
        rz = rotvec_to_matrix([0, 0, c])
        np.testing.assert_allclose(rx @ ry @ rz, rotvec_to_matrix(rotvec), atol=1e-12)


def test_a_servo_target_is_reached_and_read_back_as_the_same_pose():
    twin = Twin(sensor=quiet_sensor())
    target = twin.tcp_pose() + np.array([0.002, -0.001, 0.003, 0.10, -0.05, 0.20])
    assert twin.command(target) is None
    twin.step(1500)
    pose = twin.tcp_pose()
    np.testing.assert_allclose(pose[:3], target[:3], atol=2e-5)  # the connector's weight sags the stiff servo ~5 um
    np.testing.assert_allclose(rotvec_to_matrix(pose[3:]), rotvec_to_matrix(target[3:]), atol=2e-3)


def test_sensor_reads_the_connector_weight_in_the_sensor_frame_plus_its_bias():
    bias = (0.3, -0.2, 0.5, 0.01, -0.02, 0.005)
    twin = Twin(sensor=quiet_sensor(bias=bias))
    mass = twin.scene.connector_mass_kg
    twin.step(500)  # settled: at reset the servo has not yet taken the weight
    np.testing.assert_allclose(twin.sensor_reading() - bias, [0, 0, -mass * GRAVITY, 0, 0, 0], atol=1e-6)
    tilt = np.array([0.5, 0.0, 0.0])
    twin.command(np.concatenate([twin.tcp_pose()[:3], tilt]))
    twin.step(1500)
    weight_in_sensor = rotvec_to_matrix(twin.tcp_pose()[3:]).T @ np.array([0, 0, -mass * GRAVITY])
    reading = twin.sensor_reading() - bias
    np.testing.assert_allclose(reading[:3], weight_in_sensor, atol=2e-3)
    centre = np.array([0.0, 0.0, -twin.scene.peg_length_m / 2])  # the peg's centre of mass below the wrist site
    np.testing.assert_allclose(reading[3:], np.cross(centre, weight_in_sensor), atol=2e-4)


@pytest.mark.parametrize("material", [0, 1, 2], ids=["rubber", "plastic", "metal"])
def test_pressing_into_the_port_floor_reads_an_upward_contact_force_on_the_tool(material):
    """The floor stops the connector within the contact's softness (envs.scene.MATERIALS: plastic's soft
    contact yields most, 0.33 mm at 17 N; rubber 0.02 mm at 48 N) and pushes it up."""
    twin = Twin(TwinTask(hole_depth_m=0.008, material=material), sensor=quiet_sensor(bias=(0.0,) * 6))
    resting = twin.sensor_reading()
    target = np.array([0.0, 0.0, -0.0085, 0.0, 0.0, 0.0])  # 0.5 mm below the hole's floor
    start = twin.tcp_pose()
    for k in range(1, 301):  # a straight ramp at 10 mm/s, as the loop would stream it
        twin.command(start + k / 300 * (target - start))
        twin.step(4)
    twin.step(500)
    depth, lateral = twin.insertion_state()
    assert 0.008 <= depth < 0.008 + 4e-4
    assert lateral < 1e-3
    assert twin.sensor_reading()[2] - resting[2] > 5.0  # the floor pushes the connector up


def test_twin_robot_protective_stops_on_a_non_finite_or_out_of_workspace_target():
    twin = Twin()
    robot = TwinRobot(twin)
    assert isinstance(robot, Robot)
    robot.connect()
    assert robot.enter_servo().status == CommandStatus.OK
    joints = twin.data.ctrl.copy()
    outcome = robot.servo_cartesian(np.array([0.0, 0.0, 0.01, np.nan, 0.0, 0.0]))
    assert outcome.status == CommandStatus.STOP and "not 6 finite" in outcome.message
    np.testing.assert_array_equal(twin.data.ctrl, joints)  # the refused target moved nothing
    assert twin.safety_mode == 5
    assert robot.servo_cartesian(twin.tcp_pose()).status == CommandStatus.HOLD  # servo mode is off after the stop
    assert robot.enter_servo().status == CommandStatus.STOP  # a protective stop refuses servo mode
    twin.reset()
    assert robot.enter_servo().status == CommandStatus.OK
    far = twin.tcp_pose() + np.array([0.5, 0, 0, 0, 0, 0])
    outcome = robot.servo_cartesian(far)
    assert outcome.status == CommandStatus.STOP and "workspace box" in outcome.message
    assert twin.safety_mode == 5


def test_servo_cartesian_before_enter_servo_holds_and_moves_nothing():
    twin = Twin()
    robot = TwinRobot(twin)
    robot.connect()
    assert robot.servo_cartesian(twin.tcp_pose()).status == CommandStatus.HOLD
    assert twin.targets == []


def test_twin_sensor_goes_stale_when_physics_stops_and_counts_each_new_step():
    twin = Twin()
    sensor = TwinSensor(twin)
    assert isinstance(sensor, ForceTorqueSensor)
    sensor.start()
    first = sensor.latest()
    assert sensor.latest().sequence == first.sequence and sensor.latest().stamp_s == first.stamp_s
    twin.step(4)
    second = sensor.latest()
    assert second.sequence == first.sequence + 1
    assert second.stamp_s == pytest.approx(first.stamp_s + 0.004)


def test_lockstep_stepping_is_refused_while_the_realtime_thread_owns_the_clock():
    twin = Twin()
    twin.start_realtime()
    try:
        with pytest.raises(RuntimeError, match="real-time thread"):
            twin.step(1)
    finally:
        twin.stop_realtime()
    before = twin.time_s
    twin.step(2)
    assert twin.time_s == pytest.approx(before + 0.002)


def test_calibration_on_the_twin_recovers_the_bias_and_the_connector_load():
    bias = (0.3, -0.2, 0.5, 0.01, -0.02, 0.005)
    twin = Twin(sensor=SensorModel(bias=bias))
    robot, sensor = TwinRobot(twin), TwinSensor(twin)
    robot.connect()
    sensor.start()
    home = twin.tcp_pose() + np.array([0, 0, 0.016, 0, 0, 0])
    rotations, wrenches = collect_static_poses(robot, sensor, LockstepPacer(twin), static_pose_set(home))
    fit = calibrate(rotations, wrenches)
    assert fit.pose_count == 7
    np.testing.assert_allclose(fit.bias_n_nm, bias, atol=5e-3)
    assert fit.mass_kg == pytest.approx(twin.scene.connector_mass_kg, rel=0.02)
    np.testing.assert_allclose(fit.center_of_mass_m, [0, 0, -twin.scene.peg_length_m / 2], atol=1e-3)
    assert not robot.in_servo and twin.stops >= 1  # the routine leaves servo mode and stops the arm


@pytest.mark.parametrize("changes, field", [
    (dict(clearance_m=-1e-4), "clearance_m"), (dict(chamfer_m=0.01), "chamfer_m"), (dict(material=7), "material"),
    (dict(belief_error_m=(0.01, 0, 0)), "belief_error_m"), (dict(port_position_m=(0, math.nan, 0)), "port_position_m"),
    (dict(start_offset=(0,) * 5), "start_offset"), (dict(hole_depth_m=0.004), "hole_depth_m"),
])
def test_task_rejects_bad_fields_naming_them(changes, field):
    with pytest.raises(ValueError, match=f"TwinTask.{field}"):
        TwinTask(**changes)


def test_task_round_trips_through_a_plain_dict_and_rejects_unknown_keys():
    task = TwinTask(belief_error_m=(1e-4, -2e-4, 0.0), material=2)
    assert TwinTask.from_dict(task.to_dict()) == task
    with pytest.raises(ValueError, match="unknown field"):
        TwinTask.from_dict({"clearence_m": 1e-4})


def test_controller_backend_serves_the_twin_and_its_frames_to_the_drivers():
    backend = TwinBackend(TwinTask().to_dict())
    try:
        assert isinstance(backend, ControllerBackend)
        assert backend.ft_url.startswith("tcp://127.0.0.1:")
        pose = backend.tcp_pose()
        backend.servo_cartesian(pose + np.array([0, 0, 0.001, 0, 0, 0]))
        assert backend.safety_mode() == 1 and len(backend.targets) == 1
        backend.servo_cartesian(pose + np.array([1.0, 0, 0, 0, 0, 0]))  # out of the twin's workspace
        assert backend.safety_mode() == 5
        backend.reset_task(TwinTask(belief_error_m=(2e-4, 0, 0)).to_dict())
        assert backend.safety_mode() == 1 and backend.targets == []
    finally:
        backend.close()


def test_the_loops_default_part_is_the_twins_default_material_with_its_force_limit():
    from envs.scene import MATERIALS
    from hardware.loop import TrialTask
    defaults = {f.name: f.default for f in dataclasses.fields(TrialTask)}
    assert defaults["material"] == TwinTask().material
    assert defaults["material_force_limit_n"] == MATERIALS[TwinTask().material].force_limit_n
