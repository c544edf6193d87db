"""A loopback AUBO controller that answers the vendor SDK's own `pyaubo_sdk.RpcClient`, backed by a twin.

Owns the wire protocol as observed from pyaubo-sdk 0.24.1 (below), the controller-side state the SDK
expects (servo mode on/off, a latched safety stop), deterministic fault injection, and `KinematicBackend`,
a rate-limited point TCP in a workspace box so that the driver can be tested with nothing else. The MuJoCo
twin plugs in through the four-method `ControllerBackend` protocol. Poses cross that protocol in our
convention (x, y, z, rotation vector); the emulator converts to AUBO's roll-pitch-yaw on the wire. It does
not import `pyaubo_sdk` (only the client side needs it) and listens on 127.0.0.1 only.

`AuboEmulator` is the threaded server itself. The SDK client cannot talk to it from the same Python
process: pyaubo_sdk holds the GIL for the whole of a blocking call (measured: a Python thread ticking
every 1 ms got 1 tick during a 300 ms connect(), and the emulator never saw the request, so every call
timed out). So a client in Python uses `EmulatorProcess`, which runs an `AuboEmulator` in a spawned child
process around a backend built there from a picklable factory, and forwards fault scheduling and
inspection over a pipe.

Wire protocol, as observed by logging what the real client sends and what it accepts:

* Frame, both directions: b"SOF", one byte 0x01, a 4-byte big-endian payload length, the payload.
  First request seen: b'SOF\\x01\\x00\\x00\\x00Y{"id":"ojrmalb6-5u8M-pMqW","jsonrpc":"2.0",
  "method":"SystemInfo.getInterfaceVersionCode"}' (0x59 = 89 = payload length).
* Requests are JSON-RPC 2.0 with a random string id and *named* params (the vendor docs show positional
  ones; this client never sends them): "rob1.MotionControl.servoCartesian" with {"a","gain",
  "lookahead_time","pose","t","v"}, "rob1.MotionControl.setServoMode" {"enable"},
  "rob1.MotionControl.stopMove" {"all_tasks","quick"}, "rob1.MotionControl.isServoModeEnabled",
  "rob1.RobotState.getTcpPose", "rob1.RobotState.getSafetyModeType". Non-finite floats go out as null.
* Replies: {"id": <request id>, "jsonrpc": "2.0", "result": ...}; the client matches by id and drops a
  reply whose id it is not waiting for ("JsonRPC id unmatch" in its debug log) if that reply arrives on its
  own. It handles only one frame per socket read: with two frames in one read it checks the id of the
  first and takes the result of the last (stale + fresh: the fresh reply is lost and the request times
  out; fresh + other: the request returns the other frame's result). A late reply that waits in the socket
  while the client is idle therefore coalesces with the next reply and costs that request a timeout.
  An {"error": {"code", "message"}} reply raises AuboException("<method>-<code>: <message>"); a result of
  the wrong JSON type raises AuboException with the json type_error. Enums must be sent by *name*:
  getSafetyModeType answered 5 reads as Undefined, "ProtectiveStop" reads as ProtectiveStop.
* connect() sends SystemInfo.getInterfaceVersionCode and logs the answer as major.minor.patch with
  code = major*1e6 + minor*1e3 + patch (24 logs 0.0.24, 2400 logs 0.2.400; 24000 logs 0.24.0, the SDK's own
  version, which we answer). No version mismatch was ever refused. Without an answer connect returns -7 (-AUBO_NO_ACCESS).
* login(user, password) sends the text payload "__login__\\n<user>\\n<hex digest>\\n0.24.0\\n" (no id),
  then getRobotNames (must be a list) and getAxisNames. What the controller answers to the login text
  could NOT be established: every framed reply tried (JSON result 0, JSON result -1, a JSON error, bare
  "0", "__login__\\n0\\n") logs "JsonRPC reply parse error" and login still returns 0 with hasLogined()
  True; with no reply login raises "RPC request timeout.". So the client accepts any framed reply and
  we send {"id": null, "jsonrpc": "2.0", "result": 0}; a real controller's refusal of bad credentials is
  not reproduced (the digest's algorithm is unknown, so the emulator cannot check a password).
* Timeouts: the default request timeout is 10 ms (setRequestTimeout takes whole ms); a request without a
  reply raises AuboException("RPC request timeout."). When the server closes the socket, the pending
  request still waits for its timeout, then hasConnected() is False and later calls raise
  "RPC client has not connected". The "about 1 s wait after connecting" seen elsewhere was not observed
  here: connect plus login took 1-2 ms against this emulator.

Fault injection is a per-method FIFO: `schedule("MotionControl.servoCartesian", None, ReturnCode(2))` makes
the next call answer normally and the one after answer 2 (AUBO_QUEUE_FULL), whatever the timing.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import socket
import struct
import threading
from collections import deque
from typing import Callable, Optional, Protocol, Union, runtime_checkable

import numpy as np

from hardware.aubo import (SAFETY_MODE_NAMES, SAFETY_MODES_THAT_SERVO, SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP,
                           matrix_to_rotvec, pose_from_aubo, pose_to_aubo, rotvec_to_matrix)

FRAME_START = b"SOF"
FRAME_HEADER = struct.Struct(">3sBI")  # b"SOF", type byte (0x01 seen), payload length
INTERFACE_VERSION_CODE = 24000  # 0.24.0, the SDK's own interface version
MAX_PAYLOAD_BYTES = 1 << 20

AUBO_BAD_STATE = 1
AUBO_INVL_ARGUMENT = -5
AUBO_REQUEST_IGNORE = -13


@runtime_checkable
class ControllerBackend(Protocol):
    """What the emulator needs from the arm it stands for (the kinematic stand-in or the MuJoCo twin)."""

    def tcp_pose(self) -> np.ndarray:
        """(6,) x, y, z [m], rotation vector [rad], base frame."""
        ...

    def servo_cartesian(self, pose: np.ndarray) -> None:
        """Take one servo target (same convention); called only in servo mode and a servo-able safety mode."""
        ...

    def stop(self) -> None:
        """stopMove: stop moving now."""
        ...

    def safety_mode(self) -> int:
        """The arm's own safety mode, a pyaubo_sdk.SafetyModeType value (1 Normal, 5 ProtectiveStop, ...)."""
        ...


# ---- faults ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ReturnCode:
    """Answer this result instead of doing the call (the backend is not touched)."""

    code: int


@dataclasses.dataclass(frozen=True)
class DelayedReply:
    """Do the call, but send the reply `delay_s` later (from a timer, so later requests are still served)."""

    delay_s: float


@dataclasses.dataclass(frozen=True)
class DropConnection:
    """Close the client's socket without answering."""


@dataclasses.dataclass(frozen=True)
class SafetyStop:
    """The controller latches `mode` (a protective stop by default) and stops the arm, then serves the call."""

    mode: int = SAFETY_PROTECTIVE_STOP


Fault = Union[None, ReturnCode, DelayedReply, DropConnection, SafetyStop]  # None: answer normally


# ---- the kinematic stand-in -----------------------------------------------------------------------------


class KinematicBackend:
    """A point TCP that moves toward each servo target by at most `max_step_m` / `max_step_rad` per target.

    A target outside its workspace box or not finite puts it in ProtectiveStop without moving, as a
    controller's safety limits would. It records every target it is given, so a test can prove what reached it.
    """

    def __init__(self, pose, *, workspace_low, workspace_high, max_step_m: float = 0.01,
                 max_step_rad: float = 0.05):
        self.workspace_low = np.asarray(workspace_low, dtype=np.float64)
        self.workspace_high = np.asarray(workspace_high, dtype=np.float64)
        if self.workspace_low.shape != (3,) or self.workspace_high.shape != (3,) \
                or not np.all(self.workspace_low < self.workspace_high):
            raise ValueError("workspace_low and workspace_high must be (3,) with low < high on every axis")
        if not (max_step_m > 0 and max_step_rad > 0):
            raise ValueError(f"max_step_m and max_step_rad must be > 0, got {max_step_m}, {max_step_rad}")
        self.max_step_m = float(max_step_m)
        self.max_step_rad = float(max_step_rad)
        self._lock = threading.Lock()
        self.reset(pose)

    def reset(self, pose, safety_mode: int = SAFETY_NORMAL) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be 6 finite numbers, got {pose!r}")
        with self._lock:
            self._position = pose[:3].copy()
            self._rotation = rotvec_to_matrix(pose[3:])
            self._safety_mode = int(safety_mode)
            self._targets: list = []
            self._stops = 0

    # ControllerBackend
    def tcp_pose(self) -> np.ndarray:
        with self._lock:
            return np.concatenate([self._position, matrix_to_rotvec(self._rotation)])

    def servo_cartesian(self, pose: np.ndarray) -> None:
        target = np.array(pose, dtype=np.float64)
        with self._lock:
            self._targets.append(target.copy())
            if target.shape != (6,) or not np.all(np.isfinite(target)) \
                    or np.any(target[:3] < self.workspace_low) or np.any(target[:3] > self.workspace_high):
                self._safety_mode = SAFETY_PROTECTIVE_STOP
                return
            step = target[:3] - self._position
            distance = float(np.linalg.norm(step))
            if distance > self.max_step_m:
                step *= self.max_step_m / distance
            self._position = self._position + step
            relative = matrix_to_rotvec(rotvec_to_matrix(target[3:]) @ self._rotation.T)
            angle = float(np.linalg.norm(relative))
            if angle > self.max_step_rad:
                relative *= self.max_step_rad / angle
            self._rotation = rotvec_to_matrix(relative) @ self._rotation

    def stop(self) -> None:
        with self._lock:
            self._stops += 1

    def safety_mode(self) -> int:
        with self._lock:
            return self._safety_mode

    # for tests and scenarios
    def set_safety_mode(self, mode: int) -> None:
        with self._lock:
            self._safety_mode = int(mode)

    @property
    def targets(self) -> list:
        with self._lock:
            return [target.copy() for target in self._targets]

    @property
    def stops(self) -> int:
        with self._lock:
            return self._stops


# ---- the emulator ---------------------------------------------------------------------------------------


class _ClosedConnection(Exception):
    pass


class AuboEmulator:
    """A threaded JSON-RPC server on 127.0.0.1 that the SDK's RpcClient can connect and log in to.

    Controller state it keeps: servo mode on/off and a latched safety mode (from `SafetyStop`); the safety
    mode it reports is the latched one if any, else the backend's.
    """

    def __init__(self, backend: ControllerBackend, *, port: int = 0, robot_name: str = "rob1"):
        self.backend = backend
        self.robot_name = robot_name
        self._listener = socket.create_server(("127.0.0.1", port))
        self._lock = threading.Lock()  # guards everything below, and serialises calls into the backend
        self._faults: dict = {}
        self._requests: list = []
        self._servo_mode = False
        self._latched_safety: Optional[int] = None
        self._connections: list = []
        self._timers: list = []
        self._logins: list = []
        self._closed = False
        self._accept_thread = threading.Thread(target=self._accept_loop, name="aubo-emulator-accept",
                                               daemon=True)
        self._accept_thread.start()

    # -- public -----------------------------------------------------------------------------------------

    @property
    def host(self) -> str:
        return self._listener.getsockname()[0]

    @property
    def port(self) -> int:
        return self._listener.getsockname()[1]

    def schedule(self, method: str, *faults: Fault) -> None:
        """Queue faults for the next calls of `method` ("MotionControl.servoCartesian", without robot name)."""
        with self._lock:
            self._faults.setdefault(method, deque()).extend(faults)

    def clear(self) -> None:
        """Drop queued faults, the safety latch and the request log; servo mode off."""
        with self._lock:
            self._faults.clear()
            self._latched_safety = None
            self._requests.clear()
            self._servo_mode = False

    def requests(self, method: Optional[str] = None) -> list:
        """(method, params) of every request served so far, robot name stripped; optionally of one method."""
        with self._lock:
            return [(m, p) for m, p in self._requests if method is None or m == method]

    @property
    def servo_mode(self) -> bool:
        with self._lock:
            return self._servo_mode

    @property
    def logins(self) -> list:
        """User names seen in login payloads."""
        with self._lock:
            return list(self._logins)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            timers, self._timers = self._timers, []
            connections, self._connections = self._connections, []
        for timer in timers:
            timer.cancel()
        self._listener.close()
        for connection in connections:
            _shut(connection)
        self._accept_thread.join(timeout=2.0)

    def __enter__(self) -> "AuboEmulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- sockets ----------------------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while True:
            try:
                connection, _ = self._listener.accept()
            except OSError:
                return  # listener closed
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                if self._closed:
                    _shut(connection)
                    return
                self._connections.append(connection)
            threading.Thread(target=self._serve, args=(connection, threading.Lock()),
                             name="aubo-emulator-connection", daemon=True).start()

    def _serve(self, connection: socket.socket, send_lock: threading.Lock) -> None:
        try:
            while True:
                frame_type, payload = _read_frame(connection)
                reply, delay_s = self._answer(connection, payload)
                if reply is None:
                    continue
                frame = FRAME_HEADER.pack(FRAME_START, frame_type, len(reply)) + reply
                if delay_s > 0.0:
                    timer = threading.Timer(delay_s, _send_quietly, (connection, send_lock, frame))
                    timer.daemon = True
                    with self._lock:
                        self._timers.append(timer)
                    timer.start()
                else:
                    with send_lock:
                        connection.sendall(frame)
        except (_ClosedConnection, OSError):
            pass
        finally:
            _shut(connection)
            with self._lock:
                if connection in self._connections:
                    self._connections.remove(connection)

    # -- protocol ---------------------------------------------------------------------------------------

    def _answer(self, connection: socket.socket, payload: bytes) -> tuple:
        """(reply payload or None, delay in s). Raises _ClosedConnection to drop the link."""
        if payload.startswith(b"__login__"):
            lines = payload.decode("utf-8", "replace").split("\n")
            with self._lock:
                self._logins.append(lines[1] if len(lines) > 1 else "")
            return _reply(None, result=0), 0.0
        try:
            request = json.loads(payload)
            request_id = request["id"]
            full_method = str(request["method"])
        except (ValueError, KeyError, TypeError):
            return _reply(None, error={"code": -32700, "message": "Parse error"}), 0.0
        params = request.get("params") or {}
        prefix = self.robot_name + "."
        method = full_method.removeprefix(prefix)
        with self._lock:
            self._requests.append((method, params))
            queue = self._faults.get(method)
            fault = queue.popleft() if queue else None
            if isinstance(fault, DropConnection):
                raise _ClosedConnection()
            if isinstance(fault, SafetyStop):
                self._latched_safety = fault.mode
                self.backend.stop()
            if isinstance(fault, ReturnCode):
                return _reply(request_id, result=fault.code), 0.0
            delay_s = fault.delay_s if isinstance(fault, DelayedReply) else 0.0
            try:
                result = self._dispatch(method, params)
            except KeyError:
                return _reply(request_id, error={"code": -32601, "message": "Method not found"}), delay_s
        return _reply(request_id, result=result), delay_s

    def _safety_mode(self) -> int:
        return self._latched_safety if self._latched_safety is not None else int(self.backend.safety_mode())

    def _dispatch(self, method: str, params: dict):
        """The controller's answer to one call; runs under self._lock. KeyError: no such method here."""
        if method == "SystemInfo.getInterfaceVersionCode":
            return INTERFACE_VERSION_CODE
        if method == "getRobotNames":
            return [self.robot_name]
        if method == "getAxisNames":
            return []
        if method == "RobotState.getTcpPose":
            return [float(value) for value in pose_to_aubo(self.backend.tcp_pose())]
        if method == "RobotState.getSafetyModeType":
            mode = self._safety_mode()
            return SAFETY_MODE_NAMES.get(mode, "Undefined")  # the client reads enums by name only
        if method == "MotionControl.isServoModeEnabled":
            return self._servo_mode
        if method == "MotionControl.setServoMode":
            self._servo_mode = bool(params.get("enable", False))
            return 0
        if method == "MotionControl.stopMove":
            self.backend.stop()
            return 0
        if method == "MotionControl.servoCartesian":
            return self._servo_cartesian(params)
        raise KeyError(method)

    def _servo_cartesian(self, params: dict) -> int:
        if not self._servo_mode:
            return AUBO_REQUEST_IGNORE
        if self._safety_mode() not in SAFETY_MODES_THAT_SERVO:
            return AUBO_BAD_STATE
        aubo_pose = params.get("pose")
        if not isinstance(aubo_pose, list) or len(aubo_pose) != 6 \
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in aubo_pose):
            return AUBO_INVL_ARGUMENT  # the client sends NaN and inf as null
        pose = pose_from_aubo(aubo_pose)
        if not np.all(np.isfinite(pose)):
            return AUBO_INVL_ARGUMENT
        self.backend.servo_cartesian(pose)
        return 0


def _reply(request_id, **body) -> bytes:
    return json.dumps({"id": request_id, "jsonrpc": "2.0", **body}).encode()


def _read_exactly(connection: socket.socket, count: int) -> bytes:
    chunks = bytearray()
    while len(chunks) < count:
        chunk = connection.recv(count - len(chunks))
        if not chunk:
            raise _ClosedConnection()
        chunks.extend(chunk)
    return bytes(chunks)


def _read_frame(connection: socket.socket) -> tuple:
    start, frame_type, length = FRAME_HEADER.unpack(_read_exactly(connection, FRAME_HEADER.size))
    if start != FRAME_START or length > MAX_PAYLOAD_BYTES:
        raise _ClosedConnection()  # out of step with the client: no way to find the next frame
    return frame_type, _read_exactly(connection, length)


def _send_quietly(connection: socket.socket, send_lock: threading.Lock, frame: bytes) -> None:
    try:
        with send_lock:
            connection.sendall(frame)
    except OSError:
        pass  # the client went away before the late reply


def _shut(connection: socket.socket) -> None:
    try:
        connection.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    connection.close()


# ---- the emulator in a child process --------------------------------------------------------------------


def _emulator_commands(emulator: AuboEmulator) -> dict:
    def call_backend(name: str, *args):
        member = getattr(emulator.backend, name)
        return member(*args) if callable(member) else member

    return {
        "schedule": emulator.schedule,
        "clear": emulator.clear,
        "requests": emulator.requests,
        "servo_mode": lambda: emulator.servo_mode,
        "logins": lambda: emulator.logins,
        "call_backend": call_backend,
    }


def _serve_in_child(pipe, backend_factory: Callable[[], ControllerBackend], port: int, robot_name: str) -> None:
    """The child process: build the backend, serve, answer control commands until told to close."""
    emulator = AuboEmulator(backend_factory(), port=port, robot_name=robot_name)
    commands = _emulator_commands(emulator)
    try:
        pipe.send(("ok", emulator.port))
        while True:
            name, args = pipe.recv()
            if name == "close":
                pipe.send(("ok", None))
                return
            try:
                pipe.send(("ok", commands[name](*args)))
            except Exception as error:  # noqa: BLE001 - reported to the parent, which raises it
                pipe.send(("error", f"{type(error).__name__}: {error}"))
    except EOFError:
        return  # the parent went away
    finally:
        emulator.close()


class EmulatorProcess:
    """An `AuboEmulator` in a spawned child process, for an SDK client in this process (see the docstring).

    `backend_factory` must be picklable (a class, or functools.partial of one); the backend lives in the
    child, so it is reached through `call_backend("targets")` / `call_backend("set_safety_mode", 5)`.
    """

    def __init__(self, backend_factory: Callable[[], ControllerBackend], *, port: int = 0,
                 robot_name: str = "rob1", reply_timeout_s: float = 20.0):
        context = multiprocessing.get_context("spawn")  # no fork: the parent may run SDK threads
        self._pipe, child_pipe = context.Pipe()
        self._reply_timeout_s = reply_timeout_s
        self._lock = threading.Lock()
        self._process = context.Process(target=_serve_in_child, args=(child_pipe, backend_factory, port, robot_name),
                                        name="aubo-emulator", daemon=True)
        self._process.start()
        child_pipe.close()
        self._port = self._receive()
        self.robot_name = robot_name

    @property
    def host(self) -> str:
        return "127.0.0.1"

    @property
    def port(self) -> int:
        return self._port

    def _receive(self):
        if not self._pipe.poll(self._reply_timeout_s):
            raise RuntimeError(f"AUBO emulator process gave no answer within {self._reply_timeout_s} s")
        status, value = self._pipe.recv()
        if status != "ok":
            raise RuntimeError(f"AUBO emulator process: {value}")
        return value

    def _command(self, name: str, *args):
        with self._lock:
            self._pipe.send((name, args))
            return self._receive()

    def schedule(self, method: str, *faults: Fault) -> None:
        self._command("schedule", method, *faults)

    def clear(self) -> None:
        self._command("clear")

    def requests(self, method: Optional[str] = None) -> list:
        return self._command("requests", method)

    @property
    def servo_mode(self) -> bool:
        return self._command("servo_mode")

    @property
    def logins(self) -> list:
        return self._command("logins")

    def call_backend(self, name: str, *args):
        """Call the backend's method `name` in the child (or read the attribute) and return the result."""
        return self._command("call_backend", name, *args)

    def close(self) -> None:
        if self._process.is_alive():
            try:
                self._command("close")
            except (RuntimeError, OSError, EOFError):
                pass
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5.0)
        self._pipe.close()

    def __enter__(self) -> "EmulatorProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
