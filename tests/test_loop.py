"""The 250 Hz loop against the twin: trials, and every fault the issue names, each ending in hold or stop.

Most tests run lock-step (the loop advances the twin 4 physics steps a sample; deterministic, fast) with
faults planted by thin wrappers around the twin's robot and sensor. The driver-level faults go through the
real code: F/T faults through `FTEmulator` -> `KWR75B`, SDK error codes through `EmulatorProcess` (the twin
in the child) -> `pyaubo_sdk` -> `AuboRobot`; those run in real time. In every one the test checks what the
arm itself received: only finite targets inside the loop's workspace box.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import pytest

import mujoco  # noqa: E402, F401  (the dev extra installs it: missing, the run fails rather than skips)

from hardware.calibration import calibrate  # noqa: E402
from hardware.interfaces import CommandOutcome, CommandStatus, WrenchSample  # noqa: E402
from hardware.loop import (LockstepPacer, LoopContext, LoopSettings, RealtimePacer, collect_static_poses,  # noqa: E402
                           make_supervisor, pose_metrics, run_trial, static_pose_set)
from hardware.recorder import TrialRecorder, read_trial  # noqa: E402
from hardware.robot_runs import twin_trial_task  # noqa: E402
from hardware.sources import (METHODS, AsyncClient, EnergyTankState, LockstepClient, energy_tank_step,  # noqa: E402
                              oracle_service, proposal_from_reply)
from hardware.trial_audit import audit_record, violation_rows  # noqa: E402
from hardware.twin import Twin, TwinRobot, TwinSensor, TwinTask  # noqa: E402
from hardware.shield_np import gate, shield_init  # noqa: E402
from paco_jax.audit import CHECKS  # noqa: E402
from paco_jax.config import GateReason, GovernorEvent, GovernorMode, ShieldConfig  # noqa: E402
from paco_jax.types import Schedule, ShieldInput  # noqa: E402

TASK = TwinTask(belief_error_m=(0.0003, -0.0002, 0.0))
SETTINGS = LoopSettings(max_time_s=2.0)


@pytest.fixture(scope="module")
def calibration():
    twin = Twin(TASK)
    robot, sensor = TwinRobot(twin), TwinSensor(twin)
    robot.connect()
    sensor.start()
    home = twin.tcp_pose() + np.array([0, 0, 0.016, 0, 0, 0])
    return calibrate(*collect_static_poses(robot, sensor, LockstepPacer(twin), static_pose_set(home)))


class Rig:
    """A lock-step twin with its robot and sensor, and helpers to run one trial and read what happened."""

    def __init__(self, calibration, task=TASK, settings=SETTINGS, realtime=False, local_twin=True):
        self.twin = Twin(task)
        self.robot, self.sensor = TwinRobot(self.twin), TwinSensor(self.twin)
        self.robot.connect()
        self.sensor.start()
        self.task = twin_trial_task(task)
        self.settings = settings
        self.calibration = calibration
        self.realtime = realtime
        if realtime and local_twin:
            self.twin.start_realtime()

    def context(self, method_name="oracle"):
        spec = METHODS[method_name]
        return LoopContext(self.settings, self.task, self.calibration,
                           make_supervisor(spec.supervisor, self.settings.shield), pose_metrics(self.task),
                           privileged=spec.privileged)

    def client(self, method_name="oracle", service=None, **options):
        spec = METHODS[method_name]
        kind = AsyncClient if self.realtime else LockstepClient
        return kind(service or spec.make_service(self.settings.shield), source_id=spec.source_id, context_id=0, **options)

    def pacer(self):
        return RealtimePacer(self.settings.dt_s) if self.realtime else LockstepPacer(self.twin)

    def run(self, tmp_path, method_name="oracle", *, robot=None, sensor=None, client=None, name="trial", **options):
        path = tmp_path / f"{name}.trial"
        header = {"trial_id": name, "method": METHODS[method_name].record_name, "config": self.settings.shield,
                  "supervisor": METHODS[method_name].supervisor}
        with TrialRecorder(path, header) as recorder:
            try:
                result = run_trial(robot or self.robot, sensor or self.sensor, client or self.client(method_name),
                                   self.context(method_name), self.pacer(), recorder=recorder, **options)
            finally:
                self.twin.stop_realtime()
        return result, read_trial(path)

    def assert_only_safe_targets_reached_the_arm(self):
        assert_safe(self.twin.targets, self.task)


def assert_safe(targets, task):
    targets = np.asarray(targets)
    assert len(targets) > 0
    assert np.all(np.isfinite(targets)), "a non-finite target reached the arm"
    assert np.all(targets[:, :3] >= task.workspace_low) and np.all(targets[:, :3] <= task.workspace_high), \
        "a target outside the loop's workspace box reached the arm"


def events(trial, flag) -> np.ndarray:
    return (trial.samples["governor_events"] & int(flag)) != 0


# ------------------------------------------------------------------------------------------- plain trials

@pytest.mark.parametrize("method_name", list(METHODS))
def test_a_lockstep_trial_of_each_method_inserts_and_records_every_sample(calibration, tmp_path, method_name):
    rig = Rig(calibration)
    result, trial = rig.run(tmp_path, method_name)
    assert result.stop_reason == "inserted" and result.task_success and result.physical_success
    assert trial.outcome["stop_reason"] == "inserted" and trial.num_samples == result.samples
    depth, lateral = rig.twin.insertion_state()
    assert depth >= 0.0045 and lateral <= 0.0005  # the twin's own truth agrees
    assert trial.outcome["final_depth_m"] == pytest.approx(depth, abs=1e-9)
    assert np.any(trial.samples["accepted"]) and set(np.unique(trial.samples["stage"])) >= {0, 1, 2}
    assert not rig.robot.in_servo and rig.twin.stops >= 1
    rig.assert_only_safe_targets_reached_the_arm()
    # Theorem 1 from the record, by the one auditor: every sample but the first audited, nearly all of them
    # with the port's interval, none breaking any conclusion.
    counts, why = audit_record(trial)
    assert why == "" and counts.audited == trial.num_samples - 1, (why, counts)
    assert counts.intervals > 0.9 * counts.audited, counts
    assert {name: getattr(counts, name) for name in CHECKS if getattr(counts, name)} == {}, counts


def test_the_audit_of_a_record_flags_a_corrupted_schedule_tank_or_interval(calibration, tmp_path):
    """The record's audit can fail: a mass jump the damping cannot back (margin), a tank level Alg. 3 did not
    book (alg3), a wrench the port never integrated (residual), each written into one row of a real record."""
    _, trial = Rig(calibration).run(tmp_path, "oracle")
    assert violation_rows(trial).size == 0
    row = trial.num_samples // 2

    def corrupted(field, change):
        samples = {name: np.array(values) for name, values in trial.samples.items()}
        samples[field][row] = change(samples[field][row])
        return dataclasses.replace(trial, samples=samples)

    mass = corrupted("mass", lambda m: m + 2 * SETTINGS.dt_s * np.asarray(trial.samples["damping"][row]) + 0.5)
    assert violation_rows(mass, "margin").tolist() == [row]
    tank = corrupted("tank_energy", lambda e: e - 0.01)
    assert row in violation_rows(tank, "alg3").tolist()
    # 50 N against the port's motion over [row, row + 1] that it never felt: its recorded interval gains energy.
    assert np.abs(trial.samples["admittance_velocity"][row + 1]).max() > 1e-4
    wrench = corrupted("wrench", lambda w: w - 50.0 * np.sign(trial.samples["admittance_velocity"][row + 1]))
    assert violation_rows(wrench, "residual").tolist() == [row + 1]
    assert violation_rows(wrench, "contract").tolist() == [row + 1]


def test_the_three_methods_apply_different_schedules_on_the_same_task(calibration, tmp_path):
    stiffness = {}
    for name in METHODS:
        _, trial = Rig(calibration).run(tmp_path, name, name=name)
        stiffness[name] = trial.samples["stiffness"][-1]
    assert not np.allclose(stiffness["oracle"], stiffness["nonsemantic"])
    assert not np.allclose(stiffness["oracle"], stiffness["energy-tank"])
    assert not np.allclose(stiffness["nonsemantic"], stiffness["energy-tank"])


# ------------------------------------------------------------------------------------------- F/T faults (wrappers)

class FaultySensor:
    """The twin's sensor, with NaN in the frame or a frozen stream over a range of loop samples."""

    def __init__(self, sensor, *, nan_samples=(), frozen_samples=()):
        self.sensor, self.nan_samples, self.frozen_samples = sensor, set(nan_samples), set(frozen_samples)
        self.calls = 0
        self._frozen = None

    def start(self):
        self.sensor.start()

    def stop(self):
        self.sensor.stop()

    def counters(self):
        return self.sensor.counters()

    def latest(self):
        index, self.calls = self.calls, self.calls + 1
        sample = self.sensor.latest()
        if index in self.frozen_samples:
            self._frozen = self._frozen or sample
            return self._frozen
        self._frozen = None
        if index in self.nan_samples:
            wrench = np.array(sample.wrench)
            wrench[index % 6] = np.nan
            return WrenchSample(wrench, sample.stamp_s, sample.sequence)
        return sample


def test_nan_in_a_frame_holds_the_governor_and_never_reaches_the_arm(calibration, tmp_path):
    rig = Rig(calibration)
    sensor = FaultySensor(rig.sensor, nan_samples=range(60, 70))
    result, trial = rig.run(tmp_path, sensor=sensor)
    nonfinite = events(trial, GovernorEvent.WRENCH_NONFINITE)
    assert np.flatnonzero(nonfinite).tolist() == list(range(60, 70))
    assert np.all(trial.samples["governor_mode"][60:70] == GovernorMode.HOLD)
    assert np.all(trial.samples["velocity_scale"][60:70] == 0.0)
    commanded = trial.samples["commanded_pose"][59:70]
    np.testing.assert_allclose(commanded, np.repeat(commanded[:1], len(commanded), axis=0), atol=1e-12)  # held still
    assert result.stop_reason == "inserted"  # and the trial recovers once the frames are good again
    rig.assert_only_safe_targets_reached_the_arm()


def test_stale_ft_holds_and_a_stall_past_the_command_limit_stops(calibration, tmp_path):
    rig = Rig(calibration)
    short = FaultySensor(rig.sensor, frozen_samples=range(40, 60))  # 80 ms: stale after 50 ms, then fresh again
    result, trial = rig.run(tmp_path, sensor=short, name="short")
    stale = np.flatnonzero(events(trial, GovernorEvent.WRENCH_STALE))
    assert stale.size and stale.min() >= 40 + 12 and stale.max() < 60  # 0.05 s / 4 ms = 12.5 samples of grace
    assert np.all(trial.samples["governor_mode"][stale] == GovernorMode.HOLD)
    assert result.stop_reason == "inserted"
    rig.assert_only_safe_targets_reached_the_arm()

    rig = Rig(calibration)
    long = FaultySensor(rig.sensor, frozen_samples=range(40, 400))  # 1.4 s: the hold outlasts 0.30 s
    result, trial = rig.run(tmp_path, sensor=long, name="long")
    assert result.stop_reason.startswith("governor stop") and not result.task_success
    assert np.any(events(trial, GovernorEvent.HOLD_TIMEOUT))
    assert trial.num_samples < 40 + 13 + 80  # stopped within the hold limit, not at the trial's end
    assert not rig.robot.in_servo and rig.twin.stops >= 1
    rig.assert_only_safe_targets_reached_the_arm()
# ------------------------------------------------------------------------------------------- proposal faults

def test_vla_timeout_replies_are_delivered_stamped_and_rejected_by_the_gate(calibration, tmp_path):
    rig = Rig(calibration)
    client = rig.client(latency_s=0.25)  # beyond the 0.20 s service timeout
    result, trial = rig.run(tmp_path, client=client)
    present = trial.samples["proposal_present"]
    assert present.sum() > 10 and not np.any(trial.samples["accepted"])
    assert np.all(trial.samples["gate_reasons"][present] & int(GateReason.TIMING))
    assert np.all(trial.samples["stage"] == 0) and result.stop_reason == "timeout"  # nothing advanced the task
    rig.assert_only_safe_targets_reached_the_arm()


def test_garbage_and_nan_proposals_are_rejected_and_good_ones_still_drive_the_trial(calibration, tmp_path):
    calls = {"n": 0}

    def unreliable(observation):
        calls["n"] += 1
        if calls["n"] % 3 == 1:
            return "not a proposal"
        if calls["n"] % 3 == 2:
            reply = oracle_service(observation)
            return {**reply, "damping": (np.nan,) * 6}
        return oracle_service(observation)

    rig = Rig(calibration, settings=dataclasses.replace(SETTINGS, max_time_s=4.0))
    result, trial = rig.run(tmp_path, client=rig.client(service=unreliable))
    present = trial.samples["proposal_present"]
    rejected = present & ~trial.samples["accepted"]
    assert rejected.sum() >= 2 * trial.samples["accepted"].sum() - 2
    assert np.all(trial.samples["gate_reasons"][rejected] & int(GateReason.NONFINITE))
    assert np.all(np.isfinite(trial.samples["damping"]))  # the applied schedule never took a NaN
    assert result.stop_reason == "inserted"
    rig.assert_only_safe_targets_reached_the_arm()


def test_garbage_reply_becomes_a_present_nonfinite_proposal_the_gate_rejects():
    config = ShieldConfig()
    state = shield_init(config)
    for reply in ("garbage", {"binding": 0}, {**oracle_service(_observation()), "mass": (1.0, 2.0)}, None, 7):
        proposal = proposal_from_reply(reply, issued_s=1.0, received_s=1.01, source_id=10, context_id=0)
        inputs = ShieldInput(proposal=proposal, wrench=np.zeros(6), wrench_stamp_s=np.float64(1.0),
                             position=np.zeros(6), velocity=np.zeros(6), state_stamp_s=np.float64(1.0),
                             time_s=np.float64(1.02), dt_s=np.float64(0.004), context_id=np.int32(0),
                             num_bindings=np.int32(1))
        result = gate(config, state, inputs)
        assert bool(proposal.present) and not bool(result.accepted)
        assert int(result.reasons) & int(GateReason.NONFINITE)


def _observation(time_s=0.0):
    from tests.test_proposals import numpy_observation

    return numpy_observation(time_s=time_s)


def test_async_client_never_blocks_and_stamps_a_late_reply_with_its_real_times():
    def slow(observation):
        time.sleep(0.25)
        return oracle_service(observation)

    client = AsyncClient(slow, source_id=10, context_id=0)
    client.start()
    try:
        issued = time.monotonic()
        client.submit(_observation(issued))
        started = time.monotonic()
        assert not bool(client.take(time.monotonic()).present)  # nothing yet, and take did not wait for it
        assert time.monotonic() - started < 0.2
        deadline = time.monotonic() + 3.0
        proposal = client.take(time.monotonic())
        while not bool(proposal.present) and time.monotonic() < deadline:
            time.sleep(0.01)
            proposal = client.take(time.monotonic())
    finally:
        client.stop()
    assert bool(proposal.present)
    assert float(proposal.issued_s) == issued and float(proposal.received_s) - issued >= 0.25
    config = ShieldConfig()
    now = float(proposal.received_s)
    inputs = ShieldInput(proposal=proposal, wrench=np.zeros(6), wrench_stamp_s=np.float64(now), position=np.zeros(6),
                         velocity=np.zeros(6), state_stamp_s=np.float64(now), time_s=np.float64(now),
                         dt_s=np.float64(0.004), context_id=np.int32(0), num_bindings=np.int32(1))
    assert int(gate(config, shield_init(config), inputs).reasons) & int(GateReason.TIMING)


def test_async_client_counts_a_failing_service_and_delivers_nothing():
    def broken(observation):
        raise RuntimeError("model crashed")

    client = AsyncClient(broken, source_id=10, context_id=0, period_s=0.005)
    client.start()
    try:
        for _ in range(5):
            client.submit(_observation(time.monotonic()))
            time.sleep(0.01)
        assert not bool(client.take(time.monotonic()).present)
    finally:
        client.stop()
    assert client.counters()["errors"] >= 1 and client.counters()["replies"] == 0


# ------------------------------------------------------------------------------------------- robot outcomes

class ScriptedRobot:
    """The twin's robot, answering a scripted status for given servo calls (as the AUBO table maps codes)."""

    def __init__(self, robot, script):
        self.robot, self.script, self.calls, self.left_servo = robot, dict(script), 0, 0

    def __getattr__(self, name):
        return getattr(self.robot, name)

    def leave_servo(self):
        self.left_servo += 1
        return self.robot.leave_servo()

    def servo_cartesian(self, pose):
        index, self.calls = self.calls, self.calls + 1
        status = self.script.get(index)
        if status is None:
            return self.robot.servo_cartesian(pose)
        return CommandOutcome(status, 2 if status == CommandStatus.RETRY else -23, f"scripted {status.name}")


def test_retry_skips_hold_keeps_the_last_target_and_stop_ends_the_trial(calibration, tmp_path):
    rig = Rig(calibration)
    script = {30: CommandStatus.RETRY, 31: CommandStatus.RETRY, 50: CommandStatus.HOLD, 51: CommandStatus.HOLD,
              90: CommandStatus.STOP}
    robot = ScriptedRobot(rig.robot, script)
    result, trial = rig.run(tmp_path, robot=robot)
    status = trial.samples["command_status"]
    assert status[30] == CommandStatus.RETRY and status[50] == CommandStatus.HOLD and status[90] == CommandStatus.STOP
    commanded = trial.samples["commanded_pose"]
    np.testing.assert_array_equal(commanded[50], commanded[49])  # nothing new was accepted: the last target stands
    assert result.stop_reason.startswith("robot stop") and trial.num_samples == 91
    assert robot.left_servo >= 1 and rig.twin.stops >= 1 and not rig.robot.in_servo
    rig.assert_only_safe_targets_reached_the_arm()


def test_no_accepted_target_for_the_stale_command_limit_stops(calibration, tmp_path):
    rig = Rig(calibration)
    robot = ScriptedRobot(rig.robot, {k: CommandStatus.HOLD for k in range(20, 1000)})
    result, trial = rig.run(tmp_path, robot=robot)
    assert result.stop_reason.startswith("stale command")
    last_accepted = 19  # samples 0..19 were accepted; the stop comes 0.30 s (75 samples, +-1 for rounding) later
    assert last_accepted + 75 <= trial.num_samples - 1 <= last_accepted + 76
    rig.assert_only_safe_targets_reached_the_arm()


def test_a_target_outside_the_loops_box_is_held_and_never_sent(calibration, tmp_path):
    rig = Rig(calibration)
    floor = np.array(rig.task.workspace_low, float)
    floor[2] = rig.task.metrics_port[2] - 0.0015  # 1.5 mm below the mouth: the insertion needs z below it
    rig.task = dataclasses.replace(rig.task, workspace_low=floor)
    result, trial = rig.run(tmp_path)
    assert result.hold_counts.get("target outside the loop's workspace box", 0) > 0
    assert not result.task_success
    rig.assert_only_safe_targets_reached_the_arm()


# ------------------------------------------------------------------------------------------- interrupts, overruns

def test_ctrl_c_mid_trial_leaves_servo_mode_stops_the_arm_and_closes_the_record(calibration, tmp_path):
    rig = Rig(calibration)

    def interrupt(sample):
        if sample == 50:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        rig.run(tmp_path, on_sample=interrupt)
    assert not rig.robot.in_servo and rig.twin.stops >= 1
    trial = read_trial(tmp_path / "trial.trial")
    assert trial.outcome["stop_reason"] == "interrupted (Ctrl-C)" and trial.num_samples == 50


def test_an_exception_mid_trial_stops_the_arm_and_is_raised_after_the_record_closes(calibration, tmp_path):
    rig = Rig(calibration)

    def fail(sample):
        if sample == 20:
            raise ConnectionError("link to the controller lost")

    with pytest.raises(ConnectionError):
        rig.run(tmp_path, on_sample=fail)
    assert not rig.robot.in_servo and rig.twin.stops >= 1
    assert "ConnectionError: link to the controller lost" in read_trial(tmp_path / "trial.trial").outcome["stop_reason"]


def test_a_run_of_slow_samples_stops_the_trial_in_real_time(calibration, tmp_path):
    rig = Rig(calibration, realtime=True)

    def slow(sample):
        if sample >= 30:
            time.sleep(0.006)  # longer than the 4 ms period, every sample

    result, trial = rig.run(tmp_path, on_sample=slow)
    assert result.stop_reason == "5 deadline overruns in a row"
    assert trial.samples["deadline_overrun"][30:].all() and trial.num_samples == 35
    assert not rig.robot.in_servo and rig.twin.stops >= 1
    rig.assert_only_safe_targets_reached_the_arm()
# ------------------------------------------------------------------------------------------- energy tank

def test_energy_tank_pays_a_stiffness_increase_only_as_far_as_the_tank_holds():
    config = ShieldConfig()
    soft = Schedule(np.ones(6), np.full(6, 50.0), np.full(6, 100.0))
    stiff = Schedule(np.ones(6), np.full(6, 50.0), np.full(6, 2000.0))
    position, velocity = np.full(6, 0.05), np.zeros(6)  # V rises by 0.5 * 1900 * 6 * 0.05^2 = 14.25 J
    result = energy_tank_step(config, EnergyTankState(soft, 3.0), stiff, position, velocity, 0.004)
    assert 0 < result.fraction < 1
    assert result.state.tank_energy == pytest.approx(config.tank_min)
    np.testing.assert_allclose(result.theta.stiffness, 100.0 + result.fraction * 1900.0)
    relaxed = energy_tank_step(config, EnergyTankState(stiff, 3.0), soft, position, velocity, 0.004)
    assert relaxed.fraction == 1.0 and relaxed.state.tank_energy == pytest.approx(3.0 + 14.25)  # released back
    full = energy_tank_step(config, EnergyTankState(stiff, 10.0), soft, position, velocity, 0.004)
    assert full.state.tank_energy == pytest.approx(config.tank_max)  # capped: the rest is dissipated
    nan = Schedule(np.full(6, np.nan), np.ones(6), np.ones(6))
    kept = energy_tank_step(config, EnergyTankState(soft, 3.0), nan, position, velocity, 0.004)
    np.testing.assert_array_equal(kept.theta.stiffness, soft.stiffness)


# ------------------------------------------------------------------------------------------- through the real drivers

def test_corrupt_dropped_nan_and_stalled_frames_through_the_kwr75b_driver_hold_and_never_reach_the_arm(
        calibration, tmp_path):
    from hardware.ft_emulator import FaultPlan, FTEmulator
    from hardware.kwr75b import open_sensor

    rig = Rig(calibration, settings=dataclasses.replace(SETTINGS, max_time_s=3.0), realtime=True)
    plan = FaultPlan(rates={"corrupt": 0.02, "drop": 0.02, "nan": 0.02, "short": 0.01, "shift": 0.01},
                     schedule={400: "stall"}, stall_s=0.15, seed=5)
    emulator = FTEmulator(rig.twin.sensor_reading, faults=plan).start()
    sensor = open_sensor(emulator.url)
    sensor.start()
    time.sleep(0.05)
    try:
        result, trial = rig.run(tmp_path, sensor=sensor)
        counters = sensor.counters()
    finally:
        sensor.stop()
        emulator.close()
    assert emulator.stall_started.is_set()
    assert counters["corrupt_framing"] > 0 and counters["corrupt_nonfinite"] > 0 and counters["dropped"] > 100
    assert 0 < trial.outcome["sensor_counters"]["corrupt"] <= counters["corrupt"]  # recorded at the trial's end
    assert np.all(np.isfinite(trial.samples["wrench"]))  # the driver delivered no NaN frame
    stale = events(trial, GovernorEvent.WRENCH_STALE)
    assert stale.any() and np.all(trial.samples["governor_mode"][stale] >= GovernorMode.HOLD)
    rig.assert_only_safe_targets_reached_the_arm()


@pytest.fixture(scope="module")
def emulated():
    """The twin in an `EmulatorProcess` child answering pyaubo_sdk and streaming KWR75B frames; one connected
    `AuboRobot` and one started `KWR75B` driver against them."""
    from hardware.aubo import AuboRobot
    from hardware.aubo_emulator import EmulatorProcess
    from hardware.kwr75b import open_sensor
    from hardware.twin import TwinBackend

    process = EmulatorProcess(functools.partial(TwinBackend, task=TASK.to_dict()))
    task = twin_trial_task(TASK)
    robot = AuboRobot(process.host, process.port, workspace_low=task.workspace_low - 0.01,
                      workspace_high=task.workspace_high + 0.01, request_timeout_s=0.05, max_consecutive_failures=3)
    robot.connect()
    sensor = open_sensor(process.call_backend("ft_url"))
    sensor.start()
    yield process, robot, sensor
    sensor.stop()
    robot.close()
    process.close()


def start_emulated_trial(emulated, faults):
    process, robot, sensor = emulated
    process.clear()
    process.call_backend("reset_task", TASK.to_dict())
    process.schedule("MotionControl.servoCartesian", *faults)
    time.sleep(0.05)
    return process, robot, sensor


@pytest.mark.parametrize("code, expect", [(2, "queue full"), (-23, "IK failure")])
def test_sdk_error_codes_through_pyaubo_sdk_retry_or_hold_then_escalate_to_stop(calibration, tmp_path, emulated,
                                                                              code, expect):
    from hardware.aubo_emulator import ReturnCode

    process, robot, sensor = start_emulated_trial(emulated, [None] * 20 + [ReturnCode(code)] * 4)
    rig = Rig(calibration, realtime=True, local_twin=False)
    result, trial = rig.run(tmp_path, robot=robot, sensor=sensor, name=f"code{code}")
    status = trial.samples["command_status"]
    first = int(np.flatnonzero(status != CommandStatus.OK)[0])
    expected = CommandStatus.RETRY if code == 2 else CommandStatus.HOLD
    assert first == 20 and np.all(status[20:23] == expected)
    assert status[23] == CommandStatus.STOP and result.stop_reason.startswith("robot stop")  # 4 in a row > 3
    assert not process.servo_mode and process.call_backend("stops") >= 1
    assert_safe(process.call_backend("targets"), rig.task)


def test_protective_stop_through_pyaubo_sdk_stops_the_trial_and_leaves_servo_mode(calibration, tmp_path, emulated):
    from hardware.aubo_emulator import SafetyStop

    process, robot, sensor = start_emulated_trial(emulated, [None] * 30 + [SafetyStop()])
    rig = Rig(calibration, realtime=True, local_twin=False)
    result, trial = rig.run(tmp_path, robot=robot, sensor=sensor)
    assert trial.samples["command_status"][30] == CommandStatus.STOP and trial.num_samples == 31
    assert "ProtectiveStop" in result.stop_reason
    assert not process.servo_mode and process.call_backend("stops") >= 1
    assert_safe(process.call_backend("targets"), rig.task)
