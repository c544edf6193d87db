"""Camera timestamps onto the loop's clock: the offset estimate, its drift handling and the jump detector.

Owns `ClockSettings`, `TimestampMapper` (one per camera stream), `MappedStamp` and `wall_minus_loop_s`
(the bracketed reading of the host's wall clock against the loop clock). No SDK, no I/O, no JAX: the
RealSense driver feeds it each frame's device timestamp and the loop-clock time the frame arrived.

Two mappings, chosen by where the device's timestamp comes from:

* ``host`` (librealsense's ``global_time`` domain, the D400 default, and ``system_time``): the SDK already
  expresses the capture time on the host's wall clock (`time.time`, ms), keeping the camera's hardware clock
  in step with the host by its own periodic round trips to the firmware, so drift is the SDK's business.
  The loop clock is `time.monotonic`, which the wall clock is not: the mapping is
  ``stamp_s = device_s - (wall - loop)``, with the offset ``wall - loop`` read at each frame's arrival (the
  tightest of three bracketed readings). A change of that offset by more than `jump_threshold_s` between
  frames is the wall clock being stepped (NTP, an operator) and is a jump.
* ``device`` (the ``hardware_clock`` domain, and recordings played back, whose stamps are from another
  day): the device clock is free-running, so the offset is estimated from the frames themselves. Each
  frame gives ``candidate = arrival_s - device_s = offset + transport latency``, latency >= 0, so the
  smallest candidate in a sliding window of `window_s` is the best estimate of the offset (the frame that
  travelled fastest), and ``stamp_s = device_s + min(candidates)``. Error bound: the mapped stamp is late by
  the smallest transport latency in the window (the USB transfer and the SDK's processing of the fastest
  frame, a few ms on a D400) plus the drift over the window (a 100 ppm crystal drifts 0.5 ms in the
  default 5 s window). Because the window slides, the estimate follows drift, and after a backward jump of
  the device clock it converges to the new offset once the old minima expire: in between, frames look older
  than they are, which the staleness rule refuses (the safe side). A persistent extra delay longer than the
  window cannot be told apart from an offset change by any one-way method and is absorbed.

The jump detector (both mappings), per frame:

* a device stamp that does not increase (equal or earlier than the previous one): the device clock went
  back (firmware reset, a replayed file looping) -> jump, re-anchor on this frame;
* a mapped stamp later than its own arrival by more than `future_tolerance_s` (host), or a candidate below
  the window's minimum by more than `jump_threshold_s` (device): the device clock leapt forward -> jump,
  re-anchor;
* (host) the wall-minus-loop offset moved by more than `jump_threshold_s` since the previous frame -> jump.

A jump is counted, the frame is flagged (`MappedStamp.jump`, which `hardware.cameras.frame_verdict` refuses)
and the device mapping restarts from this frame alone. A frame that is merely late (its latency above
`jump_threshold_s` while the stamps still increase) is not a jump; it is counted as `late` and is refused as
stale by its age.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from typing import Callable, NamedTuple, Optional

MODES = ("host", "device")
HOST_DOMAINS = ("global_time", "system_time")


@dataclasses.dataclass(frozen=True)
class ClockSettings:
    """Limits of the mapping and the jump detector, in seconds."""

    window_s: float = 5.0  # device mapping: sliding window of the minimum
    jump_threshold_s: float = 0.05  # a disagreement of stamp and arrival beyond this is a jump or a late frame
    future_tolerance_s: float = 0.005  # host mapping: a stamp this far after its own arrival is a jump

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"ClockSettings.{field.name} must be a finite number > 0, got {value!r}")


class MappedStamp(NamedTuple):
    stamp_s: float  # capture time on the loop clock
    latency_s: float  # arrival - stamp
    jump: bool
    reason: str  # why it is a jump ("" if not)


def mode_for_domain(domain: str, *, playback: bool = False) -> str:
    """The mapping for a librealsense timestamp domain name; a played-back recording is always ``device``."""
    if playback:
        return "device"
    return "host" if domain in HOST_DOMAINS else "device"


def wall_minus_loop_s(wall: Callable[[], float] = time.time, loop: Callable[[], float] = time.monotonic,
                      tries: int = 3) -> float:
    """`wall() - loop()` read `tries` times as loop, wall, loop; the reading with the shortest bracket wins and
    is centred in it (error at most half that bracket, microseconds unless the thread was preempted)."""
    best_width, best = math.inf, math.nan
    for _ in range(max(1, tries)):
        before = loop()
        now = wall()
        after = loop()
        if after - before < best_width:
            best_width, best = after - before, now - 0.5 * (before + after)
    return best


class TimestampMapper:
    """Maps one stream's device timestamps (seconds; ms / 1000 from librealsense) to the loop clock."""

    def __init__(self, mode: str, settings: ClockSettings = ClockSettings()):
        if mode not in MODES:
            raise ValueError(f"TimestampMapper.mode must be one of {MODES}, got {mode!r}")
        self.mode, self.settings = mode, settings
        self._window: collections.deque = collections.deque()  # (arrival_s, candidate) with increasing candidates
        self._last_device_s = math.nan
        self._last_offset_s = math.nan
        self.jumps = 0
        self.late = 0
        self.frames = 0

    def reset(self) -> None:
        """Forget everything (a reconnected device starts a new clock); the counts stay."""
        self._window.clear()
        self._last_device_s = math.nan
        self._last_offset_s = math.nan

    def map(self, device_s: float, arrival_s: float, wall_minus_loop: Optional[float] = None) -> MappedStamp:
        """Map one frame. `wall_minus_loop` (host mode only, required there) is `wall_minus_loop_s()` read at
        the frame's arrival. A non-finite device stamp maps to NaN (refused downstream), not an error."""
        if not math.isfinite(arrival_s):
            raise ValueError(f"TimestampMapper.map: arrival_s must be finite, got {arrival_s!r}")
        self.frames += 1
        if not math.isfinite(device_s):
            return MappedStamp(math.nan, math.nan, False, "")
        reason = ""
        if math.isfinite(self._last_device_s) and device_s <= self._last_device_s:
            reason = f"device stamp went back {1e3 * (self._last_device_s - device_s):.3f} ms"
        self._last_device_s = device_s
        if self.mode == "host":
            mapped = self._map_host(device_s, arrival_s, wall_minus_loop, reason)
        else:
            mapped = self._map_device(device_s, arrival_s, reason)
        if mapped.jump:
            self.jumps += 1
        elif mapped.latency_s > self.settings.jump_threshold_s:
            self.late += 1
        return mapped

    def _map_host(self, device_s, arrival_s, offset, reason) -> MappedStamp:
        if offset is None or not math.isfinite(offset):
            raise ValueError("TimestampMapper.map: host mode needs a finite wall_minus_loop offset")
        previous, self._last_offset_s = self._last_offset_s, offset
        if not reason and math.isfinite(previous) and abs(offset - previous) > self.settings.jump_threshold_s:
            reason = f"wall clock stepped {1e3 * (offset - previous):+.1f} ms"
        stamp = device_s - offset
        latency = arrival_s - stamp
        if not reason and latency < -self.settings.future_tolerance_s:
            reason = f"stamp {1e3 * -latency:.1f} ms after its own arrival"
        return MappedStamp(stamp, latency, bool(reason), reason)

    def _map_device(self, device_s, arrival_s, reason) -> MappedStamp:
        candidate = arrival_s - device_s
        window = self._window
        while window and window[0][0] < arrival_s - self.settings.window_s:
            window.popleft()
        if not reason and window and candidate < window[0][1] - self.settings.jump_threshold_s:
            reason = f"device clock leapt {1e3 * (window[0][1] - candidate):.1f} ms ahead"
        if reason:
            window.clear()
        # monotone deque: the front is the window's minimum (entries with larger candidates behind a newer,
        # smaller one can never be the minimum again)
        while window and window[-1][1] >= candidate:
            window.pop()
        window.append((arrival_s, candidate))
        offset = window[0][1]
        stamp = device_s + offset
        return MappedStamp(stamp, arrival_s - stamp, bool(reason), reason)
