"""The 250 Hz robot loop: F/T and pose in, the numpy shield, the admittance port, one servo target out.

Owns the loop's settings (`LoopSettings`), the task as the loop sees it (`TrialTask`), its explicit state
(`LoopState`, `Motion`, `Progress`), the two supervisors that turn a proposal into the applied schedule
(`ShieldSupervisor`: `hardware.shield_np.shield_step`; `EnergyTankSupervisor`: the baseline of
`hardware.sources`), the pacers (`RealtimePacer`: absolute deadlines on `time.monotonic`, a short sleep
then a spin; `LockstepPacer`: advances a `hardware.twin.Twin` by 4 physics steps a sample), one sample
as a function (`control_sample`), one trial (`run_trial` -> `TrialResult`) and the static-pose routine of
the calibration (`collect_static_poses`). It talks to devices only through `hardware.interfaces`, so the
AUBO and KWR75B drivers, their emulators and the twin all run through the same code. No JAX.

One sample (`control_sample`, no I/O):

1. the raw F/T sample is compensated with the calibration at the TCP rotation it was read with (bias and
   tool weight), moved from the sensor origin to the TCP and into task axes (z = the insertion axis, up);
2. the shield (or the energy-tank supervisor) gets it with the *sample's* stamp, the pose's stamp, the loop
   clock and the measured dt: a stale (0.05 s), future or non-finite wrench makes the governor hold, a
   stale pose stops it;
3. Eq. 1 is integrated with the applied schedule (`admittance_np.admittance_step`), the task reference
   moves toward the committed stage's goal above/into the committed binding's believed port (numpy port
   of envs/insertion.py: approach to the hover point, align to just above the mouth, insert past the target
   depth; speed times the governor's velocity scale; RETREAT backs off along the insertion axis);
4. target = reference + compliant offset. It is sent only if it is 6 finite numbers inside the loop's
   workspace box; otherwise the sample holds (nothing sent, the motion state not advanced).

Around it (`run_trial`): the robot's answer (RETRY: skip, the next sample supersedes; HOLD: the motion
state stays at the last accepted target; STOP: the trial stops), a command older than the stale-command
limit (0.30 s without an accepted target) stops, a run of `max_consecutive_overruns` deadline overruns
stops, the governor's STOP stops; Ctrl-C, an exception or a lost connection leave servo mode and stop the
arm (try/finally), and the recorder is closed with the outcome and its stop reason (then the exception
goes on). Outcome: task success (depth >= insertion depth with the lateral error within tolerance and no
safety stop), physical success (contact force held for `contact_hold_s`, or the insertion), final depth and
lateral error against the port the metrics are given (the true one on the twin, the believed one on the arm).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from hardware.admittance_np import admittance_step
from hardware.aubo import matrix_to_rotvec, rotvec_to_matrix
from hardware.calibration import Calibration
from hardware.energy_np import margin
from hardware.interfaces import (CommandOutcome, CommandStatus, ForceTorqueSensor, PoseSample, Robot, WrenchSample,
                                 finite_vector)
from hardware.recorder import TrialRecorder, trace_fields
from hardware.shield_np import governor_step, shield_init, shield_step, state_valid
from hardware.sources import EnergyTankState, energy_tank_init, energy_tank_step
from paco_jax.config import CandidateKind, GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.constants import Stage, TaskReference
from paco_jax.observation import Observation, TaskTruth
from paco_jax.types import GovernorState, Proposal, Schedule, ShieldInput, Trace

NAN6 = np.full(6, np.nan)
NAN6.flags.writeable = False
_HARD_EVENTS = int(GovernorEvent.HARD_FORCE | GovernorEvent.HARD_TORQUE)


# ------------------------------------------------------------------------------------------- settings

@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """Static loop parameters; lengths in m. The task reference (stage goals, speeds, tolerances, insertion
    depth) is `paco_jax.constants.TaskReference`, the one the simulator's `EnvConfig` embeds too."""

    shield: ShieldConfig = ShieldConfig()
    reference: TaskReference = TaskReference()
    max_time_s: float = 4.0
    contact_force_n: float = 1.0  # |F| that counts as contact with the fixture
    contact_hold_s: float = 0.1  # held this long (in total) is physical success
    max_consecutive_overruns: int = 5
    spin_s: float = 0.0003  # the real-time pacer spins this last stretch before a deadline
    sensor_offset_in_tcp_m: Tuple[float, float, float] = (0.0, 0.0, 0.02)  # sensor origin in the TCP frame

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name in ("shield", "reference", "sensor_offset_in_tcp_m", "max_consecutive_overruns"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"LoopSettings.{field.name} must be a finite number > 0, got {value!r}")
        overruns = self.max_consecutive_overruns
        if isinstance(overruns, bool) or not isinstance(overruns, int) or overruns < 1:
            raise ValueError(f"LoopSettings.max_consecutive_overruns must be an integer >= 1, got {overruns!r}")
        offset = np.asarray(self.sensor_offset_in_tcp_m, dtype=np.float64)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"LoopSettings.sensor_offset_in_tcp_m must be 3 finite numbers, got {self.sensor_offset_in_tcp_m!r}")
        if not self.spin_s < self.dt_s:
            raise ValueError(f"LoopSettings.spin_s must be < the control period {self.dt_s} s, got {self.spin_s}")

    @property
    def dt_s(self) -> float:
        return self.shield.dt_s


@dataclasses.dataclass(frozen=True)
class TrialTask:
    """The task in the robot's base frame. `task_rotation` is the insertion frame (its z axis points out of
    the port; the tool is aligned when the TCP rotation equals it); `metrics_port` is the port the depth and
    lateral error are measured against (the true one on the twin, the believed one on the real arm)."""

    believed_ports: np.ndarray  # (P, 3) mouth centres, base frame
    metrics_port: np.ndarray  # (3,)
    workspace_low: np.ndarray  # (3,) the loop's own box for every target
    workspace_high: np.ndarray
    instruction_target: int = 0  # privileged: only an oracle method is told (`Observation.truth`)
    program_target: Optional[int] = None  # the workcell program's fixed port; default 0 for one port, else -1
    context_id: int = 0
    material: int = 1  # index into envs.scene.MATERIALS: rigid plastic
    material_force_limit_n: float = 6.5  # envs.scene.MATERIALS[1].force_limit_n (tests/test_twin.py holds them equal)
    task_rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))

    def __post_init__(self):
        ports = np.array(self.believed_ports, dtype=np.float64).reshape(-1, 3)
        for name, value, shape in (("metrics_port", self.metrics_port, (3,)), ("workspace_low", self.workspace_low, (3,)),
                                   ("workspace_high", self.workspace_high, (3,)), ("task_rotation", self.task_rotation, (3, 3))):
            array = np.array(value, dtype=np.float64)
            if array.shape != shape or not np.all(np.isfinite(array)):
                raise ValueError(f"TrialTask.{name} must be finite numbers of shape {shape}, got {value!r}")
            object.__setattr__(self, name, array)
        if not np.all(np.isfinite(ports)) or len(ports) < 1:
            raise ValueError(f"TrialTask.believed_ports must be (P, 3) finite numbers, got {self.believed_ports!r}")
        object.__setattr__(self, "believed_ports", ports)
        if self.program_target is None:
            object.__setattr__(self, "program_target", 0 if len(ports) == 1 else -1)
        if not -1 <= self.program_target < len(ports):
            raise ValueError(f"TrialTask.program_target must be in [-1, {len(ports)}), got {self.program_target}")
        if not np.all(self.workspace_low < self.workspace_high):
            raise ValueError("TrialTask.workspace_low must be below workspace_high on every axis")
        if not 0 <= self.instruction_target < len(ports):
            raise ValueError(f"TrialTask.instruction_target must be in [0, {len(ports)}), got {self.instruction_target}")
        r = self.task_rotation
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) <= 0:
            raise ValueError("TrialTask.task_rotation must be a rotation matrix")


# ------------------------------------------------------------------------------------------- state

class Motion(NamedTuple):
    """What moves the arm: the admittance port's offset and velocity (task axes) and the task reference
    (base-frame position, and the tilt from the task orientation as a task-axes rotation vector)."""

    offset: np.ndarray
    velocity: np.ndarray
    reference_position: np.ndarray
    reference_tilt: np.ndarray


class LoopState(NamedTuple):
    supervisor: object  # ShieldState or EnergyTankSupervisorState
    motion: Optional[Motion]  # None until the first pose was read
    pose: Optional[PoseSample]  # the newest finite pose
    last_time_s: float  # loop clock of the previous sample (NaN before the first)


class Decision(NamedTuple):
    """What one sample asks for: `target` (6,) to send, or None to hold; `stop` a reason to end the trial."""

    target: Optional[np.ndarray]
    motion: Optional[Motion]  # the motion state to keep if the target is accepted
    stop: Optional[str]
    hold_reason: str
    row: dict  # the recorder fields this sample knows (timing and command status are added by run_trial)
    observation: Optional[Observation]
    contact_force_n: float
    depth_m: float
    lateral_m: float


class LoopContext(NamedTuple):
    settings: LoopSettings
    task: TrialTask
    calibration: Calibration
    supervisor: object
    metrics: Callable[[np.ndarray], Tuple[float, float]]
    privileged: bool = False  # the method is an oracle: its observations carry the task's truth


# ------------------------------------------------------------------------------------------- geometry

def pose_metrics(task: TrialTask) -> Callable[[np.ndarray], Tuple[float, float]]:
    """(depth below the port mouth along the insertion axis, lateral distance from its axis) of a TCP pose."""
    rotation_t, port = task.task_rotation.T, task.metrics_port

    def measure(pose: np.ndarray) -> Tuple[float, float]:
        local = rotation_t @ (np.asarray(pose[:3]) - port)
        return float(-local[2]), float(math.hypot(local[0], local[1]))

    return measure


def contact_wrench_in_task(calibration: Calibration, raw: np.ndarray, tcp_rotation: np.ndarray,
                           task_rotation: np.ndarray, sensor_offset_in_tcp: np.ndarray) -> np.ndarray:
    """The contact wrench on the tool at the TCP in task axes, from a raw sensor reading.

    Compensation (bias, tool weight) happens in the sensor frame at the rotation the reading was taken;
    a negative fitted mass means the sensor reports the reaction on itself, so the sign is turned to the load
    on the tool. Then sensor frame -> TCP frame (the calibration's mount), torque moved from the sensor origin
    to the TCP (T_tcp = T_s + r x F, r the sensor origin in the TCP frame), and TCP -> task axes."""
    wrench = calibration.compensate(raw, tcp_rotation)
    if calibration.mass_kg < 0:
        wrench = -wrench
    mount = calibration.sensor_rotation_in_tcp
    force = mount @ wrench[:3]
    torque = mount @ wrench[3:] + np.cross(sensor_offset_in_tcp, force)
    to_task = task_rotation.T @ rotvec_to_matrix(tcp_rotation)
    return np.concatenate([to_task @ force, to_task @ torque])


def compose_target(task: TrialTask, motion: Motion, offset: np.ndarray) -> np.ndarray:
    """reference + compliant offset as a base-frame pose (position, rotation vector)."""
    rotation = task.task_rotation
    position = motion.reference_position + rotation @ offset[:3]
    tilt = rotation @ (motion.reference_tilt + offset[3:])
    return np.concatenate([position, matrix_to_rotvec(rotvec_to_matrix(tilt) @ rotation)])


def start_motion(task: TrialTask, pose: np.ndarray) -> Motion:
    """The reference starts where the arm is (no jump), with a zero compliant offset."""
    rotation = task.task_rotation
    tilt = rotation.T @ matrix_to_rotvec(rotvec_to_matrix(pose[3:]) @ rotation.T)
    return Motion(np.zeros(6), np.zeros(6), np.array(pose[:3], dtype=np.float64), tilt)


def source_observation(context: "LoopContext", now: float, dt: float, wrench: np.ndarray, wrench_stamp: float,
                       tcp_pose: np.ndarray, motion: Motion, trace: Trace, goal_reached: bool,
                       governor_mode: int) -> Observation:
    """What the proposal service sees at this sample, in task axes (the same `Observation` the simulator's
    sources see); the task's truth only where the method is an oracle (`LoopContext.privileged`)."""
    task = context.task
    to_task = task.task_rotation.T
    position = to_task @ np.asarray(tcp_pose[:3])
    tilt = matrix_to_rotvec(to_task @ rotvec_to_matrix(tcp_pose[3:]))
    believed = (to_task @ task.believed_ports.T).T
    binding = int(trace.binding)
    port = binding if binding >= 0 else task.program_target
    if port < 0:
        port = int(np.argmin(np.hypot(*(believed[:, :2] - position[None, :2]).T)))
    truth = None
    if context.privileged:
        truth = TaskTruth(target_port=np.int32(task.instruction_target), material=np.int32(task.material),
                          force_limit_n=np.float64(task.material_force_limit_n),
                          port_positions=(to_task @ task.metrics_port)[None], fixture_shift=np.zeros(3),
                          instruction_valid=True)
    return Observation(
        time_s=np.float64(now), dt_s=np.float64(dt), wrench=wrench, wrench_stamp_s=np.float64(wrench_stamp),
        pose=np.concatenate([position, tilt]),
        reference=np.concatenate([to_task @ motion.reference_position, motion.reference_tilt]),
        port_position=motion.offset, port_velocity=motion.velocity, theta=trace.theta, stage=np.int32(trace.stage),
        binding=np.int32(binding), goal_reached=bool(goal_reached), depth_estimate=float(believed[port, 2] - position[2]),
        governor_mode=np.int32(governor_mode), tank_energy=np.float64(trace.tank_energy), believed_ports=believed,
        port_present=np.ones(len(believed), bool),
        program_target=np.int32(task.program_target), context_id=np.int32(task.context_id), truth=truth)


def stage_goal(settings: LoopSettings, task: TrialTask, stage: int, binding: int) -> Optional[np.ndarray]:
    """The reference's goal position for a committed stage and binding (None: hold the reference)."""
    reference = settings.reference
    if binding < 0 or stage >= Stage.DONE:
        return None
    port = task.believed_ports[min(max(int(binding), 0), len(task.believed_ports) - 1)]
    if stage == Stage.APPROACH:
        height = reference.hover_height_m
    elif stage == Stage.ALIGN:
        height = reference.mouth_gap_m
    else:
        height = -(reference.insertion_depth_m + reference.push_depth_m)
    return port + task.task_rotation @ np.array([0.0, 0.0, height])


def move_reference(settings: LoopSettings, task: TrialTask, motion: Motion, goal: Optional[np.ndarray], stage: int,
                   retreat: bool, velocity_scale: float, dt_s: float) -> Tuple[np.ndarray, np.ndarray]:
    """(position, tilt) one sample on: toward the goal at the stage's speed times the velocity scale, the
    tilt toward the task orientation; in RETREAT back along the insertion axis instead."""
    position, tilt, reference = motion.reference_position, motion.reference_tilt, settings.reference
    if retreat:
        return position + task.task_rotation @ np.array([0.0, 0.0, reference.retreat_speed * dt_s]), tilt
    if goal is None:
        return position, tilt
    speed = reference.stage_speed(stage) * velocity_scale
    delta = goal - position
    distance = float(np.linalg.norm(delta))
    step = delta if distance <= speed * dt_s else delta * (speed * dt_s / max(distance, 1e-12))
    turn = reference.angular_speed * dt_s * velocity_scale
    return position + step, tilt + np.clip(-tilt, -turn, turn)


# ------------------------------------------------------------------------------------------- supervisors

class SupervisorOutput(NamedTuple):
    state: object
    trace: Trace
    retreat: bool  # the reference should back off this sample


class ShieldSupervisor:
    """PaCo's path: gate -> governor/recovery -> projection -> tank (`shield_step`, strict dt)."""

    name = "shield"

    def __init__(self, config: ShieldConfig):
        self.config = config

    def init(self):
        return shield_init(self.config)

    def step(self, state, inputs: ShieldInput) -> SupervisorOutput:
        new_state, trace = shield_step(self.config, state, inputs, strict=True)
        return SupervisorOutput(new_state, trace, int(trace.governor_mode) == GovernorMode.RETREAT)

    @staticmethod
    def stage_binding(state) -> Tuple[int, int]:
        return int(state.stage), int(state.binding)

    @staticmethod
    def governor_mode(state) -> int:
        return int(state.governor.mode)


class EnergyTankSupervisorState(NamedTuple):
    tank: EnergyTankState
    desired: Schedule  # the last finite proposed schedule (the recovery schedule before any)
    governor: GovernorState
    stage: int
    binding: int
    terminated: bool


class EnergyTankSupervisor:
    """The energy-tank baseline: no PaCo gate (a proposal is used if its schedule is finite, whatever its age,
    timing, binding or context), no passivity projection, its own tank (`hardware.sources.energy_tank_step`),
    schedules clipped into the parameter box. The governor runs with the same thresholds as a monitor: its
    events are recorded; only the workcell's safety rules act (hard threshold or invalid state/dt -> stop,
    stale or non-finite wrench -> hold); no soft slow-down, impact scaling, retreat or recovery map."""

    name = "energy_tank"

    def __init__(self, config: ShieldConfig):
        self.config = config

    def init(self) -> EnergyTankSupervisorState:
        shield = shield_init(self.config)
        return EnergyTankSupervisorState(energy_tank_init(self.config, shield.theta), shield.theta, shield.governor,
                                         0, -1, False)

    def step(self, state: EnergyTankSupervisorState, inputs: ShieldInput) -> SupervisorOutput:
        config, p = self.config, inputs.proposal
        dt = float(inputs.dt_s)
        dt_ok = math.isfinite(dt) and 0 < dt <= config.stale_command_s
        dt = dt if dt_ok else config.dt_s
        now = float(inputs.time_s)
        state_ok = bool(state_valid(config, inputs.position, inputs.velocity, inputs.state_stamp_s, now))
        governed = governor_step(config, state.governor, inputs.wrench, inputs.wrench_stamp_s, state_ok, dt_ok, now, dt)
        mode = int(governed.mode)
        stop = state.terminated or mode == GovernorMode.STOP or bool(int(governed.events) & _HARD_EVENTS)
        usable = bool(p.present) and all(bool(np.all(np.isfinite(part))) for part in p.theta)
        desired = p.theta if usable else state.desired
        position = inputs.position if state_ok else np.zeros(6)
        velocity = inputs.velocity if state_ok else np.zeros(6)
        result = energy_tank_step(config, state.tank, desired, position, velocity, dt)
        theta = result.theta if dt_ok and not stop else state.tank.theta
        tank = result.state if dt_ok and not stop else state.tank
        stage, binding = state.stage, state.binding
        if usable and 0 <= int(p.stage) < config.num_stages:
            stage = int(p.stage)
        if usable and 0 <= int(p.binding) < int(inputs.num_bindings):
            binding = int(p.binding)
        held = mode == GovernorMode.HOLD
        scale = 0.0 if (stop or held) else 1.0
        f64, i32 = np.float64, np.int32
        age = now - float(p.issued_s) if bool(p.present) else math.nan
        rho = margin(theta.mass, theta.damping, state.tank.theta.mass, dt)
        # Eq. 7's storage inequality, evaluated for the baseline too (PaCo's tank guarantees it; this one need not)
        stored = lambda schedule: 0.5 * float(np.dot(schedule.mass, velocity**2) + np.dot(schedule.stiffness, position**2))  # noqa: E731
        slack = result.damping_credit - (stored(theta) - stored(state.tank.theta) + tank.tank_energy - state.tank.tank_energy)
        trace = Trace(
            source_id=i32(p.source_id if usable else -1),
            candidate=i32(CandidateKind.FRESH if usable else CandidateKind.LATCHED),
            accepted=np.bool_(usable), latched=np.bool_(not usable),
            gate_reasons=i32(0 if usable else (GateReason.NONFINITE if bool(p.present) else GateReason.MISSING)),
            freshness_s=f64(age), context_ok=np.bool_(True), binding_ok=np.bool_(True), recovery=np.bool_(False),
            residual=f64(0.0), beta=f64(result.fraction), tank_energy=f64(tank.tank_energy),
            tank_charge=f64(max(result.change_cost, 0.0)), damping_credit=f64(result.damping_credit),
            storage_slack=f64(slack if dt_ok else 0.0), theta=theta, margin_min=f64(np.min(rho)), governor_mode=i32(mode),
            governor_events=i32(governed.events), velocity_scale=f64(scale), stage=i32(stage), binding=i32(binding),
            target_offset=np.zeros(3), dt_ok=np.bool_(dt_ok), terminated=np.bool_(stop))
        new_state = EnergyTankSupervisorState(tank, desired, governed.state, stage, binding, stop)
        return SupervisorOutput(new_state, trace, False)

    @staticmethod
    def stage_binding(state: EnergyTankSupervisorState) -> Tuple[int, int]:
        return state.stage, state.binding

    @staticmethod
    def governor_mode(state: EnergyTankSupervisorState) -> int:
        return int(state.governor.mode)


def make_supervisor(kind: str, config: ShieldConfig):
    if kind == "shield":
        return ShieldSupervisor(config)
    if kind == "energy_tank":
        return EnergyTankSupervisor(config)
    raise ValueError(f"supervisor must be 'shield' or 'energy_tank', got {kind!r}")


# ------------------------------------------------------------------------------------------- one sample

def _usable_pose(sample: Optional[PoseSample]) -> bool:
    return sample is not None and finite_vector(sample.pose, 6) and math.isfinite(sample.stamp_s)


def control_sample(context: LoopContext, state: LoopState, now: float, wrench_sample: Optional[WrenchSample],
                   pose_sample: Optional[PoseSample], proposal: Proposal) -> Tuple[LoopState, Decision]:
    """One control sample without I/O (see the module docstring). The returned state carries the supervisor
    forward; the motion state in it is the one before this sample, `decision.motion` the one to keep if the
    robot accepts `decision.target`."""
    settings, task = context.settings, context.task
    dt = settings.dt_s if not math.isfinite(state.last_time_s) else now - state.last_time_s
    pose = pose_sample if _usable_pose(pose_sample) else state.pose
    motion = state.motion if state.motion is not None or pose is None else start_motion(task, pose.pose)
    tcp_rotation = pose.pose[3:] if pose is not None else np.zeros(3)

    if wrench_sample is not None and pose is not None:
        wrench = contact_wrench_in_task(context.calibration, wrench_sample.wrench, tcp_rotation, task.task_rotation,
                                        np.asarray(settings.sensor_offset_in_tcp_m))
        wrench_stamp = float(wrench_sample.stamp_s)
    else:
        wrench, wrench_stamp = NAN6, -math.inf  # nothing measured: the governor holds (stale)
    offset = motion.offset if motion is not None else np.zeros(6)
    velocity = motion.velocity if motion is not None else np.zeros(6)
    pose_stamp = pose.stamp_s if pose is not None else -math.inf
    inputs = ShieldInput(proposal=proposal, wrench=wrench, wrench_stamp_s=np.float64(wrench_stamp), position=offset,
                         velocity=velocity, state_stamp_s=np.float64(pose_stamp), time_s=np.float64(now),
                         dt_s=np.float64(dt), context_id=np.int32(task.context_id),
                         num_bindings=np.int32(len(task.believed_ports)))
    supervised = context.supervisor.step(state.supervisor, inputs)
    trace = supervised.trace
    stage, binding = int(trace.stage), int(trace.binding)
    new_state = LoopState(supervised.state, motion, pose, now)

    depth, lateral = context.metrics(pose.pose) if pose is not None else (math.nan, math.nan)
    force = float(np.linalg.norm(wrench[:3]))
    row = {"wrench": wrench, "wrench_stamp_s": wrench_stamp, "wrench_age_s": now - wrench_stamp,
           "tcp_pose": pose.pose if pose is not None else NAN6, "admittance_offset": offset,
           "admittance_velocity": velocity, "proposal_present": np.bool_(proposal.present),
           "insertion_depth_m": depth, "lateral_error_m": lateral, **trace_fields(trace)}

    def decision(target, kept, stop, hold_reason, observation=None):
        return Decision(target, kept, stop, hold_reason, row, observation, force, depth, lateral)

    if bool(trace.terminated):
        return new_state, decision(None, None, f"governor stop (events {int(trace.governor_events):#x})", "stopped")
    if motion is None:
        return new_state, decision(None, None, None, "no pose yet")

    port = admittance_step(trace.theta, offset, velocity, wrench, dt, trace.velocity_scale)
    goal = stage_goal(settings, task, stage, binding)
    position, tilt = move_reference(settings, task, motion, goal, stage, supervised.retreat,
                                    float(trace.velocity_scale), dt)
    kept = Motion(port.position, port.velocity, position, tilt)
    target = compose_target(task, kept, port.position)
    goal_reached = goal is not None and float(np.linalg.norm(goal - position)) <= settings.reference.goal_tolerance_m
    observation = source_observation(context, now, dt, wrench, wrench_stamp, pose.pose, kept, trace,
                                     goal_reached, context.supervisor.governor_mode(supervised.state))
    if not finite_vector(target, 6):
        return new_state, decision(None, None, None, "non-finite target", observation)
    if np.any(target[:3] < task.workspace_low) or np.any(target[:3] > task.workspace_high):
        return new_state, decision(None, None, None, "target outside the loop's workspace box", observation)
    return new_state, decision(target, kept, None, "", observation)


# ------------------------------------------------------------------------------------------- pacing

class RealtimePacer:
    """Absolute deadlines k * period from `start()` on `time.monotonic`: sleep until `spin_s` before the
    deadline, then spin. A deadline already missed by a whole period re-anchors the schedule (the missed
    samples are not run late in a burst) and counts as an overrun."""

    counts_overruns = True

    def __init__(self, period_s: float, spin_s: float = 0.0003, clock: Callable[[], float] = time.monotonic):
        self.period_s, self.spin_s, self.clock = float(period_s), float(spin_s), clock
        self._next = math.nan

    def start(self) -> float:
        now = self.clock()
        self._next = now + self.period_s
        return now

    def wait(self) -> bool:
        """Wait for the next deadline; True if it had already passed (an overrun)."""
        now = self.clock()
        if now > self._next:
            late = now - self._next
            self._next += self.period_s * (1 + math.floor(late / self.period_s)) if late >= self.period_s \
                else self.period_s
            return True
        pause = self._next - now - self.spin_s
        if pause > 0:
            time.sleep(pause)
        while self.clock() < self._next:
            pass
        self._next += self.period_s
        return False


class LockstepPacer:
    """The twin's simulated clock: `wait` advances its physics by `substeps` steps (4 x 1 ms = one 250 Hz
    sample); `on_step` runs after each of them. Nothing is ever late: overruns are not counted in lock-step."""

    counts_overruns = False

    def __init__(self, twin, substeps: int = 4, on_step: Optional[Callable[[], None]] = None):
        self.twin, self.substeps = twin, int(substeps)
        self.clock = twin.clock
        self.on_step = on_step  # after every physics step (the twin's cameras capture on the simulated clock)

    def start(self) -> float:
        return self.clock()

    def wait(self) -> bool:
        if self.on_step is None:
            self.twin.step(self.substeps)
        else:
            for _ in range(self.substeps):
                self.twin.step(1)
                self.on_step()
        return False


# ------------------------------------------------------------------------------------------- one trial

@dataclasses.dataclass(frozen=True)
class TrialResult:
    task_success: bool
    physical_success: bool
    stop_reason: str
    final_depth_m: float
    final_lateral_error_m: float
    samples: int
    overruns: int
    status_counts: dict
    hold_counts: dict

    def outcome(self) -> dict:
        """The recorder footer."""
        return {"task_success": self.task_success, "physical_success": self.physical_success,
                "stop_reason": self.stop_reason, "final_depth_m": self.final_depth_m,
                "final_lateral_error_m": self.final_lateral_error_m, "loop_overruns": self.overruns,
                "command_status_counts": self.status_counts, "hold_counts": self.hold_counts}


class Progress(NamedTuple):
    """What the trial has seen so far (for the outcome and the stop rules)."""

    last_sent: Optional[np.ndarray]  # the last target the robot accepted
    last_sent_s: float
    start_s: float
    overruns_in_row: int
    overruns: int
    contact_s: float
    inserted: bool
    depth_m: float
    lateral_m: float


def _stop_robot(robot: Robot) -> None:
    """Leave servo mode and stop the arm; both are tried whatever the first one does."""
    try:
        robot.leave_servo()
    finally:
        robot.stop()


def run_trial(robot: Robot, sensor: ForceTorqueSensor, client, context: LoopContext, pacer, *,
              recorder: Optional[TrialRecorder] = None, on_sample: Optional[Callable[[int], None]] = None,
              sensor_counters: Optional[Callable[[], dict]] = None) -> TrialResult:
    """Run one trial: enter servo, loop at the pacer's rate until inserted, stopped or out of time, then
    leave servo and stop the arm whatever happened. `robot` is connected and `sensor` started by the caller;
    `client` is an `AsyncClient`/`LockstepClient` (started here, stopped at the end). `on_sample(k)` runs at
    the start of sample k inside its timing (the tests inject slow samples and Ctrl-C there)."""
    settings = context.settings
    status_counts = {status.name: 0 for status in CommandStatus}
    hold_counts: dict = {}
    reason = "timeout"
    samples = 0
    progress = Progress(None, math.nan, math.nan, 0, 0, 0.0, False, math.nan, math.nan)
    state = LoopState(context.supervisor.init(), None, None, math.nan)
    error: Optional[BaseException] = None
    client.start()
    try:
        entered = robot.enter_servo()
        if entered.status != CommandStatus.OK:
            reason = f"enter_servo: {entered.message}"
            raise _TrialStopped()
        start = pacer.start()
        progress = progress._replace(last_sent_s=start, start_s=start)
        while True:
            tick = time.perf_counter()
            previous_s = state.last_time_s
            if on_sample is not None:
                on_sample(samples)
            wrench_sample, pose_sample = sensor.latest(), robot.tcp_pose()
            now = pacer.clock()  # after the reads: their stamps are never in the loop's future
            proposal = client.take(now)
            state, decision = control_sample(context, state, now, wrench_sample, pose_sample, proposal)
            outcome = _command(robot, decision, status_counts, hold_counts)
            if outcome.status == CommandStatus.OK:
                state = state._replace(motion=decision.motion)
                progress = progress._replace(last_sent=decision.target, last_sent_s=now)
            elif outcome.status == CommandStatus.RETRY:
                state = state._replace(motion=decision.motion)  # skipped: the next target supersedes it
            if decision.observation is not None:
                client.submit(decision.observation)
            compute_s = time.perf_counter() - tick
            overrun = bool(pacer.counts_overruns and compute_s > settings.dt_s)
            progress = _progress(progress, decision, settings)
            if recorder is not None:
                recorder.append(time_s=now, loop_period_s=now - previous_s, compute_time_s=compute_s,
                                deadline_overrun=overrun,
                                commanded_pose=(progress.last_sent if progress.last_sent is not None else NAN6),
                                command_status=int(outcome.status), **decision.row)
                _record_link_events(client, recorder)
            samples += 1
            stop = _stop_reason(decision, outcome, progress, now, settings)
            if stop is not None:
                reason = stop
                break
            late = pacer.wait()
            missed = pacer.counts_overruns and (overrun or late)
            progress = progress._replace(overruns=progress.overruns + int(missed),
                                         overruns_in_row=progress.overruns_in_row + 1 if missed else 0)
            if progress.overruns_in_row >= settings.max_consecutive_overruns:
                reason = f"{progress.overruns_in_row} deadline overruns in a row"
                break
    except _TrialStopped:
        pass
    except KeyboardInterrupt as interrupt:
        reason, error = "interrupted (Ctrl-C)", interrupt
    except Exception as failure:  # noqa: BLE001 - recorded as the stop reason, then raised again
        reason, error = f"error: {type(failure).__name__}: {failure}", failure
    finally:
        try:
            _stop_robot(robot)
        finally:
            client.stop()
    result = _result(progress, reason, samples, status_counts, hold_counts, settings)
    if recorder is not None:
        _record_link_events(client, recorder)
        extra = {"sensor_counters": sensor_counters() if sensor_counters else sensor.counters(),
                 "client_counters": client.counters()}
        if math.isfinite(result.final_depth_m) and math.isfinite(result.final_lateral_error_m):
            recorder.close({**result.outcome(), **extra})
        else:
            recorder.event("trial_cut", pacer.clock() if math.isfinite(pacer.clock()) else 0.0, reason=reason)
            recorder.close(None)
    if error is not None:
        raise error
    return result


class _TrialStopped(Exception):
    pass


def _record_link_events(client, recorder: TrialRecorder) -> None:
    """A remote proposal client's link events (connected, lost, refused; `hardware.remote_service`) into the
    trial record as they happen; an in-process client has none."""
    drain = getattr(client, "drain_events", None)
    if drain is not None:
        for event in drain():
            recorder.event(event.kind, event.time_s, **event.data)


def _progress(progress: Progress, decision: Decision, settings: LoopSettings) -> Progress:
    contact = math.isfinite(decision.contact_force_n) and decision.contact_force_n >= settings.contact_force_n
    depth, lateral = decision.depth_m, decision.lateral_m
    inserted = progress.inserted or (math.isfinite(depth) and depth >= settings.reference.insertion_depth_m)
    return progress._replace(contact_s=progress.contact_s + (settings.dt_s if contact else 0.0), inserted=inserted,
                             depth_m=depth if math.isfinite(depth) else progress.depth_m,
                             lateral_m=lateral if math.isfinite(lateral) else progress.lateral_m)


def _command(robot: Robot, decision: Decision, status_counts: dict, hold_counts: dict) -> CommandOutcome:
    """Send the sample's target, or hold (nothing sent) and count why."""
    if decision.target is None:
        if decision.stop is None:
            hold_counts[decision.hold_reason] = hold_counts.get(decision.hold_reason, 0) + 1
        return CommandOutcome(CommandStatus.HOLD, 0, decision.hold_reason or "stopping")
    outcome = robot.servo_cartesian(decision.target)
    status_counts[outcome.status.name] += 1
    return outcome


def _stop_reason(decision: Decision, outcome: CommandOutcome, progress: Progress, now: float,
                 settings: LoopSettings) -> Optional[str]:
    if decision.stop is not None:
        return decision.stop
    if decision.target is not None and outcome.status == CommandStatus.STOP:
        return f"robot stop: {outcome.message}"
    if progress.inserted:
        return "inserted"
    if now - progress.last_sent_s > settings.shield.stale_command_s:
        return f"stale command: no accepted target for {now - progress.last_sent_s:.3f} s"
    if now - progress.start_s >= settings.max_time_s - 1e-9:
        return "timeout"
    return None


def _result(progress: Progress, reason: str, samples: int, status_counts: dict, hold_counts: dict,
            settings: LoopSettings) -> TrialResult:
    safety_stop = reason.startswith(("governor stop", "robot stop"))
    task_success = (reason == "inserted" and not safety_stop and math.isfinite(progress.lateral_m)
                    and progress.lateral_m <= settings.reference.lateral_tolerance_m)
    physical = progress.inserted or progress.contact_s >= settings.contact_hold_s
    return TrialResult(task_success=bool(task_success), physical_success=bool(physical), stop_reason=reason,
                       final_depth_m=progress.depth_m, final_lateral_error_m=progress.lateral_m, samples=samples,
                       overruns=progress.overruns, status_counts=status_counts, hold_counts=hold_counts)


# ------------------------------------------------------------------------------------------- calibration poses

def static_pose_set(home: np.ndarray, tilt_rad: float = 0.6) -> list:
    """Seven static poses at `home`: the tool as it is, then tilted by `tilt_rad` about +-x, +-y and the
    two diagonals (base-frame axes, composed on the home rotation), so gravity moves in the sensor frame."""
    home = np.asarray(home, dtype=np.float64)
    base = rotvec_to_matrix(home[3:])
    axes = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0.7071, 0.7071, 0), (-0.7071, 0.7071, 0)]
    poses = [home.copy()]
    for axis in axes:
        rotation = rotvec_to_matrix(tilt_rad * np.asarray(axis)) @ base
        poses.append(np.concatenate([home[:3], matrix_to_rotvec(rotation)]))
    return poses


def collect_static_poses(robot: Robot, sensor: ForceTorqueSensor, pacer, poses: Sequence[np.ndarray], *,
                         move_s: float = 0.6, settle_s: float = 0.4, average_s: float = 0.3,
                         period_s: float = 0.004) -> Tuple[np.ndarray, np.ndarray]:
    """Move through `poses` (a straight interpolation streamed at the loop rate), settle, average the raw
    wrench; return (TCP rotation vectors (N, 3), mean raw wrenches (N, 6)) for `hardware.calibration.calibrate`.
    Raises RuntimeError if the robot refuses a target or no fresh finite wrench arrives (nothing is averaged
    from stale data); the arm is stopped on the way out whatever happens."""
    rotations, wrenches = [], []
    entered = robot.enter_servo()
    if entered.status != CommandStatus.OK:
        raise RuntimeError(f"calibration: enter_servo refused: {entered.message}")
    try:
        pacer.start()
        current = robot.tcp_pose()
        if current is None:
            raise RuntimeError("calibration: no TCP pose from the robot")
        start = current.pose
        for index, pose in enumerate(poses):
            steps = max(1, int(round(move_s / period_s)))
            start_rotation, end_rotation = rotvec_to_matrix(start[3:]), rotvec_to_matrix(pose[3:])
            relative = matrix_to_rotvec(end_rotation @ start_rotation.T)
            for step in range(1, steps + int(round(settle_s / period_s)) + 1):
                fraction = min(1.0, step / steps)
                target = np.concatenate([start[:3] + fraction * (pose[:3] - start[:3]),
                                         matrix_to_rotvec(rotvec_to_matrix(fraction * relative) @ start_rotation)])
                outcome = robot.servo_cartesian(target)
                if outcome.status == CommandStatus.STOP or outcome.status == CommandStatus.HOLD:
                    raise RuntimeError(f"calibration pose {index}: robot answered {outcome.status.name}: {outcome.message}")
                pacer.wait()
            readings, seen = [], set()
            for _ in range(max(1, int(round(average_s / period_s)))):
                sample = sensor.latest()
                now = pacer.clock()
                if sample is not None and sample.sequence not in seen and now - sample.stamp_s <= 0.05 \
                        and finite_vector(sample.wrench, 6):
                    seen.add(sample.sequence)
                    readings.append(np.asarray(sample.wrench))
                robot.servo_cartesian(pose)
                pacer.wait()
            measured = robot.tcp_pose()
            if not readings or measured is None:
                raise RuntimeError(f"calibration pose {index}: no fresh finite wrench or pose to average")
            rotations.append(measured.pose[3:])
            wrenches.append(np.mean(readings, axis=0))
            start = pose
    finally:
        _stop_robot(robot)
    return np.array(rotations), np.array(wrenches)
