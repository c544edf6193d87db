"""The KunWei KWR75B six-axis force/torque sensor: its frame codec, its two transports and its driver.

Owns the wire format (`encode_frame`, `decode_payload`, `FrameParser`), the byte links (`Transport`,
`SerialTransport`, `TcpTransport`), the drop estimate (`DropEstimator`), the background driver `KWR75B`
(a `hardware.interfaces.ForceTorqueSensor`) and `open_sensor(url)`. It removes no bias and no gravity:
`hardware.calibration` does, on any sensor's samples (this driver's or the twin's). No JAX here.

Protocol (what the code assumes, and where it comes from)
----------------------------------------------------------
* Link: RS-422 serial at 460800 baud, 8 data bits, no parity, 1 stop bit (8N1); or TCP, data port 8886 by
  default (the Ethernet variant). Both carry the same bytes.
* Commands, 4 bytes each: ``48 AA 0D 0A`` starts continuous output, ``43 AA 0D 0A`` stops it
  (``49 AA 0D 0A`` asks for one conversion; not used here).
* Data frame, 28 bytes: ``48 AA``, six IEEE-754 float32 (Fx, Fy, Fz in kg-force, Mx, My, Mz in kg-force m),
  ``0D 0A``. No sequence number, no checksum.
* Conversion: N = kg * 9.80665 and N m = kg m * 9.80665 (`force_scale`, `torque_scale`).

What was checked. The vendor manual itself ("KWR75-RS422.pdf", kept in the public repository
ian-chuang/kwr75_force_sensor_ros2) could not be read as text from here. Two independent third-party drivers
in that repository agree with the issue on the link (460800 8N1), the start command ``48 AA 0D 0A``, the
28-byte frame bracketed by ``48 AA`` / ``0D 0A``, the units (kg and kg m, printed as such) and the byte
order: the Python driver unpacks each value with ``struct`` format ``'<f'`` (little endian) and the C++
driver reinterprets the bytes in place on x86, which is little endian too. The stop command ``43 AA 0D 0A``
and the TCP port 8886 come from the issue and were not confirmed. Hence: little endian is the default and
big endian (`byte_order='>'`) is one argument away, and both scales are arguments, so a manual that says
otherwise changes a parameter, not the code.

Faults the parser survives, and how they are counted (`FrameParser.counters`)
------------------------------------------------------------------------------
* ``frames``: good frames delivered.
* ``corrupt``: frames that began with a header but were rejected, the sum of ``corrupt_framing`` (no trailer
  where a 28-byte frame ends: a short, shifted or damaged frame), ``corrupt_nonfinite`` (a NaN or inf in the
  payload; the loop must never see it) and ``corrupt_range`` (a finite value beyond `max_abs_value`, the
  usual result of a damaged exponent byte).
* ``resyncs``: times the stream lost frame alignment and bytes had to be skipped to find the next header
  (one per episode, however many bytes it takes); ``bytes_discarded``: those bytes.

A payload byte damaged with the framing intact cannot be detected (no checksum) unless it makes a value
non-finite or out of range; plausibility of a finite wrench is the governor's job.

Timing. Every sample is stamped with the driver's clock (default `time.monotonic`) when the read that
completed it returned; frames that arrive in one read share that stamp (the sensor sends no time of its
own, and inventing one would hide link delay from the loop's staleness check). ``dropped`` is an estimate,
see `DropEstimator`.
"""

from __future__ import annotations

import collections
import math
import socket
import struct
import threading
import time
import urllib.parse
from typing import Deque, List, Optional, Protocol

import numpy as np

from hardware.interfaces import Clock, WrenchSample

FRAME_HEADER = b"\x48\xaa"
FRAME_TRAILER = b"\x0d\x0a"
FRAME_SIZE = 28
PAYLOAD_SIZE = FRAME_SIZE - len(FRAME_HEADER) - len(FRAME_TRAILER)  # six float32
START_COMMAND = b"\x48\xaa\x0d\x0a"
STOP_COMMAND = b"\x43\xaa\x0d\x0a"

SERIAL_BAUDRATE = 460800
TCP_DATA_PORT = 8886
STANDARD_GRAVITY_M_S2 = 9.80665  # the kg-force to N factor
DEFAULT_MAX_ABS_VALUE = 1.0e4  # kg or kg m: far beyond any KWR75B range, well inside float32
DEFAULT_NOMINAL_PERIOD_S = 0.001  # 1 kHz output; set it to the rate the sensor is configured for
BYTE_ORDERS = ("<", ">")

_HEADER_0, _HEADER_1 = FRAME_HEADER
_TRAILER_0, _TRAILER_1 = FRAME_TRAILER


def _payload_struct(byte_order: str) -> struct.Struct:
    if byte_order not in BYTE_ORDERS:
        raise ValueError(f"byte_order must be '<' (little endian) or '>' (big endian), got {byte_order!r}")
    return struct.Struct(byte_order + "6f")


def encode_frame(wrench_kg, byte_order: str = "<") -> bytes:
    """One 28-byte data frame carrying `wrench_kg` (Fx, Fy, Fz [kg], Mx, My, Mz [kg m]) as float32.

    Non-finite values are encoded as they are (the emulator plants them on purpose); a value beyond the
    float32 range raises `ValueError`.
    """
    values = np.asarray(wrench_kg, dtype=np.float64)
    if values.shape != (6,):
        raise ValueError(f"wrench_kg must have shape (6,), got {values.shape}")
    try:
        payload = _payload_struct(byte_order).pack(*values.tolist())
    except OverflowError:
        raise ValueError(f"wrench_kg {values.tolist()} has a value beyond the float32 range (3.4e38)") from None
    return FRAME_HEADER + payload + FRAME_TRAILER


def decode_payload(payload: bytes, byte_order: str = "<") -> np.ndarray:
    """The six float32 of a 24-byte payload as float64 (kg and kg m), without any check."""
    if len(payload) != PAYLOAD_SIZE:
        raise ValueError(f"payload must be {PAYLOAD_SIZE} bytes, got {len(payload)}")
    return np.array(_payload_struct(byte_order).unpack(payload), dtype=np.float64)


class FrameParser:
    """Incremental KWR75B frame parser: bytes in, good frames out, every fault counted.

    `feed(data)` appends bytes (any chunking) and returns the frames completed so far as an (n, 6) float64
    array in frame units (kg, kg m). It keeps at most one partial frame between calls. The search is for the
    two-byte header; a header counts only if the two-byte trailer sits where a 28-byte frame ends, otherwise
    the header is skipped and the search resumes one header further (so a short frame costs that frame and
    not the one after it).
    """

    def __init__(self, byte_order: str = "<", max_abs_value: float = DEFAULT_MAX_ABS_VALUE):
        if not (math.isfinite(max_abs_value) and max_abs_value > 0):
            raise ValueError(f"max_abs_value must be finite and > 0, got {max_abs_value}")
        self.byte_order = byte_order
        self.max_abs_value = float(max_abs_value)
        self._payload = _payload_struct(byte_order)
        self._buffer = bytearray()
        self._aligned = True  # False from the first skipped byte until the next well-framed frame
        self.frames = 0
        self.corrupt_framing = 0
        self.corrupt_nonfinite = 0
        self.corrupt_range = 0
        self.resyncs = 0
        self.bytes_discarded = 0

    @property
    def corrupt(self) -> int:
        return self.corrupt_framing + self.corrupt_nonfinite + self.corrupt_range

    @property
    def frames_seen(self) -> int:
        """Frames the sensor is known to have sent: good ones plus rejected ones (for the drop estimate)."""
        return self.frames + self.corrupt

    def counters(self) -> dict:
        return {"frames": self.frames, "corrupt": self.corrupt, "corrupt_framing": self.corrupt_framing,
                "corrupt_nonfinite": self.corrupt_nonfinite, "corrupt_range": self.corrupt_range,
                "resyncs": self.resyncs, "bytes_discarded": self.bytes_discarded}

    def reset_stream(self) -> None:
        """Forget the partial frame (a new connection starts a new byte stream); the counters stay."""
        self._buffer.clear()
        self._aligned = True

    def _skip(self, count: int) -> None:
        if count > 0:
            self.bytes_discarded += count
            if self._aligned:
                self.resyncs += 1
                self._aligned = False

    def feed(self, data: bytes) -> np.ndarray:
        buffer = self._buffer
        buffer += data
        end = len(buffer)
        position = 0
        good = []
        unpack_from = self._payload.unpack_from
        limit = self.max_abs_value
        while end - position >= 2:
            if buffer[position] != _HEADER_0 or buffer[position + 1] != _HEADER_1:
                found = buffer.find(FRAME_HEADER, position)
                if found < 0:
                    keep = 1 if buffer[end - 1] == _HEADER_0 else 0  # maybe the first half of a header
                    self._skip(end - keep - position)
                    position = end - keep
                    break
                self._skip(found - position)
                position = found
            if end - position < FRAME_SIZE:
                break
            if buffer[position + FRAME_SIZE - 2] != _TRAILER_0 or buffer[position + FRAME_SIZE - 1] != _TRAILER_1:
                self.corrupt_framing += 1
                self._skip(len(FRAME_HEADER))
                position += len(FRAME_HEADER)
                continue
            self._aligned = True
            values = unpack_from(buffer, position + len(FRAME_HEADER))
            position += FRAME_SIZE
            if all(abs(value) <= limit for value in values):  # False for NaN as well as for inf
                good.append(values)
                self.frames += 1
            elif all(math.isfinite(value) for value in values):
                self.corrupt_range += 1
            else:
                self.corrupt_nonfinite += 1
        del buffer[:position]
        if not good:
            return np.empty((0, 6), dtype=np.float64)
        return np.array(good, dtype=np.float64)


class DropEstimator:
    """Estimated frames lost in transit, for a sensor that numbers none of its frames.

    The KWR75B sends at a fixed nominal period and carries no sequence number, so a loss shows only as time
    without frames. After each read that brought `frames` (good or rejected: the sensor did send those) at
    `stamp_s`, the shortfall `elapsed / period - frames` is added to a balance floored at 0 (the schedule is
    anchored to the earliest arrival that fits it). Lateness raises the balance for a while and the frames
    that follow pay it back; a loss raises it for good. So the balance is confirmed over `confirm_reads`
    reads: when its minimum over them exceeds `tolerance_periods - 1` (default 1.5 periods, i.e. a gap longer
    than 1.5 periods between two single frames), its rounded value is counted as dropped and taken off.
    One frame after a gap of 5 periods counts 4, a stall of T counts about T / period once frames resume,
    and a burst of k frames after k periods (a late reader, a batching link) counts none. A sensor slower
    than the nominal period shows as a slow steady count: set the period to its configured output rate.
    """

    def __init__(self, nominal_period_s: float = DEFAULT_NOMINAL_PERIOD_S, tolerance_periods: float = 1.5,
                 confirm_reads: int = 8):
        if not (math.isfinite(nominal_period_s) and nominal_period_s > 0):
            raise ValueError(f"nominal_period_s must be finite and > 0, got {nominal_period_s}")
        if not (math.isfinite(tolerance_periods) and tolerance_periods >= 1):
            raise ValueError(f"tolerance_periods must be finite and >= 1, got {tolerance_periods}")
        if not (isinstance(confirm_reads, int) and confirm_reads >= 1):
            raise ValueError(f"confirm_reads must be an int >= 1, got {confirm_reads!r}")
        self.nominal_period_s = float(nominal_period_s)
        self.tolerance_periods = float(tolerance_periods)
        self.dropped = 0
        self._last_stamp_s: Optional[float] = None
        self._balances: Deque[float] = collections.deque(maxlen=confirm_reads)

    def restart(self) -> None:
        """Forget the last arrival (after a start or a reconnect no frames were due in between)."""
        self._last_stamp_s = None
        self._balances.clear()

    def observe(self, stamp_s: float, frames: int) -> None:
        if frames <= 0:
            return
        if self._last_stamp_s is None:
            self._last_stamp_s = stamp_s
            self._balances.append(0.0)
            return
        previous = self._balances[-1]
        shortfall = (stamp_s - self._last_stamp_s) / self.nominal_period_s - frames
        self._last_stamp_s = stamp_s
        self._balances.append(max(0.0, previous + shortfall))
        if len(self._balances) == self._balances.maxlen:
            persistent = min(self._balances)
            if persistent > self.tolerance_periods - 1:
                missing = max(1, round(persistent))
                self.dropped += missing
                for index in range(len(self._balances)):
                    self._balances[index] -= missing


class Transport(Protocol):
    """A byte link to the sensor. `read` returns b"" when nothing came within its short timeout and raises
    `ConnectionError` when the link is gone (peer closed, cable pulled); `write` raises `ConnectionError`."""

    def open(self) -> None: ...

    def write(self, data: bytes) -> None: ...

    def read(self, max_bytes: int) -> bytes: ...

    def close(self) -> None: ...


class SerialTransport:
    """RS-422 through a serial port with pyserial: 460800 baud, 8N1, no flow control, short read timeout."""

    def __init__(self, device: str, baudrate: int = SERIAL_BAUDRATE, read_timeout_s: float = 0.01):
        if not device:
            raise ValueError("device must name a serial port, e.g. /dev/ttyUSB0")
        if not (isinstance(baudrate, int) and baudrate > 0):
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        self.device = device
        self.baudrate = baudrate
        self.read_timeout_s = read_timeout_s
        self._port = None

    def open(self) -> None:
        import serial  # pyserial, the `hardware` extra; imported here so the codec works without it

        try:
            self._port = serial.Serial(self.device, self.baudrate, bytesize=serial.EIGHTBITS,
                                       parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                       timeout=self.read_timeout_s, write_timeout=0.5)
        except (serial.SerialException, OSError) as error:
            raise ConnectionError(f"cannot open serial port {self.device}: {error}") from error

    def write(self, data: bytes) -> None:
        import serial

        try:
            self._require_open().write(data)
        except (serial.SerialException, OSError) as error:
            raise ConnectionError(f"serial port {self.device}: write failed: {error}") from error

    def read(self, max_bytes: int) -> bytes:
        import serial

        port = self._require_open()
        try:
            return port.read(max(1, min(max_bytes, port.in_waiting)))  # blocks for 1 byte or the timeout
        except (serial.SerialException, OSError) as error:
            raise ConnectionError(f"serial port {self.device}: read failed: {error}") from error

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def _require_open(self):
        if self._port is None:
            raise ConnectionError(f"serial port {self.device} is not open")
        return self._port


class TcpTransport:
    """The Ethernet variant: one TCP connection to the sensor's data port (8886 by default)."""

    def __init__(self, host: str, port: int = TCP_DATA_PORT, read_timeout_s: float = 0.02,
                 connect_timeout_s: float = 2.0):
        if not host:
            raise ValueError("host must name the sensor, e.g. 192.168.1.10")
        if not (isinstance(port, int) and 0 < port < 65536):
            raise ValueError(f"port must be an int in 1..65535, got {port!r}")
        self.host = host
        self.port = port
        self.read_timeout_s = read_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self._socket: Optional[socket.socket] = None

    def open(self) -> None:
        try:
            connection = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as error:
            raise ConnectionError(f"cannot connect to tcp://{self.host}:{self.port}: {error}") from error
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # 4-byte commands go out at once
        connection.settimeout(self.read_timeout_s)
        self._socket = connection

    def write(self, data: bytes) -> None:
        try:
            self._require_open().sendall(data)
        except OSError as error:
            raise ConnectionError(f"tcp://{self.host}:{self.port}: write failed: {error}") from error

    def read(self, max_bytes: int) -> bytes:
        connection = self._require_open()
        try:
            data = connection.recv(max_bytes)
        except socket.timeout:
            return b""
        except OSError as error:
            raise ConnectionError(f"tcp://{self.host}:{self.port}: read failed: {error}") from error
        if not data:
            raise ConnectionError(f"tcp://{self.host}:{self.port}: closed by the sensor")
        return data

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def _require_open(self) -> socket.socket:
        if self._socket is None:
            raise ConnectionError(f"tcp://{self.host}:{self.port} is not open")
        return self._socket


class KWR75B:
    """The KWR75B driver: a reader thread turns the byte stream into stamped `WrenchSample`s in N and N m.

    `latest()` never blocks and returns the newest good sample, raw: bias and tool gravity included, because
    the calibration needs exactly that and the loop compensates with the tool rotation it reads at the same
    time (`hardware.calibration.Calibration.compensate_sample`), the same way for the twin's sensor.
    `recent()` hands over every sample since the last call (a bounded queue, for the recorder; overflow is
    counted, never blocking the reader).

    A lost link (the peer closed, a read failed) sets `lost`, counts ``connection_losses`` and ends the
    reader; `latest()` keeps the last good sample with its old stamp, so it ages past the loop's stale-F/T
    limit (0.05 s) and the governor holds. Nothing reconnects on its own: `stop()` then `start()` does.
    """

    READ_SIZE = 4096

    def __init__(self, transport: Transport, *, byte_order: str = "<",
                 force_scale: float = STANDARD_GRAVITY_M_S2, torque_scale: float = STANDARD_GRAVITY_M_S2,
                 nominal_period_s: float = DEFAULT_NOMINAL_PERIOD_S, max_abs_value: float = DEFAULT_MAX_ABS_VALUE,
                 clock: Clock = time.monotonic, history: int = 4096):
        for name, value in (("force_scale", force_scale), ("torque_scale", torque_scale)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (isinstance(history, int) and history > 0):
            raise ValueError(f"history must be a positive int, got {history!r}")
        self._transport = transport
        self._parser = FrameParser(byte_order, max_abs_value)
        self._drops = DropEstimator(nominal_period_s)
        self._scale = np.array([force_scale] * 3 + [torque_scale] * 3, dtype=np.float64)
        self._clock = clock
        self._latest: Optional[WrenchSample] = None
        self._recent: Deque[WrenchSample] = collections.deque(maxlen=history)
        self._recent_lock = threading.Lock()
        self._recent_overflow = 0
        self._sequence = 0
        self._thread: Optional[threading.Thread] = None
        self._stopping = threading.Event()
        self._lost = False
        self._connection_losses = 0
        self.last_error: Optional[str] = None

    # --- ForceTorqueSensor -------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the link, send the start command and start the reader. Raises `ConnectionError` if the link
        cannot be opened, `RuntimeError` if already running."""
        if self._thread is not None:
            raise RuntimeError("KWR75B already started; call stop() first")
        self._transport.open()
        try:
            self._transport.write(START_COMMAND)
        except ConnectionError:
            self._transport.close()
            raise
        self._parser.reset_stream()
        self._drops.restart()
        self._lost = False
        self._stopping.clear()
        self._thread = threading.Thread(target=self._read_loop, name="kwr75b-reader", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Send the stop command (if the link is still up), join the reader and close the link."""
        if self._thread is None:
            return
        if not self._lost:
            try:
                self._transport.write(STOP_COMMAND)
            except ConnectionError as error:  # the link died under us: record it, still release the port
                self._mark_lost(error)
        self._stopping.set()
        self._thread.join(timeout=2.0)
        if self._thread.is_alive():
            raise RuntimeError("KWR75B reader thread did not end within 2 s")
        self._thread = None
        self._transport.close()

    def latest(self) -> Optional[WrenchSample]:
        return self._latest

    def counters(self) -> dict:
        counters = self._parser.counters()
        counters.update(dropped=self._drops.dropped, connection_losses=self._connection_losses,
                        recent_overflow=self._recent_overflow)
        return counters

    # --- beyond the protocol -----------------------------------------------------------------------------

    @property
    def lost(self) -> bool:
        """True once the link failed, until the next `start()`."""
        return self._lost

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def recent(self) -> List[WrenchSample]:
        """Every sample received since the previous call, oldest first (at most `history` of them)."""
        with self._recent_lock:
            samples = list(self._recent)
            self._recent.clear()
        return samples

    def __enter__(self) -> "KWR75B":
        self.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop()

    # --- reader thread -----------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                data = self._transport.read(self.READ_SIZE)
            except ConnectionError as error:
                if not self._stopping.is_set():
                    self._mark_lost(error)
                return
            if data:
                self._ingest(data, self._clock())

    def _ingest(self, data: bytes, stamp_s: float) -> None:
        seen_before = self._parser.frames_seen
        block = self._parser.feed(data)
        self._drops.observe(stamp_s, self._parser.frames_seen - seen_before)
        if not len(block):
            return
        wrenches = block * self._scale
        wrenches.flags.writeable = False  # shared with every reader of the samples
        samples = []
        for wrench in wrenches:
            self._sequence += 1
            samples.append(WrenchSample(wrench=wrench, stamp_s=stamp_s, sequence=self._sequence))
        with self._recent_lock:
            overflow = len(self._recent) + len(samples) - self._recent.maxlen
            if overflow > 0:
                self._recent_overflow += overflow
            self._recent.extend(samples)
        self._latest = samples[-1]

    def _mark_lost(self, error: BaseException) -> None:
        if not self._lost:
            self._connection_losses += 1
        self._lost = True
        self.last_error = str(error)


SENSOR_URL_FORMS = "serial:///dev/ttyUSB0 (optionally ?baud=460800) or tcp://HOST[:PORT] (port 8886 by default)"


def transport_from_url(url: str) -> Transport:
    """`serial:///dev/ttyUSB0[?baud=N]` -> `SerialTransport`, `tcp://HOST[:PORT]` -> `TcpTransport`."""
    if not isinstance(url, str):
        raise ValueError(f"sensor URL must be a string, got {url!r}; accepted: {SENSOR_URL_FORMS}")
    parts = urllib.parse.urlsplit(url)
    query = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    if parts.scheme == "serial":
        unknown = sorted(set(query) - {"baud"})
        if unknown:
            raise ValueError(f"sensor URL {url!r}: unknown option(s) {unknown}; accepted: {SENSOR_URL_FORMS}")
        if parts.netloc and parts.path:
            raise ValueError(f"sensor URL {url!r}: a device path needs three slashes, "
                             f"serial:///dev/...; accepted: {SENSOR_URL_FORMS}")
        device = parts.path or parts.netloc  # serial://COM3 names a Windows port
        if not device or device == "/":
            raise ValueError(f"sensor URL {url!r} names no serial device; accepted: {SENSOR_URL_FORMS}")
        baudrate = SERIAL_BAUDRATE
        if "baud" in query:
            try:
                baudrate = int(query["baud"][-1])
            except ValueError:
                raise ValueError(f"sensor URL {url!r}: baud must be an integer; accepted: {SENSOR_URL_FORMS}") from None
            if baudrate <= 0:
                raise ValueError(f"sensor URL {url!r}: baud must be > 0; accepted: {SENSOR_URL_FORMS}")
        return SerialTransport(device, baudrate)
    if parts.scheme == "tcp":
        if query or parts.path not in ("", "/"):
            raise ValueError(f"sensor URL {url!r}: tcp takes no path or options; accepted: {SENSOR_URL_FORMS}")
        try:
            port = parts.port
        except ValueError:
            raise ValueError(f"sensor URL {url!r}: the port must be an integer in 1..65535; "
                             f"accepted: {SENSOR_URL_FORMS}") from None
        if not parts.hostname:
            raise ValueError(f"sensor URL {url!r} names no host; accepted: {SENSOR_URL_FORMS}")
        if port == 0:
            raise ValueError(f"sensor URL {url!r}: port 0 is not a sensor port; accepted: {SENSOR_URL_FORMS}")
        return TcpTransport(parts.hostname, TCP_DATA_PORT if port is None else port)
    raise ValueError(f"sensor URL {url!r}: scheme {parts.scheme!r} is not supported; accepted: {SENSOR_URL_FORMS}")


def open_sensor(url: str, **options) -> KWR75B:
    """A `KWR75B` on the link `url` names (not started); `options` go to `KWR75B` (scales, byte order...)."""
    return KWR75B(transport_from_url(url), **options)
