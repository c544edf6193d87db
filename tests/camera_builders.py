"""Synthetic camera frames and a camera that delivers them, shared by the video, vision-client and viewer
tests (no SDK needed). `PushCamera` implements `hardware.cameras.Camera` the way a twin camera would."""

import math
import threading

import numpy as np

from hardware.cameras import COUNTER_NAMES, CameraInfo, Intrinsics, RGBDFrame

WIDTH, HEIGHT = 64, 48
INTRINSICS = Intrinsics(WIDTH, HEIGHT, 50.0, 50.0, 31.5, 23.5)


def color_pattern(index: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """A smooth RGB image that moves with `index` (compresses well, so H.264 keeps it close)."""
    y, x = np.mgrid[:height, :width].astype(np.float64)
    red = 128 + 100 * np.sin(2 * np.pi * (x + 2 * index) / width)
    green = 128 + 100 * np.cos(2 * np.pi * (y + index) / height)
    blue = np.full_like(x, (40 + 5 * index) % 256)
    return np.stack([red, green, blue], -1).astype(np.uint8)


def depth_pattern(index: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    y, x = np.mgrid[:height, :width]
    depth = (400 + 3 * x + 2 * y + index).astype(np.uint16)
    depth[::7, ::5] = 0  # holes, as a stereo sensor has
    return depth


def make_frame(index: int, *, role: str = "wrist", stamp_s: float = None, latency_s: float = 0.03,
               depth: bool = True, **changes) -> RGBDFrame:
    stamp = 100.0 + index / 30.0 if stamp_s is None else stamp_s
    values = dict(role=role, sequence=index, device_frame_number=1000 + index, stamp_s=stamp,
                  arrival_s=stamp + latency_s, color=color_pattern(index),
                  depth=depth_pattern(index) if depth else None, depth_scale_m=0.001, intrinsics=INTRINSICS,
                  device_stamp_ms=1.7e12 + 1000 * stamp, timestamp_domain="global_time", exposure_us=150.0 + index,
                  clock_jump=False)
    values.update(changes)
    return RGBDFrame(**values)


def camera_info(role: str = "wrist", fps: float = 30.0) -> CameraInfo:
    return CameraInfo(role=role, serial=f"{role}-0001", model="Intel RealSense D435I" if role == "wrist"
                      else "Intel RealSense D415", width=WIDTH, height=HEIGHT, fps=fps, intrinsics=INTRINSICS,
                      depth_scale_m=0.001, extra={"firmware": "5.16.0.1"})


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    error = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return math.inf if error == 0 else 10 * math.log10(255.0 ** 2 / error)


class PushCamera:
    """A `Camera` whose frames are pushed by the test (as a twin would push rendered frames)."""

    def __init__(self, role: str = "wrist"):
        self._info = camera_info(role)
        self._callbacks, self._events = [], []
        self._latest = None
        self._lock = threading.Lock()
        self._counts = {name: 0 for name in COUNTER_NAMES}

    def start(self):
        pass

    def stop(self):
        pass

    def latest(self):
        with self._lock:
            return self._latest

    def info(self):
        return self._info

    def counters(self):
        return dict(self._counts)

    def subscribe(self, callback):
        self._callbacks.append(callback)

    def unsubscribe(self, callback):
        self._callbacks = [c for c in self._callbacks if c != callback]
        self._events = [c for c in self._events if c != callback]

    def subscribe_events(self, callback):
        self._events.append(callback)

    def push(self, frame: RGBDFrame) -> None:
        with self._lock:
            self._latest = frame
            self._counts["frames"] += 1
        for callback in list(self._callbacks):
            callback(frame)

    def emit(self, time_s: float, kind: str, **data) -> None:
        for callback in list(self._events):
            callback(time_s, kind, {"role": self._info.role, **data})


class ClockedCamera:
    """A `Camera` on someone else's clock (the lock-step twin's): frame k is captured at t0 + k / fps and
    arrives `latency_s` later; `latest()` is the newest frame that has arrived by `clock()`.
    `plan(k)` returns None to lose frame k (a drop; past the last frame: the camera is gone) or a dict of
    RGBDFrame fields to change (a large `latency_s` makes it stale, `clock_jump=True` a jumped stamp)."""

    def __init__(self, clock, *, role="wrist", fps=30.0, t0=None, latency_s=0.03, plan=None):
        self.clock, self.role, self.period_s, self.latency_s = clock, role, 1.0 / fps, latency_s
        self.t0 = clock() if t0 is None else t0
        self.plan = plan or (lambda k: {})
        self._info = camera_info(role, fps)
        self._callbacks = []
        self._latest, self._next, self._sequence = None, 0, 0
        self.delivered = []

    def start(self):
        pass

    def stop(self):
        pass

    def info(self):
        return self._info

    def counters(self):
        return {name: 0 for name in COUNTER_NAMES} | {"frames": len(self.delivered)}

    def subscribe(self, callback):
        self._callbacks.append(callback)

    def unsubscribe(self, callback):
        self._callbacks = [c for c in self._callbacks if c != callback]

    def latest(self):
        now = self.clock()
        while True:
            capture = self.t0 + self._next * self.period_s
            change = self.plan(self._next)
            latency = self.latency_s if change is None else change.get("latency_s", self.latency_s)
            if capture + latency > now:
                break
            if change is not None:
                extra = {k: v for k, v in change.items() if k != "latency_s"}
                frame = make_frame(self._next, role=self.role, stamp_s=capture, latency_s=latency,
                                   sequence=self._sequence, **extra)
                self._sequence += 1
                self._latest = frame
                self.delivered.append(frame)
                for callback in self._callbacks:
                    callback(frame)
            self._next += 1
        return self._latest
