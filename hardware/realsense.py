"""Intel RealSense D400 cameras on librealsense's Python wrapper (`pyrealsense2`): the D435i at the wrist and
the D415 outside, as `hardware.cameras.Camera`s.

Owns the camera's settings (`RealSenseConfig`, with the two roles' defaults `WRIST_D435I` and
`EXTERNAL_D415`), where a device comes from (`LiveSource`: a camera on USB by serial; `PlaybackSource`: a
librealsense recording; `DeviceSource`: an `rs.device` the caller made, such as the SDK's software device of
`hardware.realsense_software`), the driver (`RealSenseCamera`), the SDK import (`import_sdk`), the
conversions from the SDK's types (`intrinsics_from_rs`) and the device listing (`list_devices`). No JAX.

What the driver does, on one code path for all three sources:

* `start()` opens the device at once in the caller's thread, so a missing camera is a `CameraNotFound`
  naming the role, the expected model and the serial (and the serials that are connected); a camera of
  the wrong model or without the configured stream is a `CameraError` listing what it offers.
* The colour (rgb8) and depth (z16) streams of the configured resolution and rate are opened sensor by
  sensor into one `rs.syncer`; each frame set is aligned to colour (`rs.align(rs.stream.color)`), so
  depth pixel (u, v) lies on colour pixel (u, v), and both are copied out of the SDK's buffers.
* Intrinsics are read from the colour stream profile (`get_intrinsics`), the depth scale from the depth
  sensor (`get_depth_scale`); on a live D400 the sensors' `global_time_enabled` option is switched on so
  frames come stamped in the ``global_time`` domain. Each frame's timestamp is mapped to the loop's clock by
  `hardware.camera_clock.TimestampMapper` (host mapping for ``global_time``/``system_time``, device mapping
  for ``hardware_clock`` and for recordings played back); exposure is read from the frame metadata when the
  device reports it.
* A background thread waits for frames. No frame for `frame_timeout_s` (an unplugged cable, a USB reset,
  the end of a recording) closes the device; it is then reopened with exponential backoff
  (`reconnect_initial_s` doubling up to `reconnect_max_s`) until it comes back. Meanwhile `latest()` keeps
  the last frame, which grows old and is refused by `hardware.cameras.frame_verdict`.
* Counters (`counters()`): `frames` delivered, `drops` (gaps in the sensor's frame counter), `stale` (frames
  older than `stale_after_s` on arrival), `timestamp_jumps` and `late` (from the mapper), `reconnects`,
  `disconnects`, `incomplete` (frame sets without colour or depth), `open_failures`, `callback_errors`.

What this cannot test without a camera (see tests/test_realsense.py for what it does test): USB
enumeration and hot-plug of a real D435i/D415, the `global_time_enabled` option and the real global-time
clock of the firmware, exposure metadata of real firmware, and the real sensors' timing.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from hardware.camera_clock import ClockSettings, TimestampMapper, mode_for_domain, wall_minus_loop_s
from hardware.cameras import COUNTER_NAMES, FrameLimits, CameraInfo, Intrinsics, RGBDFrame, RigidTransform, ROLES

_DISTORTION_NAMES = {"none": "none", "brown_conrady": "brown_conrady", "inverse_brown_conrady": "inverse_brown_conrady",
                     "modified_brown_conrady": "modified_brown_conrady", "ftheta": "ftheta",
                     "kannala_brandt4": "kannala_brandt4"}
EXPECTED_MODELS = {"wrist": "D435I", "external": "D415"}


class CameraError(RuntimeError):
    """A camera that cannot be used as configured; the message names the role and the serial or file."""


class CameraNotFound(CameraError):
    """The configured camera is not connected (or the recording does not exist)."""


_SDK = None


def import_sdk():
    """`pyrealsense2`, imported once. Its wheel links libusb-1.0 without shipping it; where the system has
    none, the copy in the `libusb-package` wheel is loaded first (same soname), so the SDK imports on a bare
    machine. Raises CameraError saying what to install when neither works."""
    global _SDK
    if _SDK is not None:
        return _SDK
    try:
        import pyrealsense2 as rs
    except ImportError as first:
        if "libusb" not in str(first):
            raise CameraError(f"pyrealsense2 cannot be imported ({first}); install the hardware extra: "
                              f"pip install -e '.[hardware]'") from None
        try:
            import libusb_package
            path = libusb_package.get_library_path()
            if path is None:
                raise ImportError("libusb-package has no library for this platform")
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
            import pyrealsense2 as rs
        except (ImportError, OSError) as second:
            raise CameraError(f"pyrealsense2 needs libusb-1.0 ({first}); neither the system's nor libusb-package's "
                              f"could be loaded ({second}): apt-get install libusb-1.0-0 or "
                              f"pip install libusb-package") from None
    _SDK = rs
    return rs


# ------------------------------------------------------------------------------------------ settings

@dataclasses.dataclass(frozen=True)
class RealSenseConfig:
    """One camera's settings. `width` x `height` at `fps` must be a colour (rgb8) mode of the device and
    `depth_width` x `depth_height` (default: the colour size) at the same rate a depth (z16) mode; 640x480 at
    30 Hz is one that the D435i and the D415 both have for both streams (the aligned depth always comes at
    the colour size)."""

    role: str
    serial: Optional[str] = None  # required for a LiveSource; the other sources take the device's own
    expected_model: Optional[str] = None  # the last word of the device name; None: the role's default
    width: int = 640
    height: int = 480
    fps: int = 30
    depth: bool = True
    depth_width: Optional[int] = None
    depth_height: Optional[int] = None
    frame_timeout_s: float = 1.0  # no frame this long: the camera is gone
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 8.0
    poll_s: float = 0.1  # how long the thread waits for one frame set before checking the timeout
    queue_size: int = 16  # frame sets the syncer holds if the thread falls behind
    stale_after_s: float = FrameLimits().max_age_s  # frames older than this on arrival count as `stale`
    clock: ClockSettings = ClockSettings()
    extrinsics: Optional[RigidTransform] = None  # from the camera calibration, if loaded

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"RealSenseConfig.role must be one of {ROLES}, got {self.role!r}")
        if self.serial is not None and not (isinstance(self.serial, str) and self.serial):
            raise ValueError(f"RealSenseConfig.serial must be a non-empty string or None, got {self.serial!r}")
        for name in ("width", "height", "fps", "queue_size", "depth_width", "depth_height"):
            value = getattr(self, name)
            if value is None and name.startswith("depth_"):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RealSenseConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("frame_timeout_s", "reconnect_initial_s", "reconnect_max_s", "poll_s", "stale_after_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"RealSenseConfig.{name} must be a finite number > 0, got {value!r}")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError(f"RealSenseConfig.reconnect_max_s ({self.reconnect_max_s}) must be >= "
                             f"reconnect_initial_s ({self.reconnect_initial_s})")
        if self.poll_s > self.frame_timeout_s:
            raise ValueError(f"RealSenseConfig.poll_s ({self.poll_s}) must be <= frame_timeout_s ({self.frame_timeout_s})")

    @property
    def depth_size(self) -> tuple:
        return (self.depth_width or self.width, self.depth_height or self.height)

    @property
    def model(self) -> str:
        return (self.expected_model or EXPECTED_MODELS[self.role]).upper()

    def describe(self) -> str:
        return f"{self.role} camera ({self.model}, serial {self.serial or '?'})"


WRIST_D435I = RealSenseConfig(role="wrist")
EXTERNAL_D415 = RealSenseConfig(role="external")


# ------------------------------------------------------------------------------------------ sources

class LiveSource:
    """A camera on USB, found by serial number in a fresh `rs.context` every time it is opened."""

    playback = False

    def __init__(self, serial: str):
        if not (isinstance(serial, str) and serial):
            raise ValueError(f"LiveSource.serial must be a non-empty string, got {serial!r}")
        self.serial = serial

    def describe(self) -> str:
        return f"serial {self.serial}"

    def open(self, rs, context, config: RealSenseConfig):
        connected = []
        for device in context.query_devices():
            serial = _info(rs, device, "serial_number")
            connected.append(f"{serial} ({_info(rs, device, 'name')})")
            if serial == self.serial:
                return device
        raise CameraNotFound(f"{config.role} camera ({config.model}) serial {self.serial} is not connected; connected "
                             f"RealSense devices: {connected or 'none'}")

    def close(self, rs, context, device) -> None:
        pass


class PlaybackSource:
    """A librealsense recording (`.db3` from SDK 2.59, `.bag` from older ones), played as if live.

    `real_time=True` paces frames by their recorded timestamps (what the device mapping of the clock needs);
    the end of the file reads as an unplugged camera, and reopening plays it again from the start."""

    playback = True

    def __init__(self, path, real_time: bool = True):
        self.path = Path(path)
        self.real_time = bool(real_time)

    def describe(self) -> str:
        return f"recording {self.path}"

    def open(self, rs, context, config: RealSenseConfig):
        if not self.path.is_file():
            raise CameraNotFound(f"{config.role} camera: recording {self.path} does not exist")
        try:
            device = context.load_device(str(self.path))
        except RuntimeError as error:
            raise CameraError(f"{config.role} camera: cannot play {self.path}: {error}") from None
        device.as_playback().set_real_time(self.real_time)
        return device

    def close(self, rs, context, device) -> None:
        try:
            context.unload_device(str(self.path))
        except RuntimeError:
            pass


class DeviceSource:
    """An `rs.device` made by the caller (the SDK's software device); reopening opens the same device."""

    playback = False

    def __init__(self, device, label: str = "software device"):
        self.device, self.label = device, label

    def describe(self) -> str:
        return self.label

    def open(self, rs, context, config: RealSenseConfig):
        return self.device

    def close(self, rs, context, device) -> None:
        pass


def _info(rs, device, name: str) -> str:
    key = getattr(rs.camera_info, name)
    try:
        return device.get_info(key) if device.supports(key) else ""
    except RuntimeError:
        return ""


def list_devices() -> list:
    """The RealSense devices on USB now: dicts of serial, name, firmware, USB type, product line."""
    rs = import_sdk()
    return [{name: _info(rs, device, name) for name in ("serial_number", "name", "firmware_version",
                                                        "usb_type_descriptor", "product_line")}
            for device in rs.context().query_devices()]


def intrinsics_from_rs(intrinsics) -> Intrinsics:
    """`rs.intrinsics` -> `hardware.cameras.Intrinsics`."""
    model = str(intrinsics.model).split(".")[-1]
    return Intrinsics(width=int(intrinsics.width), height=int(intrinsics.height), fx=float(intrinsics.fx),
                      fy=float(intrinsics.fy), ppx=float(intrinsics.ppx), ppy=float(intrinsics.ppy),
                      model=_DISTORTION_NAMES.get(model, model), coeffs=tuple(float(c) for c in intrinsics.coeffs))


# ------------------------------------------------------------------------------------------ the driver

@dataclasses.dataclass
class _Session:
    """One opened device: its started sensors feeding `syncer`, and what was read from it."""

    device: object
    sensors: list
    syncer: object
    align: Optional[object]
    intrinsics: Intrinsics
    depth_scale_m: float
    name: str
    serial: str
    extra: dict
    mapper: Optional[TimestampMapper] = None
    last_number: Optional[int] = None
    jumps_seen: int = 0  # the mapper's counts already added to the camera's counters
    late_seen: int = 0


class RealSenseCamera:
    """A D400 camera as a `hardware.cameras.Camera` (see the module docstring)."""

    def __init__(self, config: RealSenseConfig, source=None, *, clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time):
        if source is None:
            if config.serial is None:
                raise ValueError(f"{config.describe()}: a live camera needs RealSenseConfig.serial")
            source = LiveSource(config.serial)
        self.config, self.source = config, source
        self.role = config.role
        self._clock, self._wall_clock = clock, wall_clock
        self._rs = None
        self._context = None
        self._lock = threading.Lock()
        self._latest: Optional[RGBDFrame] = None
        self._info: Optional[CameraInfo] = None
        self._counts = {name: 0 for name in COUNTER_NAMES + ("late", "open_failures", "callback_errors")}
        self._callbacks: list = []
        self._event_callbacks: list = []
        self._sequence = 0
        self._stopping = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._state = "stopped"
        self._last_error = ""

    # -- the Camera protocol

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError(f"{self.config.describe()}: already started")
        self._rs = import_sdk()
        self._context = self._rs.context()
        session = self._open_session()  # raises CameraNotFound / CameraError for the caller
        self._stopping.clear()
        self._state = "streaming"
        self._thread = threading.Thread(target=self._run, args=(session,), name=f"realsense-{self.role}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=max(5.0, 5 * self.config.poll_s))
            self._thread = None
        self._state = "stopped"

    def latest(self) -> Optional[RGBDFrame]:
        with self._lock:
            return self._latest

    def info(self) -> CameraInfo:
        if self._info is None:
            raise RuntimeError(f"{self.config.describe()}: info() before start()")
        return self._info

    def counters(self) -> dict:
        with self._lock:
            return dict(self._counts)

    def subscribe(self, callback) -> None:
        with self._lock:
            self._callbacks = self._callbacks + [callback]  # copy on write: the thread iterates a snapshot

    def unsubscribe(self, callback) -> None:
        with self._lock:
            self._callbacks = [c for c in self._callbacks if c != callback]
            self._event_callbacks = [c for c in self._event_callbacks if c != callback]

    def subscribe_events(self, callback: Callable[[float, str, dict], None]) -> None:
        """`callback(time_s, kind, data)` for `disconnected`, `reconnected`, `timestamp_jump`, `drop` events
        (removed by `unsubscribe` too)."""
        with self._lock:
            self._event_callbacks = self._event_callbacks + [callback]

    def health(self) -> dict:
        """state ("streaming", "reconnecting", "stopped") and the last error."""
        return {"state": self._state, "last_error": self._last_error}

    # -- opening

    def _open_session(self) -> _Session:
        rs, config = self._rs, self.config
        where = f"{config.role} camera ({self.source.describe()})"
        device = self.source.open(rs, self._context, config)
        try:
            name, serial = _info(rs, device, "name"), _info(rs, device, "serial_number")
            if config.serial is not None and serial and serial != config.serial:
                raise CameraError(f"{where}: the device's serial is {serial}, configured {config.serial}")
            model = name.split()[-1].upper() if name else ""
            if model != config.model:
                raise CameraError(f"{where}: the device is {name or 'unnamed'!r}, expected a {config.model}")
            wanted = [(rs.stream.color, rs.format.rgb8, (config.width, config.height))]
            if config.depth:
                wanted.append((rs.stream.depth, rs.format.z16, config.depth_size))
            chosen = {}  # sensor index -> [profiles]
            sensors = list(device.query_sensors())
            color_profile = depth_sensor = None
            for stream, fmt, size in wanted:
                found = None
                offered = []
                for index, sensor in enumerate(sensors):
                    for profile in sensor.get_stream_profiles():
                        if profile.stream_type() != stream:
                            continue
                        video = profile.as_video_stream_profile()
                        offered.append(f"{video.width()}x{video.height()}@{profile.fps()} {str(profile.format()).split('.')[-1]}")
                        if found is None and profile.format() == fmt and profile.fps() == config.fps \
                                and (video.width(), video.height()) == size:
                            found = (index, profile)
                if found is None:
                    kind = str(stream).split(".")[-1]
                    raise CameraError(f"{where}: no {kind} stream {size[0]}x{size[1]}@{config.fps} "
                                      f"{str(fmt).split('.')[-1]}; it offers {sorted(set(offered)) or 'none'}")
                chosen.setdefault(found[0], []).append(found[1])
                if stream == rs.stream.color:
                    color_profile = found[1]
                else:
                    depth_sensor = sensors[found[0]]
            depth_scale = math.nan
            if depth_sensor is not None:
                if not depth_sensor.is_depth_sensor():
                    raise CameraError(f"{where}: the sensor streaming depth reports no depth scale")
                depth_scale = float(depth_sensor.as_depth_sensor().get_depth_scale())
                if not (math.isfinite(depth_scale) and depth_scale > 0):
                    raise CameraError(f"{where}: depth scale {depth_scale} is not a positive number")
            intrinsics = intrinsics_from_rs(color_profile.as_video_stream_profile().get_intrinsics())
            extra = {"firmware": _info(rs, device, "firmware_version"), "usb_type": _info(rs, device, "usb_type_descriptor"),
                     "source": self.source.describe(), "global_time_enabled": None}
            syncer = rs.syncer(config.queue_size)
            opened = []
            try:
                for index, profiles in chosen.items():
                    sensor = sensors[index]
                    if not self.source.playback and sensor.supports(rs.option.global_time_enabled) \
                            and not sensor.is_option_read_only(rs.option.global_time_enabled):
                        sensor.set_option(rs.option.global_time_enabled, 1.0)
                        extra["global_time_enabled"] = True
                    sensor.open(profiles if len(profiles) > 1 else profiles[0])
                    opened.append(sensor)
                    sensor.start(syncer)
            except RuntimeError as error:
                _close_sensors(opened)
                raise CameraError(f"{where}: cannot start streaming: {error}") from None
        except BaseException:
            self.source.close(rs, self._context, device)
            raise
        session = _Session(device=device, sensors=opened, syncer=syncer,
                           align=rs.align(rs.stream.color) if config.depth else None, intrinsics=intrinsics,
                           depth_scale_m=depth_scale, name=name, serial=serial or (config.serial or ""), extra=extra)
        self._info = CameraInfo(role=config.role, serial=session.serial, model=name, width=config.width,
                                height=config.height, fps=float(config.fps), intrinsics=intrinsics,
                                depth_scale_m=depth_scale, extrinsics=config.extrinsics, extra=extra)
        return session

    def _close_session(self, session: _Session) -> None:
        _close_sensors(session.sensors)
        self.source.close(self._rs, self._context, session.device)

    # -- streaming

    def _run(self, session: Optional[_Session]) -> None:
        """Stream; when the camera goes, close it and reopen with backoff. A reopened device counts as a
        reconnect only once it delivers a frame; one that opens but stays silent counts as an open failure
        and the backoff keeps growing."""
        backoff = self.config.reconnect_initial_s
        reopened = False
        while not self._stopping.is_set():
            if session is None:
                try:
                    session = self._open_session()
                except (CameraError, RuntimeError) as error:
                    self._last_error = str(error)
                    self._count("open_failures")
                    self._stopping.wait(backoff)
                    backoff = min(2 * backoff, self.config.reconnect_max_s)
                    continue
                reopened = True
            try:
                reason, delivered = self._stream(session, reopened)
            except RuntimeError as error:  # the SDK raises when the device vanishes mid-call
                reason, delivered = f"SDK error: {error}", 1
            self._close_session(session)
            session = None
            if reason is None:  # stopping
                break
            self._last_error = reason
            if delivered:
                self._count("disconnects")
                self._state = "reconnecting"
                self._emit("disconnected", {"reason": reason})
                backoff = self.config.reconnect_initial_s
            else:
                self._count("open_failures")
                self._stopping.wait(backoff)
                backoff = min(2 * backoff, self.config.reconnect_max_s)
        if session is not None:
            self._close_session(session)

    def _stream(self, session: _Session, reopened: bool) -> tuple:
        """Deliver frames until stopped (reason None) or the camera is gone (the reason); also returns how
        many frames this session delivered."""
        config = self.config
        last_good = self._clock()
        poll_ms = max(1, int(round(1000 * config.poll_s)))
        playback = session.device.as_playback() if self.source.playback else None
        delivered = 0
        while not self._stopping.is_set():
            ok, frames = session.syncer.try_wait_for_frames(poll_ms)
            now = self._clock()
            if not ok:
                if playback is not None and playback.current_status() == self._rs.playback_status.stopped:
                    return f"{self.source.describe()} ended", delivered
                if now - last_good > config.frame_timeout_s:
                    return f"no frame for {now - last_good:.2f} s (limit frame_timeout_s {config.frame_timeout_s} s)", delivered
                continue
            frame = self._convert(session, frames, now)
            if frame is None:
                self._count("incomplete")
                if now - last_good > config.frame_timeout_s:
                    return (f"no complete frame for {now - last_good:.2f} s (limit frame_timeout_s "
                            f"{config.frame_timeout_s} s)"), delivered
                continue
            last_good = now
            if reopened and not delivered:
                self._count("reconnects")
                self._state = "streaming"
                self._emit("reconnected", {"source": self.source.describe()})
            delivered += 1
            self._publish(frame)
        return None, delivered

    def _convert(self, session: _Session, frames, now: float) -> Optional[RGBDFrame]:
        rs = self._rs
        if session.align is not None:
            if frames.size() < 2:
                return None
            frames = session.align.process(frames)
        color = frames.get_color_frame()
        depth = frames.get_depth_frame() if session.align is not None else None
        if not color or (session.align is not None and not depth):
            return None
        color_array = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        depth_array = np.array(np.asanyarray(depth.get_data()), dtype=np.uint16, copy=True) if depth else None
        device_ms = float(color.get_timestamp())
        domain = str(color.get_frame_timestamp_domain()).split(".")[-1]
        number = int(color.get_frame_number())
        exposure = math.nan
        if color.supports_frame_metadata(rs.frame_metadata_value.actual_exposure):
            exposure = float(color.get_frame_metadata(rs.frame_metadata_value.actual_exposure))
        if session.mapper is None:
            session.mapper = TimestampMapper(mode_for_domain(domain, playback=self.source.playback), self.config.clock)
            session.extra["timestamp_domain"] = domain
            session.extra["clock_mapping"] = session.mapper.mode
        mapper = session.mapper
        offset = wall_minus_loop_s(self._wall_clock, self._clock) if mapper.mode == "host" else None
        mapped = mapper.map(device_ms / 1000.0, now, offset)
        if session.last_number is not None and number > session.last_number + 1:
            gap = number - session.last_number - 1
            self._count("drops", gap)
            self._emit("drop", {"frames": gap, "after_device_frame": session.last_number})
        session.last_number = number
        if mapped.jump:
            self._emit("timestamp_jump", {"reason": mapped.reason, "device_frame": number})
        with self._lock:
            self._counts["timestamp_jumps"] += mapper.jumps - session.jumps_seen
            self._counts["late"] += mapper.late - session.late_seen
            if math.isfinite(mapped.latency_s) and mapped.latency_s > self.config.stale_after_s:
                self._counts["stale"] += 1
        session.jumps_seen, session.late_seen = mapper.jumps, mapper.late
        frame = RGBDFrame(role=self.role, sequence=self._sequence, device_frame_number=number, stamp_s=mapped.stamp_s,
                          arrival_s=now, color=color_array, depth=depth_array, depth_scale_m=session.depth_scale_m,
                          intrinsics=session.intrinsics, device_stamp_ms=device_ms, timestamp_domain=domain,
                          exposure_us=exposure, clock_jump=mapped.jump)
        self._sequence += 1
        return frame

    def _publish(self, frame: RGBDFrame) -> None:
        with self._lock:
            self._latest = frame
            self._counts["frames"] += 1
            callbacks = self._callbacks
        for callback in callbacks:
            try:
                callback(frame)
            except Exception as error:  # noqa: BLE001 - counted and kept; a bad consumer must not stop the camera
                self._last_error = f"frame callback {callback!r}: {type(error).__name__}: {error}"
                self._count("callback_errors")

    def _emit(self, kind: str, data: dict) -> None:
        now = self._clock()
        with self._lock:
            callbacks = self._event_callbacks
        for callback in callbacks:
            try:
                callback(now, kind, {"role": self.role, **data})
            except Exception as error:  # noqa: BLE001 - as for frame callbacks
                self._last_error = f"event callback: {type(error).__name__}: {error}"
                self._count("callback_errors")

    def _count(self, name: str, amount: int = 1) -> None:
        with self._lock:
            self._counts[name] += amount

    def __enter__(self) -> "RealSenseCamera":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _close_sensors(sensors) -> None:
    """Stop and close every sensor; an SDK error on one (a vanished device) does not skip the others."""
    for sensor in sensors:
        for step in (sensor.stop, sensor.close):
            try:
                step()
            except RuntimeError:
                pass
