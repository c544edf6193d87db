"""The digital twin: the envs connector scene in C MuJoCo, behind the robot and sensor interfaces.

Owns `TwinTask` (one insertion instance: port geometry, material, true port position, the error of the
believed one, start offset), `SensorModel` (bias and noise of the twin's flange sensor), `Twin` (the C
MuJoCo model and data, stepped at 1 kHz either in lock-step or by a real-time thread), and the three
faces it shows the rest of `hardware/`:

* `TwinRobot`, a `hardware.interfaces.Robot` in-process (no sockets): servo mode, servo targets, TCP
  pose, safety mode, a protective stop on a non-finite or out-of-workspace target;
* `TwinBackend`, a `hardware.aubo_emulator.ControllerBackend`, so that `EmulatorProcess` answers the
  vendor SDK (and so the real `hardware.aubo.AuboRobot`) from the twin. Built in the emulator's child
  process (pyaubo_sdk holds the GIL during every blocking call, so the twin cannot share the driver's
  process); it runs the twin in real time there and also serves the twin's flange reading as genuine
  KWR75B frames (`hardware.ft_emulator.FTEmulator`) for the real `hardware.kwr75b.KWR75B` driver;
* `TwinSensor`, a `hardware.interfaces.ForceTorqueSensor` in-process, for the fast runs.

Geometry (envs/scene.py). The carrier's six joints are slide x, y, z then hinge x, y, z on one body whose
origin is the connector tip (the TCP), so the tip's world position is home + slides and its rotation is
Rx(a) Ry(b) Rz(c) of the three hinge angles (MuJoCo composes a body's joints in order). A pose target
(x, y, z, rotation vector) is turned into joint targets exactly: position minus home, and the XYZ Euler
angles of the rotation. The twin's base frame is MuJoCo's world: z up, port mouths on z = port z.

Sensor. MuJoCo's `wrist_force`/`wrist_torque` read the force and torque of the carrier on the connector
at the wrist site, in the site frame (= the TCP frame, the site sits `peg_length_m` above the tip). A real
flange sensor reports the load on the tool; the twin reports the negation, which is the contact wrench
plus the connector's weight (in N, N m, sensor frame), plus a constant bias and Gaussian noise: the raw
reading `hardware.calibration` fits and compensates. FTEmulator turns it into kg and kg m on the wire.

Time. Lock-step (`Twin.step`): the caller advances physics and `Twin.time_s` is the clock (samples are
stamped with it). Real time (`Twin.start_realtime`): a thread steps physics to keep simulated time level
with `time.monotonic()` and stamps sensor samples with the monotonic time of the step; a thread that
falls more than `max_lag_s` behind drops the lag (the twin slows, it never races to catch up).

No JAX here: C MuJoCo through `envs.scene.compile_scene`, numpy, threads.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import threading
import time
from collections import deque
from typing import Mapping, Optional, Tuple

import numpy as np

from envs.scene import HOME_TIP_HEIGHT_M, MATERIALS, TASK_SCENES, SceneConfig, compile_scene
from hardware.aubo import SAFETY_MODE_NAMES, SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, matrix_to_rotvec, rotvec_to_matrix
from hardware.interfaces import CommandOutcome, CommandStatus, PoseSample, WrenchSample, finite_vector
from paco_jax.constants import TASK_REFERENCES, TaskReference

REFERENCE = TaskReference()  # the connector's task reference: the start hovers where APPROACH ends
PHYSICS_RATE_HZ = 1000.0
TWIN_SOURCE_NAME = "twin"


def _vector(name: str, value, size: int) -> Tuple[float, ...]:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return tuple(float(v) for v in array)


@dataclasses.dataclass(frozen=True)
class TwinTask:
    """One insertion instance on the twin. Lengths in m, angles in rad; the port position is its mouth
    centre (top face) in the twin's world; `belief_error_m` is what perception gets wrong (believed minus
    true); `start_offset` is the start pose relative to the hover point above the believed port."""

    clearance_m: float = 0.0004
    chamfer_m: float = 0.0005
    hole_depth_m: float = 0.008
    material: int = 1  # index into envs.scene.MATERIALS: rigid plastic
    port_position_m: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    belief_error_m: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_offset: Tuple[float, ...] = (0.0,) * 6
    task: str = "connector"  # envs.scene.TASK_SCENES / paco_jax.constants.TASK_REFERENCES: "connector" or "ev-gun"
    interference_m: float = 0.0  # a press fit across x (the EV gun's nose: envs.scene.EV_INLET.interference_m)

    def __post_init__(self):
        def fail(field, limit, value):
            raise ValueError(f"TwinTask.{field} must be {limit}, got {value!r}")

        for name in ("clearance_m", "chamfer_m", "hole_depth_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                fail(name, "a finite number > 0", value)
        if not self.clearance_m < 0.004:
            fail("clearance_m", "< 0.004 (the block walls must stand)", self.clearance_m)
        if not self.chamfer_m < self.hole_depth_m:
            fail("chamfer_m", f"< hole_depth_m = {self.hole_depth_m}", self.chamfer_m)
        if self.task not in TASK_SCENES:
            fail("task", f"one of {sorted(TASK_SCENES)}", self.task)
        scene, depth = TASK_SCENES[self.task], self.reference.insertion_depth_m
        if not scene.pins and not depth < self.hole_depth_m:
            fail("hole_depth_m", f"> the insertion depth {depth}", self.hole_depth_m)
        if scene.pins and not self.hole_depth_m < depth < self.hole_depth_m + scene.pin_hole_depth_m:
            fail("hole_depth_m", f"such that the insertion depth {depth} lies in the pin holes "
                 f"({scene.pin_hole_depth_m} m below the shroud)", self.hole_depth_m)
        if not (isinstance(self.interference_m, (int, float)) and 0 <= self.interference_m < 0.001):
            fail("interference_m", "in [0, 0.001) m", self.interference_m)
        if isinstance(self.material, bool) or not isinstance(self.material, int) \
                or not 0 <= self.material < len(MATERIALS):
            fail("material", f"an integer in [0, {len(MATERIALS)})", self.material)
        object.__setattr__(self, "port_position_m", _vector("TwinTask.port_position_m", self.port_position_m, 3))
        object.__setattr__(self, "belief_error_m", _vector("TwinTask.belief_error_m", self.belief_error_m, 3))
        object.__setattr__(self, "start_offset", _vector("TwinTask.start_offset", self.start_offset, 6))
        if max(abs(v) for v in self.belief_error_m) > 0.005:
            fail("belief_error_m", "within 5 mm per axis", self.belief_error_m)
        if max(abs(v) for v in self.start_offset[:3]) > 0.02 or max(abs(v) for v in self.start_offset[3:]) > 0.3:
            fail("start_offset", "within 20 mm and 0.3 rad per axis", self.start_offset)

    @property
    def reference(self) -> TaskReference:
        """The task reference of this task (the loop's `LoopSettings.reference` must be the same)."""
        return TASK_REFERENCES[self.task]

    @property
    def scene(self) -> SceneConfig:
        return TASK_SCENES[self.task]

    @property
    def believed_port_m(self) -> np.ndarray:
        return np.asarray(self.port_position_m) + np.asarray(self.belief_error_m)

    def start_pose(self) -> np.ndarray:
        """The tip's start pose: hover point above the believed port, plus `start_offset`."""
        hover = self.believed_port_m + np.array([0.0, 0.0, self.reference.hover_height_m])
        return np.concatenate([hover, np.zeros(3)]) + np.asarray(self.start_offset)

    def to_dict(self) -> dict:
        return {field.name: (list(value) if isinstance(value := getattr(self, field.name), tuple) else value)
                for field in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, fields: Mapping) -> "TwinTask":
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"TwinTask: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**{key: (tuple(value) if isinstance(value, list) else value) for key, value in fields.items()})


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """The twin's flange sensor: a constant bias (N, N m) and white noise per reading (std, N, N m)."""

    bias: Tuple[float, ...] = (0.30, -0.20, 0.50, 0.010, -0.020, 0.005)
    noise_std: Tuple[float, ...] = (0.02, 0.02, 0.02, 0.0005, 0.0005, 0.0005)
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "bias", _vector("SensorModel.bias", self.bias, 6))
        object.__setattr__(self, "noise_std", _vector("SensorModel.noise_std", self.noise_std, 6))
        if min(self.noise_std) < 0:
            raise ValueError(f"SensorModel.noise_std must be >= 0, got {self.noise_std}")


# --------------------------------------------------------------------------------------- pose <-> joints

def matrix_to_xyz_euler(matrix: np.ndarray) -> np.ndarray:
    """(a, b, c) with R = Rx(a) Ry(b) Rz(c), b in [-pi/2, pi/2] (the carrier's hinge order)."""
    r = np.asarray(matrix, dtype=np.float64)
    b = math.asin(float(np.clip(r[0, 2], -1.0, 1.0)))
    if math.hypot(r[0, 0], r[0, 1]) < 1e-9:  # cos(b) ~ 0: only a + c is defined; put it all in a
        return np.array([math.atan2(r[2, 1], r[1, 1]), b, 0.0])
    return np.array([math.atan2(-r[1, 2], r[2, 2]), b, math.atan2(-r[0, 1], r[0, 0])])


def pose_to_joints(pose: np.ndarray) -> np.ndarray:
    """A TCP pose in the twin's world -> the carrier's six joint targets."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.concatenate([pose[:3] - np.array([0.0, 0.0, HOME_TIP_HEIGHT_M]),
                           matrix_to_xyz_euler(rotvec_to_matrix(pose[3:]))])


# ------------------------------------------------------------------------------------------- the twin

class Twin:
    """The C MuJoCo scene of one task, its physics clock and its flange sensor. Thread-safe: every access
    to the MuJoCo data holds one lock, so a real-time thread, an F/T emulator thread and the loop can share it.
    """

    def __init__(self, task: TwinTask = TwinTask(), *, scene: Optional[SceneConfig] = None,
                 sensor: SensorModel = SensorModel(), workspace_margin_m: Tuple[float, float] = (0.05, 0.08),
                 max_lag_s: float = 0.05):
        import mujoco  # the `sim` extra; only the twin needs it

        scene = task.scene if scene is None else scene
        if scene.pins != task.scene.pins:
            raise ValueError(f"Twin: the scene's pins {scene.pins} are not those of task {task.task!r}")
        if scene.num_ports != 1:
            raise ValueError(f"Twin: the twin holds one port, got SceneConfig.num_ports = {scene.num_ports}")
        if abs(scene.timestep_s - 1.0 / PHYSICS_RATE_HZ) > 1e-12:
            raise ValueError(f"Twin: SceneConfig.timestep_s must be {1.0 / PHYSICS_RATE_HZ} s (1 kHz), got {scene.timestep_s}")
        self._mujoco = mujoco
        self.scene = scene
        self.sensor_model = sensor
        self.workspace_margin_m = tuple(float(v) for v in workspace_margin_m)
        self.max_lag_s = float(max_lag_s)
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(sensor.seed)
        self._bias = np.asarray(sensor.bias)
        self._noise = np.asarray(sensor.noise_std)
        self._thread: Optional[threading.Thread] = None
        self._stopping = threading.Event()
        self._realtime_origin_s = 0.0  # monotonic time at simulated time 0 of the real-time run
        self._stamp_s = 0.0  # clock time of the latest physics step (sim time, or monotonic in real time)
        self._model_key = None
        self.reset(task)

    # --- task ---------------------------------------------------------------------------------------------

    def reset(self, task: Optional[TwinTask] = None) -> None:
        """Load `task` (or the current one): the port where it truly is, the tip at the task's start pose,
        servo targets on it, safety mode Normal, physics time 0 (real time keeps running from now)."""
        mujoco = self._mujoco
        with self._lock:
            task = self.task if task is None else task
            if task.scene.pins != self.scene.pins:
                raise ValueError(f"Twin.reset: task {task.task!r} needs another scene than this twin's")
            key = (task.clearance_m, task.chamfer_m, task.hole_depth_m, task.material, task.interference_m)
            if key != self._model_key:
                self.model = compile_scene(self.scene, clearance_m=task.clearance_m, hole_depth_m=task.hole_depth_m,
                                           chamfer_m=task.chamfer_m, material=MATERIALS[task.material],
                                           interference_m=task.interference_m)
                self.data = mujoco.MjData(self.model)
                name = functools.partial(mujoco.mj_name2id, self.model)
                self._tip = name(mujoco.mjtObj.mjOBJ_SITE, "tip")
                self._force_adr = int(self.model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "wrist_force")])
                self._torque_adr = int(self.model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "wrist_torque")])
                self._model_key = key
            self.task = task
            mujoco.mj_resetData(self.model, self.data)
            self.data.mocap_pos[:] = task.port_position_m  # the one port, and the collider on it (envs.scene)
            joints = pose_to_joints(task.start_pose())
            self.data.qpos[:6] = joints
            self.data.ctrl[:6] = joints
            mujoco.mj_forward(self.model, self.data)
            port = np.asarray(task.port_position_m)
            low, high = self.workspace_margin_m
            reach = task.reference.insertion_depth_m + task.reference.push_depth_m + 0.01  # the INSERT goal's depth
            self.workspace_low = port - np.array([high, high, max(0.5 * low, reach)])  # never deep into the fixture
            self.workspace_high = port + np.array([high, high, high])
            self._safety_mode = SAFETY_NORMAL
            self._targets = deque(maxlen=200_000)
            self._stops = 0
            self._steps_at_reset = 0
            if self.running:
                self._realtime_origin_s = time.monotonic()
                self._stamp_s = self._realtime_origin_s
            else:
                self._stamp_s = 0.0

    # --- time ---------------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time since the last reset."""
        with self._lock:
            return float(self.data.time)

    def clock(self) -> float:
        """The clock samples are stamped with: simulated time in lock-step, `time.monotonic` in real time."""
        if self.running:
            return time.monotonic()
        return self.time_s

    def step(self, count: int = 1) -> None:
        """Lock-step: advance physics by `count` 1 kHz steps (refused while the real-time thread runs)."""
        if self.running:
            raise RuntimeError("Twin.step: the real-time thread owns the clock; stop_realtime() first")
        with self._lock:
            for _ in range(count):
                self._mujoco.mj_step(self.model, self.data)
            self._stamp_s = float(self.data.time)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start_realtime(self) -> None:
        """Step physics in a thread, level with `time.monotonic()` (from now on, sim time 0 = now)."""
        if self.running:
            raise RuntimeError("Twin.start_realtime: already running")
        with self._lock:
            self._realtime_origin_s = time.monotonic() - float(self.data.time)
            self._stamp_s = time.monotonic()
        self._stopping.clear()
        self._thread = threading.Thread(target=self._realtime_loop, name="twin-physics", daemon=True)
        self._thread.start()

    def stop_realtime(self) -> None:
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join(timeout=2.0)
        self._thread = None

    def _realtime_loop(self) -> None:
        dt = self.model.opt.timestep
        while not self._stopping.is_set():
            now = time.monotonic()
            with self._lock:
                behind = (now - self._realtime_origin_s) - float(self.data.time)
                if behind > self.max_lag_s:  # starved (a loaded machine): slow down rather than race
                    self._realtime_origin_s += behind - dt
                    behind = dt
                steps = int(behind / dt)
                for _ in range(steps):
                    self._mujoco.mj_step(self.model, self.data)
                if steps:
                    self._stamp_s = now
                due = self._realtime_origin_s + float(self.data.time) + dt
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(min(pause, 0.0005))

    # --- the arm ------------------------------------------------------------------------------------------

    def tcp_pose(self) -> np.ndarray:
        """The tip site's pose in the world: (x, y, z, rotation vector)."""
        with self._lock:
            position = np.array(self.data.site_xpos[self._tip])
            rotation = np.array(self.data.site_xmat[self._tip]).reshape(3, 3)
        return np.concatenate([position, matrix_to_rotvec(rotation)])

    def command(self, pose) -> Optional[str]:
        """Take a servo target; None if taken, else why the arm protective-stopped instead (not finite, out
        of the workspace box). In a stop the target is refused and the arm holds."""
        target = np.array(pose, dtype=np.float64, copy=True)
        with self._lock:
            self._targets.append(target)
            if self._safety_mode != SAFETY_NORMAL:
                return f"safety mode {SAFETY_MODE_NAMES.get(self._safety_mode, self._safety_mode)}"
            if not finite_vector(target, 6):
                reason = "target is not 6 finite numbers"
            elif np.any(target[:3] < self.workspace_low) or np.any(target[:3] > self.workspace_high):
                reason = f"target position {target[:3].round(4).tolist()} outside the twin's workspace box"
            elif np.linalg.norm(target[3:]) > 0.8:
                reason = f"target tilt {np.linalg.norm(target[3:]):.3f} rad beyond 0.8 rad"
            else:
                self.data.ctrl[:6] = pose_to_joints(target)
                return None
            self._protective_stop_locked()
            return reason

    def hold(self) -> None:
        """stopMove: servo targets become the joints' current positions."""
        with self._lock:
            self._stops += 1
            self.data.ctrl[:6] = self.data.qpos[:6]

    def _protective_stop_locked(self) -> None:
        self._safety_mode = SAFETY_PROTECTIVE_STOP
        self.data.ctrl[:6] = self.data.qpos[:6]

    @property
    def safety_mode(self) -> int:
        with self._lock:
            return self._safety_mode

    def set_safety_mode(self, mode: int) -> None:
        with self._lock:
            self._safety_mode = int(mode)
            if self._safety_mode != SAFETY_NORMAL:
                self.data.ctrl[:6] = self.data.qpos[:6]

    @property
    def targets(self) -> list:
        """Every servo target the arm was handed since the last reset (a test proves what reached it)."""
        with self._lock:
            return [target.copy() for target in self._targets]

    @property
    def stops(self) -> int:
        with self._lock:
            return self._stops

    # --- the sensor and the truth -------------------------------------------------------------------------

    def contact_free_reading(self) -> np.ndarray:
        """The flange reading without bias and noise (N, N m, sensor frame): load on the tool."""
        with self._lock:
            data = self.data.sensordata
            return -np.concatenate([data[self._force_adr:self._force_adr + 3],
                                    data[self._torque_adr:self._torque_adr + 3]])

    def sensor_reading(self) -> np.ndarray:
        """What the flange sensor reads now: load on the tool (contact + the connector's weight) in the
        sensor frame, plus bias and noise, in N and N m."""
        noise = self._rng.standard_normal(6) * self._noise
        return self.contact_free_reading() + self._bias + noise

    def sensor_sample(self) -> Tuple[np.ndarray, float]:
        """(reading, stamp): the stamp is the clock time of the physics step the reading comes from."""
        with self._lock:
            reading = self.sensor_reading()
            return reading, self._stamp_s

    def insertion_state(self) -> Tuple[float, float]:
        """(depth of the tip below the true port mouth, lateral distance from the true port axis), in m."""
        with self._lock:
            tip = np.array(self.data.site_xpos[self._tip])
        port = np.asarray(self.task.port_position_m)
        return float(port[2] - tip[2]), float(np.hypot(*(tip[:2] - port[:2])))

    def kinematics(self) -> dict:
        """What a camera sees of the twin now, copied under the lock: every geom's world position (G, 3) and
        rotation (G, 3, 3), the tip's (the TCP's) position and rotation, and the clock stamp of that state."""
        with self._lock:
            return {"geom_xpos": np.array(self.data.geom_xpos),
                    "geom_xmat": np.array(self.data.geom_xmat).reshape(-1, 3, 3),
                    "tip_xpos": np.array(self.data.site_xpos[self._tip]),
                    "tip_xmat": np.array(self.data.site_xmat[self._tip]).reshape(3, 3), "stamp_s": self._stamp_s}

    @property
    def sensor_offset_in_tcp_m(self) -> np.ndarray:
        """Where the sensor origin (wrist site) sits in the TCP frame."""
        return np.array([0.0, 0.0, self.scene.peg_length_m])


# --------------------------------------------------------------------------------------- Robot (in-process)

class TwinRobot:
    """`hardware.interfaces.Robot` on a `Twin`, in-process. Outcomes mirror the AUBO driver's mapping: not in
    servo mode -> HOLD, a target the arm refuses (protective stop) -> STOP, a safety mode that does not
    servo -> STOP. Nothing is sent after a STOP until `enter_servo` succeeds."""

    def __init__(self, twin: Twin, *, clock=None):
        self.twin = twin
        self._clock = clock or twin.clock
        self._connected = False
        self._servo = False

    def connect(self) -> None:
        self._connected = True

    def enter_servo(self) -> CommandOutcome:
        if not self._connected:
            return CommandOutcome(CommandStatus.STOP, 0, "not connected")
        mode = self.twin.safety_mode
        if mode != SAFETY_NORMAL:
            return CommandOutcome(CommandStatus.STOP, 0, f"safety mode {SAFETY_MODE_NAMES.get(mode, mode)}")
        self._servo = True
        return CommandOutcome(CommandStatus.OK, 0, "servo mode on")

    def leave_servo(self) -> CommandOutcome:
        self._servo = False
        return CommandOutcome(CommandStatus.OK, 0, "servo mode off")

    @property
    def in_servo(self) -> bool:
        return self._servo

    def tcp_pose(self) -> Optional[PoseSample]:
        if not self._connected:
            return None
        return PoseSample(pose=self.twin.tcp_pose(), velocity=np.zeros(6), stamp_s=self._clock())

    def servo_cartesian(self, pose: np.ndarray) -> CommandOutcome:
        if not self._connected:
            return CommandOutcome(CommandStatus.STOP, 0, "not connected")
        if not self._servo:
            return CommandOutcome(CommandStatus.HOLD, -13, "not in servo mode")
        refusal = self.twin.command(pose)
        if refusal is not None:
            self._servo = False
            return CommandOutcome(CommandStatus.STOP, 0, f"protective stop: {refusal}")
        return CommandOutcome(CommandStatus.OK, 0, "accepted")

    def stop(self) -> CommandOutcome:
        self.twin.hold()
        self._servo = False
        return CommandOutcome(CommandStatus.OK, 0, "stopped")

    def close(self) -> None:
        self._servo = False
        self._connected = False


# ---------------------------------------------------------------------------------------- ForceTorqueSensor

class TwinSensor:
    """`hardware.interfaces.ForceTorqueSensor` on a `Twin`, in-process: `latest()` is the reading of the
    newest physics step with that step's stamp (so a twin that stops stepping goes stale, as a real
    sensor would). `counters()` has the driver's keys; nothing is ever corrupt or dropped here."""

    def __init__(self, twin: Twin):
        self.twin = twin
        self._running = False
        self._sequence = 0
        self._last_stamp = None
        self._last = None

    def start(self) -> None:
        self._running = True

    def stop(self) -> None:
        self._running = False

    def latest(self) -> Optional[WrenchSample]:
        if not self._running:
            return self._last
        reading, stamp_s = self.twin.sensor_sample()
        if stamp_s != self._last_stamp or self._last is None:
            self._sequence += 1
            self._last_stamp = stamp_s
            reading.flags.writeable = False
            self._last = WrenchSample(wrench=reading, stamp_s=stamp_s, sequence=self._sequence)
        return self._last

    def counters(self) -> dict:
        return {"frames": self._sequence, "corrupt": 0, "resyncs": 0, "dropped": 0}


# ------------------------------------------------------------------------------- ControllerBackend (child)

class TwinBackend:
    """`ControllerBackend` for `hardware.aubo_emulator.EmulatorProcess`, built in its child process.

    Owns a `Twin` stepped in real time and, unless `ft_emulator` is False, an `FTEmulator` streaming the
    twin's flange reading as KWR75B frames (with `ft_faults` planted) on 127.0.0.1: its URL is `ft_url`.
    Everything is picklable plain data, so `functools.partial(TwinBackend, task=..., ...)` is a factory.
    The parent reaches the extras through `EmulatorProcess.call_backend`: `reset_task(dict)`, `ft_url`,
    `targets`, `stops`, `insertion_state`, `set_safety_mode`, `ft_stats`.
    """

    def __init__(self, task: Optional[Mapping] = None, *, sensor: Optional[Mapping] = None, ft_emulator: bool = True,
                 ft_faults=None, ft_rate_hz: float = 1000.0, switch_interval_s: float = 0.0005):
        # The child's threads (physics, F/T frames, one per SDK connection) share one GIL: hand it over within
        # 0.5 ms rather than CPython's 5 ms, or a reply waits behind a physics slice for a whole loop period.
        sys.setswitchinterval(switch_interval_s)
        self.twin = Twin(TwinTask.from_dict(task or {}), sensor=SensorModel(**(sensor or {})))
        self.twin.start_realtime()
        self._ft = None
        if ft_emulator:
            from hardware.ft_emulator import FaultPlan, FTEmulator

            self._ft = FTEmulator(self.twin.sensor_reading, rate_hz=ft_rate_hz,
                                  faults=ft_faults if ft_faults is not None else FaultPlan()).start()

    # ControllerBackend
    def tcp_pose(self) -> np.ndarray:
        return self.twin.tcp_pose()

    def servo_cartesian(self, pose: np.ndarray) -> None:
        self.twin.command(pose)  # a refused target protective-stops the twin; the emulator reports the mode

    def stop(self) -> None:
        self.twin.hold()

    def safety_mode(self) -> int:
        return self.twin.safety_mode

    # extras for the parent
    @property
    def ft_url(self) -> Optional[str]:
        return None if self._ft is None else self._ft.url

    def ft_stats(self) -> dict:
        return {} if self._ft is None else self._ft.stats()

    def reset_task(self, task: Mapping) -> None:
        self.twin.reset(TwinTask.from_dict(task))

    def set_safety_mode(self, mode: int) -> None:
        self.twin.set_safety_mode(mode)

    @property
    def targets(self) -> list:
        return self.twin.targets

    @property
    def stops(self) -> int:
        return self.twin.stops

    def insertion_state(self) -> Tuple[float, float]:
        return self.twin.insertion_state()

    def close(self) -> None:
        if self._ft is not None:
            self._ft.close()
        self.twin.stop_realtime()
