"""The AUBO-i5 driver: `hardware.interfaces.Robot` on the vendor SDK `pyaubo-sdk` (ARCS JSON-RPC, port 30004).

Owns the one table that turns every AUBO return code and safety mode into a `CommandStatus`, the pose
conversion between our convention and AUBO's, the admission test of every Cartesian target (finite, inside
the workspace box) and the escalation of a run of failures to STOP. It must not import JAX, and it imports
`pyaubo_sdk` only inside `AuboRobot.connect`, so the rest of `hardware` (and the emulator) works without it.

Pose conventions. Ours is (x, y, z, rotation vector). AUBO's `getTcpPose`/`servoCartesian` pose is
(x, y, z, roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll): the vendor's own `Math.rpyToQuaternion`
example, rpy (0.611, 0.785, 0.960) -> quaternion (w, x, y, z) = (0.83472, 0.07804, 0.45189, 0.30486),
holds for that order and not for Rx Ry Rz (tests/test_aubo.py checks it).

Blocking. Every SDK call is a synchronous JSON-RPC round trip: it returns when the controller's reply
arrives or raises `AuboException("RPC request timeout.")` after the client's request timeout
(`RpcClient.setRequestTimeout`, whole milliseconds; the SDK default is 10 ms). `servoCartesian` itself
does not wait for motion (the controller queues the target), so on the control path (`tcp_pose`,
`servo_cartesian`) a call blocks at most `request_timeout_s`, rounded up to a whole ms: a tick that reads
the pose and sends a target blocks at most twice that. The SDK holds the GIL for the whole call, so every
other Python thread (the F/T reader, the recorder) is frozen as long: one more reason to keep it short.
`enter_servo`, `leave_servo` and `stop` run under the longer `command_timeout_s`; they are not per-tick
calls. A timeout is never retried inside the call: it answers RETRY and the loop sends the next sample. The
late reply is dropped by the SDK (replies carry the request id) when it arrives alone; when it lands in
one socket read with the next reply, the SDK loses that reply too (one more RETRY), or, if it lands right
behind it, returns the late result instead (see hardware.aubo_emulator). A result of the wrong type then
raises in the SDK and is STOP here; a wrong pose is at most one request old.

What the SDK tells us about a lost link: a request whose connection dropped times out, after which
`RpcClient.hasConnected()` is False and every later call raises "RPC client has not connected". Both are STOP.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import urllib.parse
from typing import Callable, Mapping, Optional

import numpy as np

from hardware.interfaces import Clock, CommandOutcome, CommandStatus, PoseSample, finite_vector

DEFAULT_PORT = 30004

# ---------------------------------------------------------------------------------------------------------
# The return-code table. Codes are those documented for MotionControl.servoCartesian in the ARCS SDK
# headers: positive codes come from the motion planner, negative ones from the interface layer (the SDK
# writes them as -AUBO_X). Anything not listed is STOP: an unknown answer is not a safe one.
# ---------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CodeMeaning:
    name: str  # the vendor's name, with a leading '-' for a negated code
    status: CommandStatus
    why: str


RETURN_CODES: Mapping[int, CodeMeaning] = {
    0: CodeMeaning("AUBO_OK", CommandStatus.OK, "accepted"),
    1: CodeMeaning("AUBO_BAD_STATE", CommandStatus.STOP, "safety mode is not Normal, ReducedMode or Recovery"),
    2: CodeMeaning("AUBO_QUEUE_FULL", CommandStatus.RETRY, "planning queue is full"),
    3: CodeMeaning("AUBO_BUSY", CommandStatus.RETRY, "previous instruction still executing"),
    -1: CodeMeaning("-AUBO_BAD_STATE", CommandStatus.STOP, "robot mode is not Running or the task ended"),
    -4: CodeMeaning("-AUBO_TIMEOUT", CommandStatus.RETRY, "controller-side call timeout"),
    -5: CodeMeaning("-AUBO_INVL_ARGUMENT", CommandStatus.HOLD, "target position or speed out of range"),
    -13: CodeMeaning("-AUBO_REQUEST_IGNORE", CommandStatus.HOLD, "not in servo mode"),
    -23: CodeMeaning("-AUBO_IK_NO_CONVERGE", CommandStatus.HOLD, "inverse kinematics did not converge"),
    -24: CodeMeaning("-AUBO_IK_OUT_OF_RANGE", CommandStatus.HOLD, "inverse kinematics beyond joint limits"),
    -25: CodeMeaning("-AUBO_IK_CONFIG_DISMATCH", CommandStatus.HOLD, "inverse kinematics configuration mismatch"),
    -26: CodeMeaning("-AUBO_IK_JACOBIAN_FAILED", CommandStatus.HOLD, "inverse kinematics Jacobian failed"),
    -27: CodeMeaning("-AUBO_IK_NO_SOLU", CommandStatus.HOLD, "no inverse kinematics solution fits"),
    -28: CodeMeaning("-AUBO_IK_UNKOWN_ERROR", CommandStatus.HOLD, "unknown inverse kinematics error"),
}

# pyaubo_sdk.SafetyModeType, by value. servoCartesian is accepted only in the first three (vendor docs).
SAFETY_MODE_NAMES: Mapping[int, str] = {
    0: "Undefined",
    1: "Normal",
    2: "ReducedMode",
    3: "Recovery",
    4: "Violation",
    5: "ProtectiveStop",
    6: "SafeguardStop",
    7: "SystemEmergencyStop",
    8: "RobotEmergencyStop",
    9: "Fault",
}
SAFETY_MODES_THAT_SERVO = frozenset({1, 2, 3})
SAFETY_NORMAL = 1
SAFETY_PROTECTIVE_STOP = 5

# RpcClient.connect's own results (negated AuboErrorCodes), for the message of a failed connect.
CONNECT_CODES: Mapping[int, str] = {
    0: "AUBO_OK",
    -7: "-AUBO_NO_ACCESS",
    -8: "-AUBO_CONN_REFUSED",
    -9: "-AUBO_CONN_RESET",
    -15: "-AUBO_VERSION_INCOMPAT",
}

RPC_TIMEOUT_TEXT = "RPC request timeout"  # the AuboException text of a request that got no reply in time


def code_outcome(code: int) -> CommandOutcome:
    """The outcome of one AUBO return code, from the table (unknown codes are STOP)."""
    meaning = RETURN_CODES.get(int(code))
    if meaning is None:
        return CommandOutcome(CommandStatus.STOP, int(code), f"unknown AUBO return code {int(code)}")
    return CommandOutcome(meaning.status, int(code), f"{meaning.name}: {meaning.why}")


def safety_mode_outcome(mode: int) -> CommandOutcome:
    """OK in a safety mode that accepts servo targets, STOP in any other (code 0: it is not a return code)."""
    name = SAFETY_MODE_NAMES.get(int(mode), f"unknown({int(mode)})")
    if int(mode) in SAFETY_MODES_THAT_SERVO:
        return CommandOutcome(CommandStatus.OK, 0, f"safety mode {name}")
    return CommandOutcome(CommandStatus.STOP, 0, f"safety mode {name}")


# ---------------------------------------------------------------------------------------------------------
# Rotations: rotation vector <-> matrix <-> AUBO roll-pitch-yaw. Plain numpy on (3,) / (3, 3) arrays.
# ---------------------------------------------------------------------------------------------------------


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Rodrigues' formula; the series form below 1e-8 rad keeps it exact near zero."""
    v = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    k = _skew(v)
    if angle < 1e-8:
        return np.eye(3) + k + 0.5 * (k @ k)
    return np.eye(3) + (math.sin(angle) / angle) * k + ((1.0 - math.cos(angle)) / angle**2) * (k @ k)


def matrix_to_rotvec(matrix) -> np.ndarray:
    """The rotation vector of angle in [0, pi]; near pi the axis comes from the symmetric part."""
    r = np.asarray(matrix, dtype=np.float64)
    vee = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # 2 sin(angle) axis
    cos_angle = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos_angle)
    if angle < 1e-6:
        return 0.5 * vee
    if angle < math.pi - 1e-3:
        return (angle / (2.0 * math.sin(angle))) * vee
    # (R + R^T)/2 - cos(angle) I = (1 - cos(angle)) axis axis^T: its largest column is the best-conditioned.
    outer = (0.5 * (r + r.T) - cos_angle * np.eye(3)) / (1.0 - cos_angle)
    column = int(np.argmax(np.diag(outer)))
    axis = outer[:, column] / math.sqrt(outer[column, column])
    if float(axis @ vee) < 0.0:
        axis = -axis
    return angle * axis


def rpy_to_matrix(rpy) -> np.ndarray:
    """AUBO's Euler convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    roll, pitch, yaw = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(matrix) -> np.ndarray:
    """Inverse of `rpy_to_matrix`, pitch in [-pi/2, pi/2]; at gimbal lock roll is set to 0."""
    r = np.asarray(matrix, dtype=np.float64)
    pitch = math.asin(float(np.clip(-r[2, 0], -1.0, 1.0)))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:  # cos(pitch) ~ 0: only yaw - roll (or yaw + roll) is defined
        return np.array([0.0, pitch, math.atan2(-r[0, 1], r[1, 1])])
    return np.array([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])


def pose_to_aubo(pose) -> np.ndarray:
    """Our (x, y, z, rotation vector) -> AUBO's (x, y, z, roll, pitch, yaw)."""
    p = np.asarray(pose, dtype=np.float64)
    return np.concatenate([p[:3], matrix_to_rpy(rotvec_to_matrix(p[3:]))])


def pose_from_aubo(aubo_pose) -> np.ndarray:
    """AUBO's (x, y, z, roll, pitch, yaw) -> our (x, y, z, rotation vector)."""
    p = np.asarray(aubo_pose, dtype=np.float64)
    return np.concatenate([p[:3], matrix_to_rotvec(rpy_to_matrix(p[3:]))])


# ---------------------------------------------------------------------------------------------------------
# Configuration, validated in one place.
# ---------------------------------------------------------------------------------------------------------


def _box_vector(name: str, value) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be 3 numbers (x, y, z) in m, got {value!r}") from error
    if array.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (x, y, z in m), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    return array


def _positive(name: str, value: float, *, minimum: float = 0.0) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= minimum:
        raise ValueError(f"{name} must be a finite number > {minimum}, got {value!r}")
    return float(value)


def _in_range(name: str, value: float, low: float, high: float) -> float:
    if not isinstance(value, (int, float)) or not (low <= value <= high):
        raise ValueError(f"{name} must lie in [{low}, {high}] (vendor range), got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class AuboConfig:
    """Everything the driver needs besides the client; `AuboRobot` builds and validates it."""

    host: str
    port: int
    user: str
    password: str
    workspace_low: np.ndarray  # (3,) m, TCP position lower bound in the base frame
    workspace_high: np.ndarray  # (3,) m
    robot_name: Optional[str]  # None: the controller's first robot
    request_timeout_s: float  # per control-path call
    command_timeout_s: float  # connect, login, enter/leave servo, stop
    servo_enter_timeout_s: float  # how long enter_servo waits for isServoModeEnabled
    servo_time_s: float  # servoCartesian 't': the interval between targets
    lookahead_time_s: float  # servoCartesian 'lookahead_time'
    gain: float  # servoCartesian 'gain'
    max_consecutive_failures: int  # a longer run of RETRY/HOLD becomes STOP


def make_config(host: str, port: int = DEFAULT_PORT, *, user: str = "aubo", password: str = "123456",
                workspace_low, workspace_high, robot_name: Optional[str] = None,
                request_timeout_s: float = 0.002, command_timeout_s: float = 0.5,
                servo_enter_timeout_s: float = 1.0, servo_time_s: float = 0.004,
                lookahead_time_s: float = 0.03, gain: float = 100.0,
                max_consecutive_failures: int = 25) -> AuboConfig:
    """Validate the driver's settings; each error names the field and its limit."""
    if not isinstance(host, str) or not host:
        raise ValueError(f"host must be a non-empty string, got {host!r}")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"port must be an integer in [1, 65535], got {port!r}")
    if not isinstance(user, str) or not user:
        raise ValueError(f"user must be a non-empty string, got {user!r}")
    if not isinstance(password, str):
        raise ValueError("password must be a string")
    low = _box_vector("workspace_low", workspace_low)
    high = _box_vector("workspace_high", workspace_high)
    for axis, name in enumerate("xyz"):
        if not low[axis] < high[axis]:
            raise ValueError(f"workspace_low[{axis}] ({name} = {low[axis]}) must be below "
                             f"workspace_high[{axis}] ({high[axis]})")
    if robot_name is not None and (not isinstance(robot_name, str) or not robot_name):
        raise ValueError(f"robot_name must be None or a non-empty string, got {robot_name!r}")
    if isinstance(max_consecutive_failures, bool) or not isinstance(max_consecutive_failures, int) \
            or max_consecutive_failures < 1:
        raise ValueError(f"max_consecutive_failures must be an integer >= 1, got {max_consecutive_failures!r}")
    low.setflags(write=False)
    high.setflags(write=False)
    return AuboConfig(
        host=host, port=port, user=user, password=password, workspace_low=low, workspace_high=high,
        robot_name=robot_name,
        # The SDK takes whole milliseconds, so anything below 1 ms cannot be asked for.
        request_timeout_s=_positive("request_timeout_s", request_timeout_s, minimum=0.000999),
        command_timeout_s=_positive("command_timeout_s", command_timeout_s, minimum=0.000999),
        servo_enter_timeout_s=_positive("servo_enter_timeout_s", servo_enter_timeout_s),
        servo_time_s=_positive("servo_time_s", servo_time_s),
        lookahead_time_s=_in_range("lookahead_time_s", lookahead_time_s, 0.03, 0.2),
        gain=_in_range("gain", gain, 100.0, 200.0),
        max_consecutive_failures=max_consecutive_failures,
    )


def _milliseconds(seconds: float) -> int:
    return max(1, math.ceil(seconds * 1000.0 - 1e-9))


def outside_box(position: np.ndarray, low: np.ndarray, high: np.ndarray) -> Optional[str]:
    """None if `position` is inside [low, high], else which bound it breaks."""
    for axis, name in enumerate("xyz"):
        if position[axis] < low[axis]:
            return f"{name} = {position[axis]:.4f} m below workspace_low {low[axis]:.4f} m"
        if position[axis] > high[axis]:
            return f"{name} = {position[axis]:.4f} m above workspace_high {high[axis]:.4f} m"
    return None


# ---------------------------------------------------------------------------------------------------------
# The driver.
# ---------------------------------------------------------------------------------------------------------


def _import_sdk():
    try:
        import pyaubo_sdk  # noqa: PLC0415 - optional dependency, only the real arm needs it
    except ImportError as error:
        raise ImportError("the AUBO driver needs the vendor SDK pyaubo-sdk: "
                          "pip install 'paco-jax[hardware]'") from error
    return pyaubo_sdk


class AuboRobot:
    """An AUBO arm in Cartesian servo mode through `pyaubo_sdk.RpcClient`.

    State the driver keeps (and why): the count of consecutive RETRY/HOLD outcomes, for escalation; a
    stopped latch, set by any STOP, so that no target is sent after a STOP until `enter_servo` succeeds.
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT, *, clock: Clock = time.monotonic, **settings):
        self.config = make_config(host, port, **settings)
        self._clock = clock
        self._client = None
        self._motion = None
        self._state = None
        self._lock = threading.Lock()  # one RPC at a time: stop() may come from another thread
        self._failures = 0
        self._stopped = True  # nothing is sent before enter_servo

    # -- connection -------------------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect, log in and find the robot; raises ConnectionError (naming the SDK's code) on failure."""
        config = self.config
        client = _import_sdk().RpcClient()
        try:
            self._motion, self._state = self._log_in(client)
        except ConnectionError:
            _disconnect_quietly(client)
            raise
        except Exception as error:  # noqa: BLE001 - AuboException during the handshake (timeout, bad reply)
            _disconnect_quietly(client)
            raise ConnectionError(f"AUBO handshake with {config.host}:{config.port} failed: {error}") from error
        self._client = client
        self._stopped = True
        self._failures = 0

    def _log_in(self, client) -> tuple:
        config = self.config
        client.setRequestTimeout(_milliseconds(config.command_timeout_s))
        code = client.connect(config.host, config.port)
        if code != 0 or not client.hasConnected():
            raise ConnectionError(f"AUBO connect to {config.host}:{config.port} failed: "
                                  f"{CONNECT_CODES.get(code, code)}")
        code = client.login(config.user, config.password)
        if code != 0 or not client.hasLogined():
            raise ConnectionError(f"AUBO login as {config.user!r} failed: code {code}")
        names = list(client.getRobotNames())
        name = config.robot_name or (names[0] if names else None)
        if name is None or name not in names:
            raise ConnectionError(f"AUBO robot {config.robot_name!r} not found; controller has {names}")
        robot = client.getRobotInterface(name)
        client.setRequestTimeout(_milliseconds(config.request_timeout_s))
        return robot.getMotionControl(), robot.getRobotState()

    def close(self) -> None:
        with self._lock:
            client, self._client = self._client, None
            self._stopped = True
            if client is not None:
                _disconnect_quietly(client)

    # -- servo mode -------------------------------------------------------------------------------------

    def enter_servo(self) -> CommandOutcome:
        """Check the safety mode, switch servo mode on and wait (bounded) until the controller reports it."""
        with self._lock:
            outcome = self._call(self._enter_servo, self.config.command_timeout_s)
            self._stopped = outcome.status != CommandStatus.OK
            self._failures = 0
            return outcome

    def _enter_servo(self) -> CommandOutcome:
        safety = safety_mode_outcome(int(self._state.getSafetyModeType()))
        if safety.status != CommandStatus.OK:
            return safety
        outcome = code_outcome(self._motion.setServoMode(True))
        if outcome.status != CommandStatus.OK:
            return outcome
        deadline = time.monotonic() + self.config.servo_enter_timeout_s
        while not self._motion.isServoModeEnabled():
            if time.monotonic() > deadline:
                return CommandOutcome(CommandStatus.STOP, 0, "servo mode not enabled within "
                                      f"{self.config.servo_enter_timeout_s} s")
            time.sleep(0.005)  # the controller switches in a few cycles; enter_servo runs before the loop
        return CommandOutcome(CommandStatus.OK, 0, "servo mode on")

    def leave_servo(self) -> CommandOutcome:
        with self._lock:
            self._stopped = True
            return self._call(lambda: code_outcome(self._motion.setServoMode(False)),
                              self.config.command_timeout_s)

    def stop(self) -> CommandOutcome:
        """stopMove (quick, all tasks), then servo mode off; always latches the driver stopped."""
        with self._lock:
            self._stopped = True
            stop_move = self._call(lambda: code_outcome(self._motion.stopMove(True, True)),
                                   self.config.command_timeout_s)
            leave = self._call(lambda: code_outcome(self._motion.setServoMode(False)),
                               self.config.command_timeout_s)
            return stop_move if stop_move.status >= leave.status else leave  # the worse of the two

    # -- control path -----------------------------------------------------------------------------------

    def tcp_pose(self) -> Optional[PoseSample]:
        """The TCP pose in our convention, stamped on arrival; None on any failure (the loop holds)."""
        with self._lock:
            if self._client is None:
                return None
            try:
                aubo_pose = self._state.getTcpPose()
            except Exception as error:  # noqa: BLE001 - AuboException: timeout or lost link
                self._note_exception(error)
                return None
            stamp_s = self._clock()
        if not finite_vector(aubo_pose, 6):
            return None
        # Velocity: getTcpSpeed would cost a second round trip per tick; the loop differences poses instead.
        return PoseSample(pose=pose_from_aubo(aubo_pose), velocity=np.zeros(6), stamp_s=stamp_s)

    def servo_cartesian(self, pose: np.ndarray) -> CommandOutcome:
        """Admit the target (finite, inside the box), send it with servoCartesian, map the reply."""
        with self._lock:
            if self._client is None:
                return CommandOutcome(CommandStatus.STOP, 0, "not connected")
            if self._stopped:
                return CommandOutcome(CommandStatus.STOP, 0, "stopped: enter_servo first")
            refusal = self._refusal(pose)
            outcome = refusal or self._call(lambda: self._send(np.asarray(pose, dtype=np.float64)),
                                            self.config.request_timeout_s)
            return self._escalate(outcome)

    def _refusal(self, pose) -> Optional[CommandOutcome]:
        if not finite_vector(pose, 6):
            return CommandOutcome(CommandStatus.HOLD, 0, "refused: target is not 6 finite numbers")
        breach = outside_box(np.asarray(pose, dtype=np.float64), self.config.workspace_low,
                             self.config.workspace_high)
        if breach is not None:
            return CommandOutcome(CommandStatus.HOLD, 0, f"refused: {breach}")
        return None

    def _send(self, pose: np.ndarray) -> CommandOutcome:
        config = self.config
        aubo_pose = [float(value) for value in pose_to_aubo(pose)]
        outcome = code_outcome(self._motion.servoCartesian(aubo_pose, 0.0, 0.0, config.servo_time_s,
                                                           config.lookahead_time_s, config.gain))
        if outcome.code == 1:  # AUBO_BAD_STATE: name the safety mode in the message (one extra call, once)
            try:
                safety = safety_mode_outcome(int(self._state.getSafetyModeType()))
                outcome = CommandOutcome(outcome.status, outcome.code, f"{outcome.message} ({safety.message})")
            except Exception:  # noqa: BLE001 - the STOP stands without the name
                pass
        return outcome

    def _escalate(self, outcome: CommandOutcome) -> CommandOutcome:
        if outcome.status == CommandStatus.OK:
            self._failures = 0
            return outcome
        if outcome.status in (CommandStatus.RETRY, CommandStatus.HOLD):
            self._failures += 1
            if self._failures <= self.config.max_consecutive_failures:
                return outcome
            outcome = CommandOutcome(CommandStatus.STOP, outcome.code,
                                     f"{self._failures} failures in a row (last: {outcome.message})")
        self._stopped = True
        return outcome

    # -- SDK call wrapper -------------------------------------------------------------------------------

    def _call(self, action: Callable[[], CommandOutcome], timeout_s: float) -> CommandOutcome:
        """Run one SDK action under `timeout_s`; an exception is RETRY for a timeout on a live link, else STOP."""
        if self._client is None:
            return CommandOutcome(CommandStatus.STOP, 0, "not connected")
        timeout_ms = _milliseconds(timeout_s)
        if timeout_ms != _milliseconds(self.config.request_timeout_s):
            self._client.setRequestTimeout(timeout_ms)
        try:
            return action()
        except Exception as error:  # noqa: BLE001 - AuboException (and anything else) becomes an outcome
            return self._note_exception(error)
        finally:
            if timeout_ms != _milliseconds(self.config.request_timeout_s):
                self._client.setRequestTimeout(_milliseconds(self.config.request_timeout_s))

    def _note_exception(self, error: Exception) -> CommandOutcome:
        text = str(error)
        connected = bool(self._client.hasConnected()) if self._client is not None else False
        if not connected:
            self._stopped = True
            return CommandOutcome(CommandStatus.STOP, 0, f"connection lost: {text}")
        if RPC_TIMEOUT_TEXT in text:
            return CommandOutcome(CommandStatus.RETRY, 0, f"no reply within the request timeout: {text}")
        self._stopped = True
        return CommandOutcome(CommandStatus.STOP, 0, f"SDK error: {type(error).__name__}: {text}")


def _disconnect_quietly(client) -> None:
    try:
        client.logout()
        client.disconnect()
    except Exception:  # noqa: BLE001 - closing a dead link must not raise; there is nothing left to do
        pass


def open_robot(url: str, **settings) -> AuboRobot:
    """An unconnected `AuboRobot` for `aubo://HOST[:PORT]` (port 30004 if left out); call `connect()`.

    `settings` go to `AuboRobot` (the workspace box is required there). Other schemes, the twin's
    included, are someone else's: this raises ValueError for them.
    """
    if not isinstance(url, str):
        raise ValueError(f"robot url must be a string like 'aubo://192.168.1.10:30004', got {url!r}")
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "aubo":
        raise ValueError(f"robot url {url!r}: scheme must be 'aubo' (aubo://HOST[:PORT]), got {parts.scheme!r}")
    if parts.username is not None or parts.password is not None:
        raise ValueError(f"robot url {url!r}: no user or password in the url; pass user= and password=")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"robot url {url!r}: only aubo://HOST[:PORT] is understood, no path or query")
    try:
        port = parts.port
    except ValueError as error:
        raise ValueError(f"robot url {url!r}: port must be an integer in [1, 65535]") from error
    if not parts.hostname:
        raise ValueError(f"robot url {url!r}: host is missing (aubo://HOST[:PORT])")
    if port == 0:
        raise ValueError(f"robot url {url!r}: port must be an integer in [1, 65535]")
    return AuboRobot(parts.hostname, DEFAULT_PORT if port is None else port, **settings)
