"""A loopback KWR75B: genuine frames from a wrench source, over TCP (or a pty), with planted faults.

Owns `FaultPlan` (which faults, how often or exactly when, from which seed), `FaultInjector` (the bytes a
frame becomes under a fault; pure given its seed) and `FTEmulator` (a server that behaves like the sensor:
silent until ``48 AA 0D 0A``, then one frame per period from `wrench_source`, silent again after
``43 AA 0D 0A``). The frames are encoded by `hardware.kwr75b.encode_frame`, so the driver under test parses
the real wire format. `wrench_source` returns the wrench in N and N m (the digital twin's sensor, or a
constant); the emulator converts it to the sensor's kg and kg m with the same scales the driver uses.

Fault kinds (per frame slot; `FaultPlan.rates` draws them, `FaultPlan.schedule` places them by index):

* ``drop``: the frame is not sent.
* ``corrupt``: the frame is sent with its trailer damaged (counted by the parser as corrupt framing).
  Damage inside the payload is not planted: without a checksum it is undetectable by design.
* ``short``: only the first 3..27 bytes of the frame are sent.
* ``shift``: one extra byte is inserted inside the payload (29 bytes: the trailer arrives one byte late).
* ``nan``: one payload value is NaN (framing intact).
* ``garbage``: 1..16 bytes of noise precede an intact frame (noise never holds 0x48, so it cannot fake a
  header and the parser's counts stay exact).
* ``stall``: no frame for `FaultPlan.stall_s` seconds; the slots in between are never sent (a frozen sensor).
* ``disconnect``: the link is closed at this slot (TCP: the server then waits for a new connection).

Frame slots are numbered from 0 over the emulator's life, across start/stop and reconnects, so a schedule
means the same thing in every run; with the same seed and source the byte stream is the same too (the
timing is real time, not simulated). No JAX here.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import select
import socket
import threading
import time
import tty
from typing import Callable, Dict, Mapping, Optional

import numpy as np

from hardware.kwr75b import FRAME_SIZE, STANDARD_GRAVITY_M_S2, START_COMMAND, STOP_COMMAND, encode_frame

FAULT_KINDS = ("drop", "corrupt", "short", "shift", "nan", "garbage", "stall", "disconnect")
_HEADER_BYTE = 0x48
_MAX_CATCH_UP_S = 0.1  # an emulator this far behind its schedule restarts it: the gap shows as dropped frames


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """Faults to plant: `rates[kind]` is a per-slot probability, `schedule[slot]` a kind at that slot."""

    rates: Mapping[str, float] = dataclasses.field(default_factory=dict)
    schedule: Mapping[int, str] = dataclasses.field(default_factory=dict)
    seed: int = 0
    stall_s: float = 0.5

    def __post_init__(self):
        for kind, rate in self.rates.items():
            if kind not in FAULT_KINDS:
                raise ValueError(f"FaultPlan.rates: unknown fault {kind!r}; known: {FAULT_KINDS}")
            if not (0.0 <= rate <= 1.0):
                raise ValueError(f"FaultPlan.rates[{kind!r}] must be in [0, 1], got {rate}")
        if sum(self.rates.values()) > 1.0:
            raise ValueError(f"FaultPlan.rates must sum to <= 1 (one fault per slot), got {sum(self.rates.values())}")
        for slot, kind in self.schedule.items():
            if not (isinstance(slot, int) and slot >= 0):
                raise ValueError(f"FaultPlan.schedule: slot must be an int >= 0, got {slot!r}")
            if kind not in FAULT_KINDS:
                raise ValueError(f"FaultPlan.schedule[{slot}]: unknown fault {kind!r}; known: {FAULT_KINDS}")
        if not (math.isfinite(self.stall_s) and self.stall_s > 0):
            raise ValueError(f"FaultPlan.stall_s must be finite and > 0, got {self.stall_s}")


class FaultInjector:
    """Decides each slot's fault and renders the frame's bytes under it, deterministically from the seed.

    One uniform draw per slot whatever the schedule says, so adding a scheduled fault does not shift the
    random ones that follow.
    """

    def __init__(self, plan: FaultPlan, byte_order: str = "<"):
        self.plan = plan
        self.byte_order = byte_order
        self._rng = np.random.default_rng(plan.seed)
        self._kinds = [kind for kind in FAULT_KINDS if plan.rates.get(kind, 0.0) > 0]
        self._cumulative = np.cumsum([plan.rates[kind] for kind in self._kinds])

    def fault_at(self, slot: int) -> Optional[str]:
        draw = self._rng.random()
        if slot in self.plan.schedule:
            return self.plan.schedule[slot]
        index = int(np.searchsorted(self._cumulative, draw, side="right"))
        return self._kinds[index] if index < len(self._kinds) else None

    def render(self, fault: Optional[str], wrench_kg) -> bytes:
        """The bytes one slot puts on the wire (b"" for drop, stall and disconnect)."""
        if fault in ("drop", "stall", "disconnect"):
            return b""
        values = np.array(wrench_kg, dtype=np.float64)
        if fault == "nan":
            values[self._rng.integers(6)] = np.nan
        frame = bytearray(encode_frame(values, self.byte_order))
        if fault == "corrupt":
            frame[FRAME_SIZE - 1 - self._rng.integers(2)] ^= int(self._rng.integers(1, 256))
        elif fault == "short":
            del frame[int(self._rng.integers(3, FRAME_SIZE)):]
        elif fault == "shift":
            frame.insert(int(self._rng.integers(2, FRAME_SIZE - 2)), int(self._rng.integers(256)))
        elif fault == "garbage":
            noise = self._rng.integers(0, 255, size=int(self._rng.integers(1, 17)))
            noise[noise >= _HEADER_BYTE] += 1  # 0..254 -> skip 0x48
            frame[:0] = bytes(noise.astype(np.uint8))
        return bytes(frame)


class _SocketLink:
    def __init__(self, connection: socket.socket):
        connection.settimeout(1.0)  # sendall; reads wait in select first
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._connection = connection

    def fileno(self) -> int:
        return self._connection.fileno()

    def recv(self) -> bytes:
        return self._connection.recv(4096)

    def send(self, data: bytes) -> None:
        self._connection.sendall(data)

    def close(self) -> None:
        self._connection.close()


class _PtyLink:
    """The master side of a pseudo-terminal: the driver opens the slave path as a serial port."""

    def __init__(self, master_fd: int):
        self._fd = master_fd

    def fileno(self) -> int:
        return self._fd

    def recv(self) -> bytes:
        return os.read(self._fd, 4096)

    def send(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def close(self) -> None:
        os.close(self._fd)


class FTEmulator:
    """A KWR75B on loopback. `start()` it, point the driver at `url`, `close()` it (or use `with`).

    link="tcp" (default) listens on `host`:`port` (port 0: the OS picks; `url` says which) and serves one
    connection at a time, accepting a new one after a disconnect. link="pty" opens a pseudo-terminal and
    `url` is ``serial:///dev/pts/N`` for the serial path (pyserial opens it like a port; the baud rate has
    no effect there); a disconnect closes the pty for good.

    Observation for tests (read any time): `stats()` (slots, intact frames sent, faults planted by kind, starts, stops,
    connections), the events `streaming`, `stall_started`, `disconnected`, and `error` (an exception the
    server thread died of, e.g. a bad `wrench_source`).
    """

    def __init__(self, wrench_source: Callable[[], np.ndarray], *, rate_hz: float = 1000.0,
                 faults: FaultPlan = FaultPlan(), byte_order: str = "<",
                 force_scale: float = STANDARD_GRAVITY_M_S2, torque_scale: float = STANDARD_GRAVITY_M_S2,
                 link: str = "tcp", host: str = "127.0.0.1", port: int = 0):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
        if link not in ("tcp", "pty"):
            raise ValueError(f"link must be 'tcp' or 'pty', got {link!r}")
        encode_frame(np.zeros(6), byte_order)  # validates byte_order now rather than in the thread
        self._source = wrench_source
        self._period_s = 1.0 / rate_hz
        self._injector = FaultInjector(faults, byte_order)
        self._stall_s = faults.stall_s
        self._to_frame_units = 1.0 / np.array([force_scale] * 3 + [torque_scale] * 3, dtype=np.float64)
        self._link_kind = link
        self._host, self._port = host, port
        self._listener: Optional[socket.socket] = None
        self._pty_fds: Optional[tuple] = None
        self._url: Optional[str] = None
        self._thread: Optional[threading.Thread] = None
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._slot = 0
        self._good_frames_sent = 0
        self._faults: Dict[str, int] = collections.Counter()
        self._starts = self._stops = self._connections = 0
        self.streaming = threading.Event()
        self.stall_started = threading.Event()
        self.disconnected = threading.Event()
        self.error: Optional[BaseException] = None

    @property
    def url(self) -> str:
        if self._url is None:
            raise RuntimeError("FTEmulator not started: call start() first")
        return self._url

    def stats(self) -> dict:
        with self._lock:
            return {"slots": self._slot, "good_frames_sent": self._good_frames_sent, "faults": dict(self._faults),
                    "starts": self._starts, "stops": self._stops, "connections": self._connections}

    def start(self) -> "FTEmulator":
        if self._thread is not None:
            raise RuntimeError("FTEmulator already started")
        if self._link_kind == "tcp":
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self._host, self._port))
            listener.listen(1)
            listener.settimeout(0.05)
            self._listener = listener
            host, port = listener.getsockname()[:2]
            self._url = f"tcp://{host}:{port}"
        else:
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no line editing: bytes pass untouched
            self._pty_fds = (master, slave)
            self._url = f"serial://{os.ttyname(slave)}"
        self._thread = threading.Thread(target=self._serve, name="ft-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        if self._pty_fds is not None:
            os.close(self._pty_fds[1])  # the master is closed by its link
            self._pty_fds = None

    def __enter__(self) -> "FTEmulator":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- server thread -----------------------------------------------------------------------------------

    def _serve(self) -> None:
        try:
            if self._link_kind == "pty":
                self._serve_link(_PtyLink(self._pty_fds[0]))
                return
            while not self._closing.is_set():
                try:
                    connection, _ = self._listener.accept()
                except socket.timeout:
                    continue
                with self._lock:
                    self._connections += 1
                self._serve_link(_SocketLink(connection))
        except BaseException as error:  # recorded for the test to see; the thread has nothing to return to
            self.error = error
        finally:
            self.streaming.clear()

    def _serve_link(self, link) -> None:
        commands = bytearray()
        next_due = None  # None: not streaming
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                wait = 0.05 if next_due is None else min(0.05, max(0.0, next_due - now))
                readable, _, _ = select.select([link], [], [], wait)
                if readable:
                    data = link.recv()
                    if not data:
                        return  # the driver closed the connection
                    commands += data
                    streaming = self._handle_commands(commands)
                    if streaming is True and next_due is None:
                        next_due = time.monotonic()
                    elif streaming is False:
                        next_due = None
                if next_due is not None:
                    next_due = self._send_due(link, next_due)
                    if next_due == -1.0:
                        return  # planted disconnect
        except OSError:
            return  # peer reset / pty gone: wait for the next connection
        finally:
            self.streaming.clear()
            link.close()

    def _handle_commands(self, commands: bytearray) -> Optional[bool]:
        """Consume every complete command in `commands`; the last start/stop seen decides (None: neither)."""
        decided = None
        while True:
            starts, stops = commands.find(START_COMMAND), commands.find(STOP_COMMAND)
            hits = [index for index in (starts, stops) if index >= 0]
            if not hits:
                del commands[:max(0, len(commands) - (len(START_COMMAND) - 1))]  # keep a possible partial one
                return decided
            first = min(hits)
            with self._lock:
                if first == starts:
                    self._starts += 1
                    decided = True
                else:
                    self._stops += 1
                    decided = False
            del commands[:first + len(START_COMMAND)]
            if decided:
                self.streaming.set()
            else:
                self.streaming.clear()

    def _send_due(self, link, next_due: float) -> float:
        """Send every slot that is due; return the next due time (-1.0 after a planted disconnect)."""
        now = time.monotonic()
        if now - next_due > _MAX_CATCH_UP_S:
            next_due = now
        while next_due <= now:
            with self._lock:
                slot = self._slot
                self._slot += 1
            fault = self._injector.fault_at(slot)
            if fault is not None:
                with self._lock:
                    self._faults[fault] += 1
            if fault == "disconnect":
                self.disconnected.set()
                return -1.0
            if fault == "stall":
                self.stall_started.set()
                return time.monotonic() + self._stall_s
            wrench_n = np.asarray(self._source(), dtype=np.float64)
            if wrench_n.shape != (6,):
                raise ValueError(f"wrench_source must return shape (6,) in N and N m, got {wrench_n.shape}")
            chunk = self._injector.render(fault, wrench_n * self._to_frame_units)
            if chunk:
                link.send(chunk)
            if fault in (None, "garbage"):  # an intact frame reached the wire
                with self._lock:
                    self._good_frames_sent += 1
            next_due += self._period_s
        return next_due
