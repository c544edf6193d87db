"""The AUBO driver through the vendor's own client: `pyaubo_sdk.RpcClient` against the loopback emulator.

Pure tests (conversions, tables, validation, url parsing, the kinematic stand-in) need no socket. The rest
run the real SDK over real localhost sockets against `EmulatorProcess`; one emulator and one connected
driver are shared by the module (connect + login is a few ms, spawning the emulator ~0.1 s), and each test
starts from a clean controller (`clear`, backend reset, `enter_servo`).
"""

from __future__ import annotations

import functools
import math
import socket
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pyaubo_sdk  # noqa: E402  (the dev extra installs it: a missing SDK fails the run, never skips)

from hardware import aubo  # noqa: E402
from hardware.aubo import (RETURN_CODES, SAFETY_MODE_NAMES, AuboRobot, code_outcome, matrix_to_rotvec,  # noqa: E402
                           matrix_to_rpy, open_robot, pose_from_aubo, pose_to_aubo, rotvec_to_matrix,
                           rpy_to_matrix)
from hardware.aubo_emulator import (DelayedReply, DropConnection, EmulatorProcess, KinematicBackend,  # noqa: E402
                                    ReturnCode, SafetyStop)
from hardware.interfaces import CommandStatus, Robot  # noqa: E402

OK, RETRY, HOLD, STOP = CommandStatus.OK, CommandStatus.RETRY, CommandStatus.HOLD, CommandStatus.STOP
HOME = np.array([0.40, 0.05, 0.30, 3.10, 0.10, 0.0])  # tool pointing down: the near-pi rotations real arms use
BOX_LOW, BOX_HIGH = np.array([0.2, -0.3, 0.1]), np.array([0.6, 0.3, 0.5])  # the driver's workspace box
BACKEND_LOW, BACKEND_HIGH = np.array([-0.9, -0.9, -0.2]), np.array([0.9, 0.9, 1.2])  # the arm's own limits
SERVO = "MotionControl.servoCartesian"
REQUEST_TIMEOUT_S = 0.2  # generous: a loaded 2-core machine must not turn a normal reply into a timeout
MAX_FAILURES = 3


def backend_factory():
    return functools.partial(KinematicBackend, HOME, workspace_low=BACKEND_LOW, workspace_high=BACKEND_HIGH,
                             max_step_m=0.01, max_step_rad=0.05)


def make_robot(emulator, **overrides) -> AuboRobot:
    settings_ = dict(workspace_low=BOX_LOW, workspace_high=BOX_HIGH, request_timeout_s=REQUEST_TIMEOUT_S,
                     max_consecutive_failures=MAX_FAILURES)
    settings_.update(overrides)
    return AuboRobot(emulator.host, emulator.port, **settings_)


def same_rotation(rotvec_a, rotvec_b, atol=1e-9) -> bool:
    return np.allclose(rotvec_to_matrix(rotvec_a), rotvec_to_matrix(rotvec_b), atol=atol)


def quaternion_to_matrix(w, x, y, z) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ---- conversions (no socket) ----------------------------------------------------------------------------


def test_rpy_convention_matches_vendor_documented_quaternion_example():
    # ARCS SDK docs, Math.rpyToQuaternion: [0.611, 0.785, 0.960] -> [w, x, y, z] below.
    expected = quaternion_to_matrix(0.834721517970497, 0.07804256900772265, 0.4518931575790371,
                                    0.3048637712043723)
    np.testing.assert_allclose(rpy_to_matrix([0.611, 0.785, 0.960]), expected, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_single_axis_rotation_vector_is_the_same_single_euler_angle(axis):
    rotvec = np.zeros(3)
    rotvec[axis] = 0.7
    np.testing.assert_allclose(matrix_to_rpy(rotvec_to_matrix(rotvec)), rotvec, atol=1e-12)


rotation_vectors = st.tuples(*[st.floats(-1.0, 1.0)] * 3, st.floats(0.0, math.pi)).map(
    lambda v: np.array(v[:3]) / max(np.linalg.norm(v[:3]), 1e-3) * v[3])


@given(position=st.tuples(*[st.floats(-1.0, 1.0)] * 3), rotvec=rotation_vectors)
@settings(max_examples=300, deadline=None)
def test_pose_conversion_round_trip_keeps_position_and_rotation(position, rotvec):
    pose = np.concatenate([position, rotvec])
    back = pose_from_aubo(pose_to_aubo(pose))
    np.testing.assert_allclose(back[:3], pose[:3], atol=0)
    assert same_rotation(back[3:], rotvec, atol=1e-9)
    assert np.linalg.norm(back[3:]) <= math.pi + 1e-12


def test_rotation_vector_of_a_half_turn_keeps_its_axis():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    rotvec = matrix_to_rotvec(rotvec_to_matrix(math.pi * axis))
    assert same_rotation(rotvec, math.pi * axis, atol=1e-12)
    np.testing.assert_allclose(abs(rotvec @ axis), math.pi, atol=1e-9)


def test_gimbal_lock_euler_angles_still_reproduce_the_rotation():
    matrix = rpy_to_matrix([0.3, math.pi / 2, -0.4])
    np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(matrix)), matrix, atol=1e-9)


# ---- tables and validation (no socket) ------------------------------------------------------------------


def test_return_code_table_uses_the_sdk_names_and_values():
    members = pyaubo_sdk.AuboErrorCodes.__members__
    for code, meaning in RETURN_CODES.items():
        name = meaning.name.lstrip("-")
        assert name in members, meaning.name
        assert int(members[name]) == abs(code)
        assert meaning.name.startswith("-") == (code < 0)


def test_safety_mode_table_is_the_sdk_enum():
    assert SAFETY_MODE_NAMES == {int(v): k for k, v in pyaubo_sdk.SafetyModeType.__members__.items()}


@pytest.mark.parametrize("code, status", [
    (0, OK), (2, RETRY), (3, RETRY), (-4, RETRY), (-5, HOLD), (-13, HOLD), (-23, HOLD), (-24, HOLD),
    (-25, HOLD), (-26, HOLD), (-27, HOLD), (-28, HOLD), (1, STOP), (-1, STOP), (4242, STOP), (-99999, STOP),
])
def test_every_servo_return_code_maps_to_retry_hold_or_stop(code, status):
    assert code_outcome(code).status == status


@pytest.mark.parametrize("settings_, field", [
    (dict(workspace_low=[0, 0], workspace_high=[1, 1, 1]), "workspace_low"),
    (dict(workspace_low=[0, 0, 0], workspace_high=[1, math.nan, 1]), "workspace_high"),
    (dict(workspace_low=[0, 0.5, 0], workspace_high=[1, 0.5, 1]), r"workspace_low\[1\] \(y"),
    (dict(workspace_low=[0, 0, 0], workspace_high=[1, 1, 1], request_timeout_s=0.0005), "request_timeout_s"),
    (dict(workspace_low=[0, 0, 0], workspace_high=[1, 1, 1], gain=50.0), r"gain must lie in \[100.0, 200.0\]"),
    (dict(workspace_low=[0, 0, 0], workspace_high=[1, 1, 1], max_consecutive_failures=0),
     "max_consecutive_failures"),
])
def test_constructor_rejects_bad_settings_naming_the_field(settings_, field):
    with pytest.raises(ValueError, match=field):
        AuboRobot("10.0.0.2", **settings_)


def test_constructor_rejects_a_port_out_of_range():
    with pytest.raises(ValueError, match=r"port must be an integer in \[1, 65535\]"):
        AuboRobot("10.0.0.2", 70000, workspace_low=BOX_LOW, workspace_high=BOX_HIGH)


def test_open_robot_parses_host_and_default_port():
    robot = open_robot("aubo://192.168.1.10", workspace_low=BOX_LOW, workspace_high=BOX_HIGH)
    assert (robot.config.host, robot.config.port) == ("192.168.1.10", 30004)
    robot = open_robot("aubo://arm.local:30005", workspace_low=BOX_LOW, workspace_high=BOX_HIGH)
    assert (robot.config.host, robot.config.port) == ("arm.local", 30005)


@pytest.mark.parametrize("url, message", [
    ("twin", "scheme must be 'aubo'"), ("tcp://10.0.0.2", "scheme must be 'aubo'"),
    ("aubo://", "host is missing"), ("aubo://10.0.0.2:99999", "port must be"), ("aubo://10.0.0.2:x", "port must be"),
    ("aubo://me:secret@10.0.0.2", "no user or password"), ("aubo://10.0.0.2/arm", "no path or query"),
])
def test_open_robot_rejects_other_urls_clearly(url, message):
    with pytest.raises(ValueError, match=message):
        open_robot(url, workspace_low=BOX_LOW, workspace_high=BOX_HIGH)


def test_missing_sdk_tells_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyaubo_sdk", None)
    robot = AuboRobot("127.0.0.1", workspace_low=BOX_LOW, workspace_high=BOX_HIGH)
    with pytest.raises(ImportError, match=r"pip install 'paco-jax\[hardware\]'"):
        robot.connect()


def test_kinematic_backend_moves_at_most_one_step_toward_the_target():
    backend = backend_factory()()
    far = HOME + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    backend.servo_cartesian(far)
    np.testing.assert_allclose(backend.tcp_pose()[:3], HOME[:3] + [0.01, 0.0, 0.0], atol=1e-12)
    backend.servo_cartesian(np.array([0.40, 0.05, 0.30, 3.10, 0.10, 0.5]))  # 0.5 rad about z away
    step = matrix_to_rotvec(rotvec_to_matrix(backend.tcp_pose()[3:]) @ rotvec_to_matrix(HOME[3:]).T)
    np.testing.assert_allclose(np.linalg.norm(step), 0.05, atol=1e-9)


def test_kinematic_backend_protective_stops_on_a_target_outside_its_box():
    backend = backend_factory()()
    backend.servo_cartesian(np.array([2.0, 0.0, 0.3, 3.1, 0.1, 0.0]))
    assert backend.safety_mode() == aubo.SAFETY_PROTECTIVE_STOP
    np.testing.assert_allclose(backend.tcp_pose(), HOME, atol=1e-12)


# ---- through pyaubo_sdk against the emulator ------------------------------------------------------------


@pytest.fixture(scope="module")
def emulator():
    with EmulatorProcess(backend_factory()) as process:
        yield process


@pytest.fixture(scope="module")
def connected(emulator):
    robot = make_robot(emulator)
    robot.connect()
    yield robot
    robot.close()


@pytest.fixture
def robot(emulator, connected):
    emulator.clear()
    emulator.call_backend("reset", HOME)
    outcome = connected.enter_servo()
    assert outcome.status == OK, outcome
    return connected


def servo_requests(emulator) -> int:
    return len(emulator.requests(SERVO))


def test_driver_implements_the_robot_protocol(robot):
    assert isinstance(robot, Robot)


def test_login_and_enter_servo_reach_the_controller(emulator, robot):
    assert emulator.logins and emulator.logins[-1] == "aubo"
    assert emulator.servo_mode
    assert emulator.requests("MotionControl.setServoMode")[-1][1] == {"enable": True}


def test_tcp_pose_reads_back_the_backend_pose_in_our_convention(emulator, robot):
    sample = robot.tcp_pose()
    np.testing.assert_allclose(sample.pose[:3], HOME[:3], atol=1e-12)
    assert same_rotation(sample.pose[3:], HOME[3:])
    assert np.all(np.isfinite(sample.stamp_s))


def test_servo_targets_move_the_backend_and_read_back_unchanged(emulator, robot):
    targets = [HOME + np.array([0.005 * k, -0.004 * k, 0.003 * k, 0.01 * k, -0.02 * k, 0.03 * k]) for k in (1, 2, 3)]
    for target in targets:
        assert robot.servo_cartesian(target).status == OK
    received = emulator.call_backend("targets")
    assert len(received) == 3
    for sent, got in zip(targets, received):
        np.testing.assert_allclose(got[:3], sent[:3], atol=1e-12)
        assert same_rotation(got[3:], sent[3:])
    read = robot.tcp_pose().pose
    np.testing.assert_allclose(read[:3], targets[-1][:3], atol=1e-12)
    assert same_rotation(read[3:], targets[-1][3:])
    params = emulator.requests(SERVO)[-1][1]
    assert params["t"] == robot.config.servo_time_s and params["gain"] == robot.config.gain


@pytest.mark.parametrize("target, reason", [
    (np.array([0.4, 0.0, np.nan, 3.1, 0.1, 0.0]), "not 6 finite"),
    (np.array([0.4, 0.0, 0.3, np.inf, 0.1, 0.0]), "not 6 finite"),
    (np.array([0.4, 0.0, 0.3, 3.1, 0.1]), "not 6 finite"),
    (np.array([0.7, 0.0, 0.3, 3.1, 0.1, 0.0]), "x = 0.7000 m above workspace_high"),
    (np.array([0.4, 0.0, 0.05, 3.1, 0.1, 0.0]), "z = 0.0500 m below workspace_low"),
])
def test_non_finite_or_out_of_box_target_holds_and_is_never_sent(emulator, robot, target, reason):
    outcome = robot.servo_cartesian(target)
    assert outcome.status == HOLD and reason in outcome.message
    assert servo_requests(emulator) == 0 and emulator.call_backend("targets") == []


@pytest.mark.parametrize("code, status", [
    (2, RETRY), (3, RETRY), (-4, RETRY), (-5, HOLD), (-13, HOLD), (-23, HOLD), (-24, HOLD), (-25, HOLD),
    (-26, HOLD), (-27, HOLD), (-28, HOLD), (1, STOP), (-1, STOP), (4242, STOP),
])
def test_sdk_error_code_gives_its_status_with_one_request_and_no_motion(emulator, robot, code, status):
    emulator.schedule(SERVO, ReturnCode(code))
    outcome = robot.servo_cartesian(HOME)
    assert (outcome.status, outcome.code) == (status, code)
    assert servo_requests(emulator) == 1  # never retried inside the call
    assert emulator.call_backend("targets") == []


def test_queue_full_then_next_sample_goes_through(emulator, robot):
    emulator.schedule(SERVO, ReturnCode(2))
    assert robot.servo_cartesian(HOME).status == RETRY
    assert robot.servo_cartesian(HOME).status == OK
    assert len(emulator.call_backend("targets")) == 1


def test_ik_failure_holds_and_the_arm_keeps_its_pose(emulator, robot):
    emulator.schedule(SERVO, ReturnCode(-27))
    target = HOME + np.array([0.005, 0, 0, 0, 0, 0])
    outcome = robot.servo_cartesian(target)
    assert outcome.status == HOLD and "AUBO_IK_NO_SOLU" in outcome.message
    np.testing.assert_allclose(robot.tcp_pose().pose[:3], HOME[:3], atol=1e-12)


def test_controller_out_of_servo_mode_gives_hold(emulator, robot):
    emulator.clear()  # the controller dropped servo mode behind the driver's back
    outcome = robot.servo_cartesian(HOME)
    assert outcome.status == HOLD and "AUBO_REQUEST_IGNORE" in outcome.message
    assert emulator.call_backend("targets") == []


def test_protective_stop_gives_stop_naming_the_safety_mode_and_latches(emulator, robot):
    emulator.schedule(SERVO, SafetyStop())
    outcome = robot.servo_cartesian(HOME)
    assert outcome.status == STOP and outcome.code == 1 and "ProtectiveStop" in outcome.message
    assert emulator.call_backend("targets") == []
    assert robot.servo_cartesian(HOME).status == STOP
    assert servo_requests(emulator) == 1  # latched: nothing more is sent


def test_enter_servo_refuses_while_the_arm_reports_a_protective_stop(emulator, robot):
    emulator.call_backend("set_safety_mode", aubo.SAFETY_PROTECTIVE_STOP)
    outcome = robot.enter_servo()
    assert outcome.status == STOP and "ProtectiveStop" in outcome.message
    assert robot.servo_cartesian(HOME).status == STOP and servo_requests(emulator) == 0


@pytest.mark.parametrize("mode", sorted(SAFETY_MODE_NAMES))
def test_every_safety_mode_crosses_the_wire_and_only_servo_modes_allow_servo(emulator, robot, mode):
    emulator.call_backend("set_safety_mode", mode)
    expected = OK if mode in aubo.SAFETY_MODES_THAT_SERVO else STOP
    outcome = robot.enter_servo()
    assert outcome.status == expected
    if expected == STOP:
        assert SAFETY_MODE_NAMES[mode] in outcome.message


@pytest.mark.parametrize("failure", ["code", "refusal"])
def test_a_run_of_failures_escalates_to_stop(emulator, robot, failure):
    bad = np.full(6, np.nan) if failure == "refusal" else HOME
    if failure == "code":
        emulator.schedule(SERVO, *[ReturnCode(2)] * (MAX_FAILURES + 1))
    statuses = [robot.servo_cartesian(bad).status for _ in range(MAX_FAILURES + 1)]
    assert statuses[:MAX_FAILURES] == [RETRY if failure == "code" else HOLD] * MAX_FAILURES
    assert statuses[MAX_FAILURES] == STOP
    sent = servo_requests(emulator)
    assert robot.servo_cartesian(HOME).status == STOP and servo_requests(emulator) == sent
    assert robot.enter_servo().status == OK and robot.servo_cartesian(HOME).status == OK


def test_one_accepted_target_resets_the_failure_count(emulator, robot):
    emulator.schedule(SERVO, *[ReturnCode(-23)] * MAX_FAILURES, None, *[ReturnCode(-23)] * MAX_FAILURES)
    statuses = [robot.servo_cartesian(HOME).status for _ in range(2 * MAX_FAILURES + 1)]
    assert STOP not in statuses and statuses[MAX_FAILURES] == OK


def test_reply_later_than_the_timeout_gives_retry_and_the_late_reply_is_ignored(emulator, robot):
    # Timeline (s): servo sent at 0 and times out at T; tcp_pose sent at ~T, answered at ~T + 0.75 T; the
    # late servo reply lands at 1.5 T, while the client waits for tcp_pose, so it arrives alone and must be
    # dropped by id. (A late reply that lands while the client is idle coalesces with the next reply, which
    # the SDK then loses: see hardware.aubo_emulator; not what this test is about.)
    timeout_s = 0.4
    slow = make_robot(emulator, request_timeout_s=timeout_s)
    slow.connect()
    try:
        assert slow.enter_servo().status == OK
        emulator.schedule(SERVO, DelayedReply(1.5 * timeout_s))
        emulator.schedule("RobotState.getTcpPose", DelayedReply(0.75 * timeout_s))
        outcome = slow.servo_cartesian(HOME)
        assert outcome.status == RETRY and "request timeout" in outcome.message
        sample = slow.tcp_pose()
        assert sample is not None
        np.testing.assert_allclose(sample.pose[:3], HOME[:3], atol=1e-12)
        assert slow.servo_cartesian(HOME).status == OK
    finally:
        slow.close()


def test_malformed_pose_reply_gives_no_pose(emulator, robot):
    emulator.schedule("RobotState.getTcpPose", ReturnCode(0))  # a number where the SDK wants an array
    assert robot.tcp_pose() is None


def test_stop_reaches_the_backend_and_leaves_servo_mode(emulator, robot):
    stops = emulator.call_backend("stops")
    outcome = robot.stop()
    assert outcome.status == OK
    assert emulator.call_backend("stops") == stops + 1
    assert not emulator.servo_mode
    assert emulator.requests("MotionControl.stopMove")[-1][1] == {"quick": True, "all_tasks": True}
    assert robot.servo_cartesian(HOME).status == STOP and servo_requests(emulator) == 0


targets_and_faults = st.lists(st.tuples(
    st.one_of(
        st.tuples(st.floats(0.25, 0.55), st.floats(-0.25, 0.25), st.floats(0.15, 0.45)).map(
            lambda p: np.array([*p, 3.1, 0.1, 0.0])),  # inside the box
        st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)).map(
            lambda p: np.array([*p, 3.1, 0.1, 0.0])),  # mostly outside
        st.sampled_from([np.nan, np.inf, -np.inf]).map(lambda bad: np.array([0.4, 0.0, bad, 3.1, 0.1, 0.0])),
    ),
    st.sampled_from([None, None, None, ReturnCode(2), ReturnCode(-27), ReturnCode(-13), ReturnCode(1)]),
), min_size=1, max_size=12)


@given(sequence=targets_and_faults)
@settings(max_examples=25, deadline=None)
def test_backend_only_ever_receives_accepted_finite_in_box_targets(emulator, connected, sequence):
    emulator.clear()
    emulator.call_backend("reset", HOME)
    assert connected.enter_servo().status == OK
    accepted = []
    for target, fault in sequence:
        if fault is not None:
            emulator.schedule(SERVO, fault)
        outcome = connected.servo_cartesian(target)
        if outcome.status == OK:
            accepted.append(target)
        if outcome.status == STOP:
            break
    received = emulator.call_backend("targets")
    assert len(received) == len(accepted)
    for got, sent in zip(received, accepted):
        assert np.all(np.isfinite(got)) and np.all(got[:3] >= BOX_LOW) and np.all(got[:3] <= BOX_HIGH)
        np.testing.assert_allclose(got[:3], sent[:3], atol=1e-12)


def test_connect_to_a_closed_port_raises_connection_refused():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    robot = AuboRobot("127.0.0.1", port, workspace_low=BOX_LOW, workspace_high=BOX_HIGH)
    with pytest.raises(ConnectionError, match="AUBO_CONN_REFUSED"):
        robot.connect()


def test_bad_handshake_reply_raises_connection_error(emulator):
    emulator.schedule("getRobotNames", ReturnCode(0))  # a number where the SDK wants a list of names
    with pytest.raises(ConnectionError, match="handshake"):
        make_robot(emulator).connect()


def test_unknown_robot_name_raises_connection_error_listing_the_robots(emulator):
    with pytest.raises(ConnectionError, match=r"'rob7' not found; controller has \['rob1'\]"):
        make_robot(emulator, robot_name="rob7").connect()


def test_leave_servo_turns_servo_mode_off_and_stops_sending(emulator, robot):
    assert robot.leave_servo().status == OK
    assert not emulator.servo_mode
    assert robot.servo_cartesian(HOME).status == STOP and servo_requests(emulator) == 0


def test_dropped_connection_gives_stop_and_every_later_call_fails_safe():
    with EmulatorProcess(backend_factory()) as emulator:
        robot = make_robot(emulator)
        robot.connect()
        assert robot.enter_servo().status == OK
        emulator.schedule(SERVO, DropConnection())
        outcome = robot.servo_cartesian(HOME)
        assert outcome.status == STOP and "connection lost" in outcome.message
        assert robot.tcp_pose() is None
        assert robot.servo_cartesian(HOME).status == STOP
        assert robot.stop().status == STOP
        assert emulator.call_backend("targets") == []
        robot.close()
