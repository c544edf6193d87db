"""The camera contract of the robot runtime: what a frame is, what a camera looks like to the loop, and when a
frame may be the basis of a fresh proposal.

Owns the frame types (`Intrinsics`, `RigidTransform`, `CameraInfo`, `RGBDFrame`), the device protocol
(`Camera`, with the counter names every camera reports), and the consumer-side rule (`FrameLimits`,
`FrameRefusal`, `frame_verdict`, `views_verdict`) that the loop's vision client calls before a proposal is
asked for. It imports no camera SDK, no OpenCV, no JAX and does no I/O: the RealSense driver
(`hardware.realsense`), the digital twin's rendered cameras and test doubles all implement `Camera`, so the
client, the recorder and the viewer never know which one they talk to.

Conventions:

* Images: `color` is RGB, uint8, (H, W, 3), row-major, the first row at the top. `depth` is the raw uint16
  depth *aligned to the colour image* (same H, W, same intrinsics), 0 where the sensor has no depth;
  metres = raw * `depth_scale_m`.
* Camera frame: the colour camera's optical frame, x right, y down, z forward (OpenCV and librealsense).
  `Intrinsics` are those of the colour stream (and of the aligned depth).
* `CameraInfo.extrinsics`: the camera optical frame in its parent frame, `parent` "tool" for the wrist
  camera (the TCP frame of `hardware.interfaces`) and "base" for the external one (the robot base frame);
  filled from a `hardware.camera_calibration.CameraCalibration` when one is loaded, else None.
* Every frame carries `stamp_s`, the capture time on the loop's clock (`hardware.interfaces.Clock`): the
  driver maps the device's own timestamps to it (`hardware.camera_clock`); a twin camera stamps with the
  simulated clock it renders at. `arrival_s` is the loop-clock time the frame reached the driver.

The staleness rule (`frame_verdict`): a frame is the basis of a fresh proposal at loop time `now_s` only if it
exists, has a finite stamp that is not in the future (beyond `future_tolerance_s`), is at most `max_age_s`
old, was not flagged by the clock mapping (a timestamp jump makes its stamp meaningless), has a colour image
(and depth where required) of its declared size, and is newer than the frame the previous proposal used.
For several views (`views_verdict`) every view must pass, the views must have been captured within
`max_view_skew_s` of each other, and the proposal's issue stamp is the *oldest* view's stamp, so that the
gate's freshness and timing limits (`paco_jax.config.ShieldConfig.stale_proposal_s`, `service_timeout_s`)
count from when the scene was seen, not from when the model was asked.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Callable, Mapping, NamedTuple, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

ROLES = ("wrist", "external")
PARENT_FRAMES = {"wrist": "tool", "external": "base"}
# Every camera's `counters()` has at least these keys (ints, counted since `start`).
COUNTER_NAMES = ("frames", "drops", "stale", "timestamp_jumps", "reconnects", "disconnects", "incomplete")
# librealsense's distortion models, by the names this project records; `opencv_distortion` says which of them
# OpenCV can use.
DISTORTION_MODELS = ("none", "brown_conrady", "inverse_brown_conrady", "modified_brown_conrady", "ftheta",
                     "kannala_brandt4")
_OPENCV_COMPATIBLE = ("brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")
_ROTATION_TOLERANCE = 1e-6


def _finite_positive(owner: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(float(value)) or not float(value) > 0:
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _positive_int(owner: str, name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 1:
        raise ValueError(f"{owner}.{name} must be an integer >= 1, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------------------------- geometry

@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with librealsense's distortion description; pixel centres at integer coordinates
    (principal point `ppx`, `ppy` measured from the centre of the top-left pixel, as librealsense and OpenCV
    both do)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"
    coeffs: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2, k3

    def __post_init__(self):
        object.__setattr__(self, "width", _positive_int("Intrinsics", "width", self.width))
        object.__setattr__(self, "height", _positive_int("Intrinsics", "height", self.height))
        for name in ("fx", "fy"):
            object.__setattr__(self, name, _finite_positive("Intrinsics", name, getattr(self, name)))
        for name in ("ppx", "ppy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(value)):
                raise ValueError(f"Intrinsics.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"Intrinsics.model must be one of {DISTORTION_MODELS}, got {self.model!r}")
        coeffs = np.asarray(self.coeffs, dtype=np.float64)
        if coeffs.shape != (5,) or not np.all(np.isfinite(coeffs)):
            raise ValueError(f"Intrinsics.coeffs must be 5 finite numbers, got {self.coeffs!r}")
        object.__setattr__(self, "coeffs", tuple(float(c) for c in coeffs))

    @property
    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return self.model != "none" and any(c != 0.0 for c in self.coeffs)

    def opencv_distortion(self) -> np.ndarray:
        """(k1, k2, p1, p2, k3) for OpenCV's projection model. librealsense's inverse and modified
        Brown-Conrady models apply the same radial polynomial as OpenCV and differ from it only in the
        tangential terms, which they evaluate at the radially distorted point (a difference of order p * k * r^3,
        below 0.01 px for the coefficients D400 colour streams report). Other models with non-zero
        coefficients raise ValueError."""
        if not self.distorted:
            return np.zeros(5)
        if self.model not in _OPENCV_COMPATIBLE:
            raise ValueError(f"Intrinsics.model {self.model!r} with coefficients {list(self.coeffs)} has no OpenCV "
                             f"equivalent; supported with non-zero coefficients: {_OPENCV_COMPATIBLE}")
        return np.array(self.coeffs)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "ppx": self.ppx,
                "ppy": self.ppy, "model": self.model, "coeffs": list(self.coeffs)}

    @classmethod
    def from_dict(cls, fields, source: str = "intrinsics") -> "Intrinsics":
        names = ("width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs")
        if not isinstance(fields, Mapping):
            raise ValueError(f"{source}: intrinsics must be a JSON object with {list(names)}, got {fields!r}")
        missing, unknown = sorted(set(names) - set(fields)), sorted(set(fields) - set(names))
        if missing or unknown:
            raise ValueError(f"{source}: intrinsics: missing field(s) {missing}, unknown field(s) {unknown}")
        try:
            return cls(**{name: (tuple(fields[name]) if name == "coeffs" and isinstance(fields[name], list)
                                 else fields[name]) for name in names})
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None


@dataclasses.dataclass(frozen=True, eq=False)
class RigidTransform:
    """The pose of frame `child` in frame `parent`: p_parent = rotation @ p_child + translation_m. (Compared
    by identity: compare `.matrix` with a tolerance.)"""

    rotation: np.ndarray  # (3, 3)
    translation_m: np.ndarray  # (3,)
    parent: str
    child: str

    def __post_init__(self):
        rotation = np.array(self.rotation, dtype=np.float64)
        translation = np.array(self.translation_m, dtype=np.float64)
        if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
            raise ValueError(f"RigidTransform.rotation must be a finite (3, 3) matrix, got shape {rotation.shape}")
        error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
        if error > _ROTATION_TOLERANCE or np.linalg.det(rotation) <= 0:
            raise ValueError(f"RigidTransform.rotation is not a rotation (|R^T R - I| = {error:.2e}, limit "
                             f"{_ROTATION_TOLERANCE:g}, or det <= 0)")
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise ValueError(f"RigidTransform.translation_m must be 3 finite numbers, got {self.translation_m!r}")
        for name in ("parent", "child"):
            if not (isinstance(getattr(self, name), str) and getattr(self, name)):
                raise ValueError(f"RigidTransform.{name} must be a non-empty frame name, got {getattr(self, name)!r}")
        rotation.flags.writeable = False
        translation.flags.writeable = False
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation_m", translation)

    @classmethod
    def from_matrix(cls, matrix, parent: str, child: str) -> "RigidTransform":
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise ValueError(f"RigidTransform.from_matrix needs a (4, 4) matrix, got {matrix.shape}")
        return cls(matrix[:3, :3], matrix[:3, 3], parent, child)

    @property
    def matrix(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation, self.translation_m
        return out

    def inverse(self) -> "RigidTransform":
        return RigidTransform(self.rotation.T, -self.rotation.T @ self.translation_m, self.child, self.parent)

    def to_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation_m": self.translation_m.tolist(),
                "parent": self.parent, "child": self.child}

    @classmethod
    def from_dict(cls, fields, source: str = "transform") -> "RigidTransform":
        names = ("rotation", "translation_m", "parent", "child")
        if not isinstance(fields, Mapping) or set(fields) != set(names):
            raise ValueError(f"{source}: a transform is a JSON object with exactly {list(names)}, got {fields!r}")
        try:
            return cls(np.asarray(fields["rotation"], dtype=np.float64),
                       np.asarray(fields["translation_m"], dtype=np.float64), fields["parent"], fields["child"])
        except (TypeError, ValueError) as error:
            raise ValueError(f"{source}: {error}") from None


# --------------------------------------------------------------------------------------------- frames

@dataclasses.dataclass(frozen=True)
class CameraInfo:
    """What a camera is: role, identity, stream configuration, intrinsics and (once calibrated) extrinsics.
    `depth_scale_m` is NaN for a camera without depth; `extra` holds device facts worth recording
    (firmware, USB type, timestamp domain)."""

    role: str
    serial: str
    model: str  # e.g. "Intel RealSense D435I", "twin"
    width: int
    height: int
    fps: float
    intrinsics: Intrinsics
    depth_scale_m: float
    extrinsics: Optional[RigidTransform] = None
    extra: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"CameraInfo.role must be one of {ROLES}, got {self.role!r}")
        if (self.intrinsics.width, self.intrinsics.height) != (self.width, self.height):
            raise ValueError(f"CameraInfo: intrinsics are {self.intrinsics.width}x{self.intrinsics.height} but the "
                             f"stream is {self.width}x{self.height}")
        if self.extrinsics is not None and self.extrinsics.parent != PARENT_FRAMES[self.role]:
            raise ValueError(f"CameraInfo.extrinsics of the {self.role} camera must have parent "
                             f"{PARENT_FRAMES[self.role]!r}, got {self.extrinsics.parent!r}")

    def to_dict(self) -> dict:
        return {"role": self.role, "serial": self.serial, "model": self.model, "width": self.width,
                "height": self.height, "fps": float(self.fps), "intrinsics": self.intrinsics.to_dict(),
                "depth_scale_m": None if math.isnan(self.depth_scale_m) else float(self.depth_scale_m),
                "extrinsics": None if self.extrinsics is None else self.extrinsics.to_dict(),
                "extra": dict(self.extra)}

    @classmethod
    def from_dict(cls, fields: Mapping, source: str = "camera info") -> "CameraInfo":
        try:
            extrinsics = fields.get("extrinsics")
            scale = fields.get("depth_scale_m")
            return cls(role=fields["role"], serial=str(fields["serial"]), model=str(fields["model"]),
                       width=fields["width"], height=fields["height"], fps=float(fields["fps"]),
                       intrinsics=Intrinsics.from_dict(fields["intrinsics"], source),
                       depth_scale_m=math.nan if scale is None else float(scale),
                       extrinsics=None if extrinsics is None else RigidTransform.from_dict(extrinsics, source),
                       extra=dict(fields.get("extra", {})))
        except KeyError as error:
            raise ValueError(f"{source}: camera info lacks {error}") from None


@dataclasses.dataclass(frozen=True)
class RGBDFrame:
    """One colour image with its aligned depth, stamped on the loop clock.

    `sequence` counts the frames this camera delivered since `start` (0, 1, 2, ...); `device_frame_number`
    is the sensor's own counter, whose gaps are the drops. `clock_jump` is set when the timestamp mapping
    saw a jump at this frame (its stamp is then not evidence of when it was captured)."""

    role: str
    sequence: int
    device_frame_number: int
    stamp_s: float  # capture time, loop clock
    arrival_s: float  # reached the driver, loop clock
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: Optional[np.ndarray]  # (H, W) uint16 aligned to colour, or None
    depth_scale_m: float
    intrinsics: Intrinsics
    device_stamp_ms: float = math.nan  # the device's own timestamp as delivered
    timestamp_domain: str = "loop"  # "global_time", "hardware_clock", "system_time", or "loop" for a twin
    exposure_us: float = math.nan
    clock_jump: bool = False

    @property
    def latency_s(self) -> float:
        return self.arrival_s - self.stamp_s

    def metadata(self) -> dict:
        """Everything but the pixels (what the recorder stores beside each encoded image)."""
        return {"role": self.role, "sequence": self.sequence, "device_frame_number": self.device_frame_number,
                "stamp_s": self.stamp_s, "arrival_s": self.arrival_s, "device_stamp_ms": self.device_stamp_ms,
                "timestamp_domain": self.timestamp_domain, "exposure_us": self.exposure_us,
                "clock_jump": self.clock_jump, "depth_scale_m": self.depth_scale_m}


FrameCallback = Callable[[RGBDFrame], None]


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera streaming in the background. `latest` never blocks; `subscribe` callbacks run on the
    camera's own thread for every frame and must not block either (a recorder queues)."""

    def start(self) -> None:
        """Open the device and start streaming; raises at once (naming the role and serial) if it is missing."""
        ...

    def stop(self) -> None: ...

    def latest(self) -> Optional[RGBDFrame]:
        """The newest frame, or None before the first. It is *not* replaced while the camera is gone, so a
        disconnected camera's last frame simply grows old and `frame_verdict` refuses it."""
        ...

    def info(self) -> CameraInfo:
        """Role, serial, stream configuration, intrinsics (read from the device), depth scale, extrinsics."""
        ...

    def counters(self) -> dict:
        """At least every name of `COUNTER_NAMES`."""
        ...

    def subscribe(self, callback: FrameCallback) -> None: ...

    def unsubscribe(self, callback: FrameCallback) -> None:
        """Remove a callback given to `subscribe` (a trial's recorder leaves when the trial ends)."""
        ...


# --------------------------------------------------------------------------------------------- the rule

class FrameRefusal(enum.IntFlag):
    """Why a frame may not be the basis of a fresh proposal (a bit mask; 0 = admissible)."""

    MISSING = 1  # no frame from this camera yet
    NONFINITE_STAMP = 2  # stamp is NaN or infinite
    FUTURE = 4  # stamped later than now + future_tolerance_s
    STALE = 8  # older than max_age_s
    CLOCK_JUMP = 16  # the timestamp mapping saw a jump at this frame
    REUSED = 32  # no view is newer than the ones the previous proposal used
    INCOMPLETE = 64  # colour missing or not of the declared size, or depth required and missing
    SKEW = 128  # the views were captured too far apart


def refusal_names(reasons: int) -> list:
    return [flag.name for flag in FrameRefusal if int(reasons) & int(flag)]


@dataclasses.dataclass(frozen=True)
class FrameLimits:
    """Limits of the staleness rule, in seconds of the loop clock.

    `max_age_s` (0.10 s): a frame older than this at the time a proposal is asked for is refused. With the
    issue stamp at the frame's capture, the paper's 0.20 s service timeout then leaves the model at least
    0.10 s; a 30 Hz D400 stream is 0.03-0.07 s old when it reaches the host. `future_tolerance_s` (5 ms)
    absorbs the mapping's error bound; `max_view_skew_s` (0.05 s) is how far apart two views of one
    proposal may have been captured (unsynchronised 30 Hz cameras are up to 17 ms apart)."""

    max_age_s: float = 0.10
    future_tolerance_s: float = 0.005
    max_view_skew_s: float = 0.05
    require_depth: bool = True

    def __post_init__(self):
        for name in ("max_age_s", "future_tolerance_s", "max_view_skew_s"):
            _finite_positive("FrameLimits", name, getattr(self, name))


class FrameVerdict(NamedTuple):
    admissible: bool
    reasons: FrameRefusal
    age_s: float  # now - stamp (NaN if no frame)


def frame_verdict(frame: Optional[RGBDFrame], now_s: float, limits: FrameLimits = FrameLimits(), *,
                  last_used_sequence: Optional[int] = None) -> FrameVerdict:
    """May `frame` be the basis of a fresh proposal at loop time `now_s`? See the module docstring.

    `last_used_sequence`: the `sequence` of this camera's frame that the previous proposal used (None: none
    yet); a frame not newer than it is REUSED. Never raises on bad frame content: a malformed frame is
    INCOMPLETE. `now_s` must be finite (it is the loop's own clock)."""
    if not math.isfinite(now_s):
        raise ValueError(f"frame_verdict: now_s must be finite, got {now_s!r}")
    if frame is None:
        return FrameVerdict(False, FrameRefusal.MISSING, math.nan)
    reasons = FrameRefusal(0)
    stamp = frame.stamp_s
    age = now_s - stamp if isinstance(stamp, (int, float)) else math.nan
    if not (isinstance(stamp, (int, float)) and math.isfinite(stamp)):
        reasons |= FrameRefusal.NONFINITE_STAMP
        age = math.nan
    else:
        if age < -limits.future_tolerance_s:
            reasons |= FrameRefusal.FUTURE
        if age > limits.max_age_s:
            reasons |= FrameRefusal.STALE
    if frame.clock_jump:
        reasons |= FrameRefusal.CLOCK_JUMP
    if last_used_sequence is not None and frame.sequence <= last_used_sequence:
        reasons |= FrameRefusal.REUSED
    size = (frame.intrinsics.height, frame.intrinsics.width)
    color = frame.color
    if not (isinstance(color, np.ndarray) and color.dtype == np.uint8 and color.shape == size + (3,)):
        reasons |= FrameRefusal.INCOMPLETE
    depth = frame.depth
    if depth is None:
        if limits.require_depth:
            reasons |= FrameRefusal.INCOMPLETE
    elif not (isinstance(depth, np.ndarray) and depth.dtype == np.uint16 and depth.shape == size):
        reasons |= FrameRefusal.INCOMPLETE
    return FrameVerdict(not reasons, reasons, age)


class ViewsVerdict(NamedTuple):
    admissible: bool
    reasons: dict  # role -> FrameRefusal (0 for a good view)
    issue_stamp_s: float  # the oldest view's stamp (NaN unless admissible)
    skew_s: float  # newest minus oldest stamp among views with finite stamps (NaN if fewer than 2)


def views_verdict(frames: Mapping[str, Optional[RGBDFrame]], now_s: float, limits: FrameLimits = FrameLimits(), *,
                  last_used: Optional[Mapping[str, int]] = None) -> ViewsVerdict:
    """`frame_verdict` for every view of one proposal, plus the skew limit. REUSED is judged over the views
    together: the proposal is fresh if at least one view is newer than the one the previous proposal used
    (a 30 Hz camera beside a 15 Hz one still gives a fresh proposal at 30 Hz); only when none is new is
    every view marked REUSED. The issue stamp is the oldest view's stamp."""
    if not frames:
        raise ValueError("views_verdict: no views given (a vision proposal needs at least one camera)")
    last_used = dict(last_used or {})
    reasons, stamps = {}, []
    any_new = False
    for role, frame in frames.items():
        verdict = frame_verdict(frame, now_s, limits)
        reasons[role] = verdict.reasons
        if frame is not None:
            if isinstance(frame.stamp_s, (int, float)) and math.isfinite(frame.stamp_s):
                stamps.append(float(frame.stamp_s))
            previous = last_used.get(role)
            any_new = any_new or previous is None or frame.sequence > previous
    if not any_new:
        reasons = {role: reason | (FrameRefusal.REUSED if frames[role] is not None else 0)
                   for role, reason in reasons.items()}
    skew = (max(stamps) - min(stamps)) if len(stamps) >= 2 else math.nan
    if len(stamps) >= 2 and skew > limits.max_view_skew_s:
        reasons = {role: reason | FrameRefusal.SKEW for role, reason in reasons.items()}
    admissible = not any(reasons.values())
    return ViewsVerdict(admissible, reasons, min(stamps) if admissible else math.nan, skew)


def check_roles(roles: Sequence[str]) -> None:
    for role in roles:
        if role not in ROLES:
            raise ValueError(f"camera role must be one of {ROLES}, got {role!r}")
