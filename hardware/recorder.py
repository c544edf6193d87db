"""The trial recorder: one real-robot trial in one append-only file that survives a kill -9.

Owns the per-sample schema (`SCHEMA`, one row per 250 Hz control sample), the file format, the writer
(`TrialRecorder`), the reader (`read_trial` -> `Trial`) and `trace_fields`, which maps the shield's `Trace`
onto the schema's names. It imports no JAX (the robot loop runs it) and knows nothing of drivers, the
loop or the report (`hardware.report` builds Table 4 from a folder of these files).

File format (little-endian throughout):

* `FILE_MAGIC` (14 bytes, `b"PACO-TRIAL v1\\n"`), then a sequence of frames. A frame is
  `FRAME_SYNC` (4 bytes) | kind (1 byte) | payload length (uint32) | CRC-32 (uint32) | payload, with the
  CRC taken over kind, length and payload (`zlib.crc32`).
* Kinds: `H` header, UTF-8 JSON, always the first frame; `S` samples, the raw bytes of a run of rows of
  the packed structured dtype that the header's `schema` describes; `E` an event, JSON
  `{"time_s", "kind", "data"}`; `F` the footer, JSON outcome, written only by `close(outcome)`.
* The reader trusts the header's schema, not this module's, so an old file still reads after the schema
  grows. It stops at the first frame that is short, fails its CRC or lacks the sync bytes, and reports the
  bytes it discarded (`Trial.discarded_bytes`, `Trial.tail_error`). A file without a footer is a cut
  trial (`Trial.outcome is None`).

Why it survives a kill: the file descriptor is unbuffered (`os.write`); rows wait in an in-memory block
that is written as one frame every `flush_every_samples` rows or once `flush_interval_s` of the
recorder's clock has passed since the last write, whichever comes first. Bytes handed to the kernel
survive the death of the process, so a kill -9 loses only the rows of the block not yet written (under
half a second at the defaults) and at worst tears the frame being written, which the reader discards. A
background thread calls `os.fsync` every `fsync_interval_s`, so a power cut loses at most about that much
more, and the 250 Hz loop never waits on the disk. The file is opened with `O_EXCL`: a trial never
overwrites an earlier one.

Values are recorded as given, non-finite ones included (they are evidence of what the loop saw); the
recorder sets bit i of the row's `nonfinite_mask` when field i of `SCHEMA` held a NaN or an infinity.
Wrong names, shapes or kinds of value raise `ValueError` naming the field.
"""

from __future__ import annotations

import dataclasses
import datetime
import enum
import json
import math
import numbers
import os
import struct
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Optional

import numpy as np

from paco_jax.config import GovernorEvent

FORMAT_VERSION = 1
FILE_MAGIC = b"PACO-TRIAL v1\n"
FRAME_SYNC = b"\xa5PTR"
FRAME_HEAD = struct.Struct("<4scII")  # sync, kind, payload length, crc32
MAX_PAYLOAD_BYTES = 1 << 26  # a longer length field can only be corruption


class Field(NamedTuple):
    name: str
    shape: tuple
    dtype: str  # numpy dtype string, explicit byte order
    unit: str


_F, _I, _B = "<f8", "<i4", "|b1"
_AXES = (6,)

# One row per control sample, in this order. The loop fills every field on every sample (a quantity it
# does not have that sample is NaN for a float, -1 for an id). Units: SI, poses as (x, y, z, rx, ry, rz).
SCHEMA: tuple[Field, ...] = (
    Field("time_s", (), _F, "s, loop clock at the start of the sample"),
    Field("loop_period_s", (), _F, "s, since the previous sample started"),
    Field("compute_time_s", (), _F, "s, from sample start to command sent"),
    Field("deadline_overrun", (), _B, "bool, compute time exceeded the control period"),
    Field("wrench", _AXES, _F, "N, N m (Fx, Fy, Fz, Tx, Ty, Tz), tool frame, bias removed"),
    Field("wrench_stamp_s", (), _F, "s, loop clock when the wrench was received"),
    Field("wrench_age_s", (), _F, "s, time_s - wrench_stamp_s"),
    Field("tcp_pose", _AXES, _F, "m, rad (rotation vector), measured TCP in the base frame"),
    Field("commanded_pose", _AXES, _F, "m, rad, servo target sent this sample (last target if none sent)"),
    Field("admittance_offset", _AXES, _F, "m, rad, x_k: admittance offset from the reference"),
    Field("admittance_velocity", _AXES, _F, "m/s, rad/s, v_k"),
    Field("proposal_present", (), _B, "bool, a proposal arrived this sample"),
    Field("proposal_source_id", (), _I, "id of the source of the schedule used, -1 none"),
    Field("proposal_freshness_s", (), _F, "s, age of the proposal whose schedule is used"),
    Field("accepted", (), _B, "bool, the proposal received this sample passed the gate"),
    Field("latched", (), _B, "bool, the candidate is the cached proposal"),
    Field("gate_reasons", (), _I, "GateReason bit mask"),
    Field("candidate", (), _I, "CandidateKind of theta^0_k"),
    Field("mass", _AXES, _F, "kg, kg m^2, applied M_k"),
    Field("damping", _AXES, _F, "N s/m, N m s/rad, applied D_k"),
    Field("stiffness", _AXES, _F, "N/m, N m/rad, applied K_k"),
    Field("tank_energy", (), _F, "J, E_k"),
    Field("beta", (), _F, "1, tank scale beta_k"),
    Field("margin_min", (), _F, "N s/m, min_i rho_k,i"),
    Field("residual", (), _F, "J, epsilon_k of Eq. 6"),
    Field("governor_mode", (), _I, "GovernorMode h_k"),
    Field("governor_events", (), _I, "GovernorEvent bit mask"),
    Field("velocity_scale", (), _F, "1, governor velocity scale"),
    Field("stage", (), _I, "task stage after this sample"),
    Field("binding", (), _I, "committed binding after this sample, -1 none"),
    Field("command_status", (), _I, "CommandStatus of this sample's robot command"),
    Field("insertion_depth_m", (), _F, "m, along the task frame's insertion axis, positive in"),
    Field("lateral_error_m", (), _F, "m, distance from the port axis in the task frame"),
)
# Written by the recorder itself, never by the caller.
NONFINITE_FIELD = Field("nonfinite_mask", (), "<u8", "bit i: SCHEMA[i] held a NaN or an infinity")
FIELD_NAMES = tuple(field.name for field in SCHEMA)
assert len(SCHEMA) <= 64, "nonfinite_mask has 64 bits"

_HARD = int(GovernorEvent.HARD_FORCE | GovernorEvent.HARD_TORQUE)
_SOFT = int(GovernorEvent.SOFT_FORCE | GovernorEvent.SOFT_TORQUE)
_INT32_RANGE = (-(2 ** 31), 2 ** 31 - 1)
_RESERVED_HEADER_KEYS = ("format", "format_version", "schema", "units", "started_utc", "started_unix_s",
                         "flush_every_samples", "flush_interval_s", "fsync_interval_s")
OUTCOME_FLAGS = ("task_success", "physical_success")
OUTCOME_MEASURES = ("final_lateral_error_m", "final_depth_m", "peak_lateral_force_n")
OUTCOME_COUNTS = ("hard_violations", "soft_violations")


def record_dtype(schema) -> np.dtype:
    """The packed structured dtype of one row for a schema of `Field`s (or of [name, shape, dtype, unit])."""
    return np.dtype([(name, np.dtype(dtype), tuple(shape)) for name, shape, dtype, _unit in schema])


RECORD_DTYPE = record_dtype(SCHEMA + (NONFINITE_FIELD,))


# --- JSON ------------------------------------------------------------------------------------------------

def _jsonable(value, where: str):
    """`value` as plain JSON types; dataclasses (ShieldConfig) as dicts, enums by value, arrays as lists.
    Non-finite floats become the strings 'nan', 'inf', '-inf' (JSON has no such numbers)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return _jsonable(value.value, where)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        value = float(value)
        return value if math.isfinite(value) else repr(value)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), where)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name), f"{where}.{f.name}") for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{where}: keys must be strings, got {key!r}")
            out[key] = _jsonable(item, f"{where}.{key}")
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(item, f"{where}[{i}]") for i, item in enumerate(value)]
    raise ValueError(f"{where}: cannot record a {type(value).__name__} (need JSON-like data)")


def _json_bytes(value) -> bytes:
    return json.dumps(value, allow_nan=False, separators=(",", ":")).encode("utf-8")


def encode_frame(kind: bytes, payload: bytes) -> bytes:
    """One frame of this file format (sync, kind, length, CRC-32, payload); `hardware.video` writes a trial's
    camera streams in the same framing."""
    head = kind + struct.pack("<I", len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return FRAME_HEAD.pack(FRAME_SYNC, kind, len(payload), crc) + payload


# --- validation of one sample ----------------------------------------------------------------------------

def _checker(field: Field) -> Callable[[Any], tuple[Any, bool]]:
    """A function value -> (value to store, any non-finite entry), raising ValueError naming the field.
    Plain Python and NumPy scalars take a fast path (the loop appends 250 rows a second)."""
    name, shape, kind = field.name, field.shape, np.dtype(field.dtype).kind
    prefix = f"TrialRecorder.append: field {name!r}"

    def check_array(value):
        array = np.asarray(value)
        if array.shape != shape:
            raise ValueError(f"{prefix} must have shape {shape}, got {array.shape}")
        got = array.dtype.kind
        if kind == "f":
            if got not in "fiu":
                raise ValueError(f"{prefix} must be real numbers, got dtype {array.dtype}")
            return array, got == "f" and not bool(np.isfinite(array).all())
        if kind == "i":
            if got not in "iu":
                raise ValueError(f"{prefix} must be an integer, got dtype {array.dtype}")
            if not _INT32_RANGE[0] <= int(array) <= _INT32_RANGE[1]:
                raise ValueError(f"{prefix} must fit int32 [{_INT32_RANGE[0]}, {_INT32_RANGE[1]}], got {int(array)}")
            return array, False
        if got != "b":  # bool: 0/1 integers are refused, so a swapped argument cannot pass as a flag
            raise ValueError(f"{prefix} must be a bool, got dtype {array.dtype}")
        return array, False

    if shape:
        return check_array
    if kind == "f":
        def check_real(value):
            if isinstance(value, float):  # Python float and np.float64
                return value, not math.isfinite(value)
            return check_array(value)
        return check_real
    if kind == "i":
        def check_integer(value):
            if isinstance(value, int) and not isinstance(value, bool) and _INT32_RANGE[0] <= value <= _INT32_RANGE[1]:
                return value, False
            return check_array(value)
        return check_integer

    def check_bool(value):
        if isinstance(value, (bool, np.bool_)):
            return value, False
        return check_array(value)
    return check_bool


_CHECKERS = tuple((index, field.name, _checker(field)) for index, field in enumerate(SCHEMA))


# --- the writer ------------------------------------------------------------------------------------------

class _Syncer(threading.Thread):
    """Calls os.fsync on the recorder's descriptor every `interval_s` when new bytes were written."""

    def __init__(self, recorder: "TrialRecorder", interval_s: float):
        super().__init__(name="trial-recorder-fsync", daemon=True)
        self._recorder, self._interval_s = recorder, interval_s
        self.stopping = threading.Event()
        self.error: Optional[OSError] = None

    def run(self):
        synced = 0
        while not self.stopping.wait(self._interval_s):
            written = self._recorder.bytes_written
            if written != synced:
                try:
                    os.fsync(self._recorder._fd)
                except OSError as error:  # reported by the next append/close, never swallowed
                    self.error = error
                    return
                synced = written


class TrialRecorder:
    """Writes one trial to `path` (created; an existing file is never overwritten).

    `header` must hold `trial_id` and `method` (non-empty strings); `pair_id`, `config` (a dict or a
    dataclass such as ShieldConfig), `calibration`, `seed` and `git` are recorded when given, as is anything
    else JSON-like. Use as a context manager or call `close`; leaving the `with` block without `close`
    writes a `recorder_closed_without_outcome` event and no footer, so the trial reads as cut.

    `append(**fields)` takes one value per `SCHEMA` name; `event(kind, time_s, **data)` records a text
    event (calibration loaded, servo entered, stop reason); `close(outcome)` writes the footer.
    """

    def __init__(self, path, header: Mapping[str, Any], *, flush_every_samples: int = 125,
                 flush_interval_s: float = 0.5, fsync_interval_s: Optional[float] = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        if not (isinstance(flush_every_samples, int) and flush_every_samples >= 1):
            raise ValueError(f"TrialRecorder.flush_every_samples must be an integer >= 1, got {flush_every_samples}")
        if not (isinstance(flush_interval_s, numbers.Real) and 0 < flush_interval_s <= 1.0):
            raise ValueError(f"TrialRecorder.flush_interval_s must be in (0, 1] s (at most the last second may be "
                             f"lost), got {flush_interval_s}")
        if fsync_interval_s is not None and not (isinstance(fsync_interval_s, numbers.Real) and fsync_interval_s > 0):
            raise ValueError(f"TrialRecorder.fsync_interval_s must be > 0 or None, got {fsync_interval_s}")
        self.path = Path(path)
        self._header = self._full_header(header, flush_every_samples, flush_interval_s, fsync_interval_s)
        self._clock = clock
        self._flush_interval_s = float(flush_interval_s)
        self._block = np.zeros(flush_every_samples, dtype=RECORD_DTYPE)
        self._columns = tuple(self._block[name] for name in FIELD_NAMES)  # views: a row is written field by field
        self._nonfinite_column = self._block["nonfinite_mask"]
        self._pending = 0
        self._summary = _RunningSummary()
        self.bytes_written = 0
        self._closed = False
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        try:
            self._write(FILE_MAGIC + encode_frame(b"H", _json_bytes(self._header)))
            os.fsync(self._fd)  # the header is what makes the file readable at all: on disk before sample one
        except BaseException:
            os.close(self._fd)
            raise
        self._last_flush = clock()
        self._syncer = _Syncer(self, fsync_interval_s) if fsync_interval_s is not None else None
        if self._syncer is not None:
            self._syncer.start()

    @staticmethod
    def _full_header(header, flush_every_samples, flush_interval_s, fsync_interval_s) -> dict:
        if not isinstance(header, Mapping):
            raise ValueError(f"TrialRecorder.header must be a dict, got {type(header).__name__}")
        for key in ("trial_id", "method"):
            if not (isinstance(header.get(key), str) and header[key]):
                raise ValueError(f"TrialRecorder.header[{key!r}] must be a non-empty string, got {header.get(key)!r}")
        clash = [key for key in _RESERVED_HEADER_KEYS if key in header]
        if clash:
            raise ValueError(f"TrialRecorder.header: {clash} are written by the recorder, do not pass them")
        now = datetime.datetime.now(datetime.timezone.utc)
        full = _jsonable(dict(header), "TrialRecorder.header")
        full.update({
            "format": "paco-trial", "format_version": FORMAT_VERSION,
            "schema": [[f.name, list(f.shape), f.dtype, f.unit] for f in SCHEMA + (NONFINITE_FIELD,)],
            "units": {f.name: f.unit for f in SCHEMA},
            "started_utc": now.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "started_unix_s": now.timestamp(),
            "flush_every_samples": flush_every_samples, "flush_interval_s": float(flush_interval_s),
            "fsync_interval_s": None if fsync_interval_s is None else float(fsync_interval_s),
        })
        return full

    # The loop calls these.

    def append(self, **fields) -> None:
        """Record one control sample: every `SCHEMA` name exactly once. Raises ValueError naming the field
        (missing, unknown, wrong shape or kind) without recording anything; NaN and inf are recorded and
        flagged in `nonfinite_mask`."""
        self._check_open()
        if len(fields) != len(FIELD_NAMES) or fields.keys() != _NAME_SET:
            missing = [name for name in FIELD_NAMES if name not in fields]
            unknown = sorted(set(fields) - _NAME_SET)
            raise ValueError(f"TrialRecorder.append: missing fields {missing}, unknown fields {unknown}")
        checked, mask = [], 0
        for index, name, check in _CHECKERS:
            value, nonfinite = check(fields[name])
            checked.append(value)
            if nonfinite:
                mask |= 1 << index
        row = self._pending
        for column, value in zip(self._columns, checked):
            column[row] = value
        self._nonfinite_column[row] = mask
        self._pending += 1
        self._summary.add(fields)
        if self._pending == len(self._block) or self._clock() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def event(self, kind: str, time_s: float, **data) -> None:
        """Record a text event at loop time `time_s` (written at once, after the rows before it)."""
        self._check_open()
        if not (isinstance(kind, str) and kind):
            raise ValueError(f"TrialRecorder.event: kind must be a non-empty string, got {kind!r}")
        if not (isinstance(time_s, numbers.Real) and math.isfinite(time_s)):
            raise ValueError(f"TrialRecorder.event({kind!r}): time_s must be a finite number, got {time_s!r}")
        record = {"time_s": float(time_s), "kind": kind, "data": _jsonable(data, f"TrialRecorder.event({kind!r})")}
        self.flush()
        self._write(encode_frame(b"E", _json_bytes(record)))

    def flush(self) -> None:
        """Hand the pending rows to the kernel now (one `S` frame)."""
        self._check_open()
        if self._pending:
            self._write(encode_frame(b"S", self._block[:self._pending].tobytes()))
            self._pending = 0
        self._last_flush = self._clock()

    def summary(self) -> dict:
        """What the rows so far say about the outcome: the `OUTCOME_MEASURES` and `OUTCOME_COUNTS` keys
        (last finite lateral error and depth, peak finite lateral force |(Fx, Fy)|, samples with HARD_* and
        SOFT_* governor events), plus `samples`."""
        return self._summary.as_dict()

    def close(self, outcome: Optional[Mapping[str, Any]] = None) -> None:
        """Flush, write the footer if `outcome` is given, fsync and close. A second call does nothing.

        `outcome` needs `task_success` and `physical_success` (bools) and `stop_reason` (a string);
        `final_lateral_error_m`, `final_depth_m`, `peak_lateral_force_n` (finite floats) and
        `hard_violations`, `soft_violations` (ints >= 0) default to `summary()`. Other JSON-like keys are
        kept. A bad outcome raises ValueError before anything is written, leaving the recorder open."""
        if self._closed:
            return
        footer = None if outcome is None else self._full_outcome(outcome)
        self.flush()
        if footer is not None:
            self._write(encode_frame(b"F", _json_bytes(footer)))
        self._closed = True
        if self._syncer is not None:
            self._syncer.stopping.set()
            self._syncer.join()
        try:
            os.fsync(self._fd)
        finally:
            os.close(self._fd)
        if self._syncer is not None and self._syncer.error is not None:
            raise self._syncer.error

    def __enter__(self) -> "TrialRecorder":
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if self._closed:
            return
        reason = "no outcome given" if exc_type is None else f"{exc_type.__name__}: {exc}"
        try:
            self.event("recorder_closed_without_outcome", self._summary.last_time_s, reason=reason)
        finally:
            self.close(None)

    # Internals.

    def _full_outcome(self, outcome) -> dict:
        if not isinstance(outcome, Mapping):
            raise ValueError(f"TrialRecorder.close: outcome must be a dict, got {type(outcome).__name__}")
        full = {**self._summary.as_dict(), **_jsonable(dict(outcome), "TrialRecorder.close.outcome")}
        for key in OUTCOME_FLAGS:
            if not isinstance(outcome.get(key), (bool, np.bool_)):
                raise ValueError(f"TrialRecorder.close: outcome[{key!r}] must be a bool, got {outcome.get(key)!r}")
        if not isinstance(outcome.get("stop_reason"), str):
            raise ValueError(f"TrialRecorder.close: outcome['stop_reason'] must be a string, got "
                             f"{outcome.get('stop_reason')!r}")
        for key in OUTCOME_MEASURES:
            if not (isinstance(full[key], (int, float)) and not isinstance(full[key], bool)
                    and math.isfinite(full[key])):
                raise ValueError(f"TrialRecorder.close: outcome[{key!r}] must be a finite number (no finite "
                                 f"value was recorded, so pass it), got {full[key]!r}")
        for key in OUTCOME_COUNTS:
            if not (isinstance(full[key], int) and not isinstance(full[key], bool) and full[key] >= 0):
                raise ValueError(f"TrialRecorder.close: outcome[{key!r}] must be an integer >= 0, got {full[key]!r}")
        return full

    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"TrialRecorder({self.path}): already closed")
        if self._syncer is not None and self._syncer.error is not None:
            raise self._syncer.error

    def _write(self, data: bytes):
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            self.bytes_written += written


_NAME_SET = frozenset(FIELD_NAMES)


class _RunningSummary:
    """Running outcome figures, updated per appended row in O(1)."""

    def __init__(self):
        self.samples = 0
        self.last_time_s = 0.0
        self.lateral_error_m = math.nan
        self.depth_m = math.nan
        self.peak_lateral_force_n = math.nan
        self.hard = 0
        self.soft = 0

    def add(self, fields):
        self.samples += 1
        time_s = float(fields["time_s"])
        if math.isfinite(time_s):
            self.last_time_s = time_s
        for attribute, key in (("lateral_error_m", "lateral_error_m"), ("depth_m", "insertion_depth_m")):
            value = float(fields[key])
            if math.isfinite(value):
                setattr(self, attribute, value)
        wrench = fields["wrench"]
        force = math.hypot(float(wrench[0]), float(wrench[1]))
        if math.isfinite(force) and not force <= self.peak_lateral_force_n:  # NaN start: first finite wins
            self.peak_lateral_force_n = force
        events = int(fields["governor_events"])
        self.hard += bool(events & _HARD)
        self.soft += bool(events & _SOFT)

    def as_dict(self) -> dict:
        return {"final_lateral_error_m": self.lateral_error_m, "final_depth_m": self.depth_m,
                "peak_lateral_force_n": self.peak_lateral_force_n, "hard_violations": self.hard,
                "soft_violations": self.soft, "samples": self.samples}


def trace_fields(trace) -> dict:
    """The `SCHEMA` fields that one shield `Trace` (`paco_jax.types.Trace`, numpy or JAX) provides; the loop
    adds timing, wrench, poses, admittance state, `proposal_present`, command status and task-frame errors."""
    return {
        "proposal_source_id": np.int32(trace.source_id), "proposal_freshness_s": float(trace.freshness_s),
        "accepted": np.bool_(trace.accepted), "latched": np.bool_(trace.latched),
        "gate_reasons": np.int32(trace.gate_reasons), "candidate": np.int32(trace.candidate),
        "mass": np.asarray(trace.theta.mass, np.float64), "damping": np.asarray(trace.theta.damping, np.float64),
        "stiffness": np.asarray(trace.theta.stiffness, np.float64), "tank_energy": float(trace.tank_energy),
        "beta": float(trace.beta), "margin_min": float(trace.margin_min), "residual": float(trace.residual),
        "governor_mode": np.int32(trace.governor_mode), "governor_events": np.int32(trace.governor_events),
        "velocity_scale": float(trace.velocity_scale), "stage": np.int32(trace.stage),
        "binding": np.int32(trace.binding),
    }


# --- the reader ------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Event:
    time_s: float
    kind: str
    data: dict


@dataclasses.dataclass(frozen=True)
class Trial:
    """One trial as read back. `samples` maps every schema name (and `nonfinite_mask`) to an array with the
    row axis first; `outcome` is None for a cut trial (no footer)."""

    path: Path
    header: dict
    samples: dict
    events: tuple
    outcome: Optional[dict]
    discarded_bytes: int  # bytes after the last good frame (a torn or garbage tail)
    tail_error: Optional[str]  # why reading stopped early, None when the file ended cleanly

    @property
    def cut(self) -> bool:
        return self.outcome is None

    @property
    def method(self) -> str:
        return self.header["method"]

    @property
    def num_samples(self) -> int:
        return len(self.samples["nonfinite_mask"])

    def nonfinite_counts(self) -> dict:
        """Rows in which each schema field held a non-finite value (fields that never did are left out)."""
        names = [name for name, *_ in self.header["schema"] if name != "nonfinite_mask"]
        mask = self.samples["nonfinite_mask"]
        counts = {name: int(np.count_nonzero(mask & np.uint64(1 << i))) for i, name in enumerate(names)}
        return {name: count for name, count in counts.items() if count}


def _parse_schema(path: Path, header: dict) -> np.dtype:
    schema = header.get("schema")
    try:
        dtype = record_dtype(schema)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: header schema is not a list of [name, shape, dtype, unit]: {error}") from None
    if "nonfinite_mask" not in dtype.names:
        raise ValueError(f"{path}: header schema has no nonfinite_mask field")
    return dtype


def read_trial(path) -> Trial:
    """Read a trial file; stops cleanly at a torn or corrupt tail and says how many bytes it discarded.

    Raises FileNotFoundError for a missing file and ValueError naming the path when the file is not a trial
    record or its header frame is unreadable (then nothing in it can be interpreted)."""
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(FILE_MAGIC):
        raise ValueError(f"{path}: not a trial record (does not start with {FILE_MAGIC!r})")
    offset = len(FILE_MAGIC)
    frames, offset, tail_error = scan_frames(data, offset)
    if not frames or frames[0][0] != b"H":
        raise ValueError(f"{path}: header frame missing or unreadable ({tail_error or 'first frame is not H'})")
    try:
        header = json.loads(frames[0][1])
    except ValueError as error:
        raise ValueError(f"{path}: header frame is not JSON: {error}") from None
    dtype = _parse_schema(path, header)
    blocks, events, outcome = [], [], None
    for index, (kind, payload, _start) in enumerate(frames[1:], start=1):
        if outcome is not None:
            tail_error = tail_error or f"frame {index} follows the footer"
            offset = frames[index][2]
            break
        if kind == b"S":
            if len(payload) % dtype.itemsize:
                tail_error, offset = f"sample frame {index} is not a whole number of rows", frames[index][2]
                break
            blocks.append(payload)
        elif kind == b"E":
            record = json.loads(payload)
            events.append(Event(record["time_s"], record["kind"], record["data"]))
        elif kind == b"F":
            outcome = json.loads(payload)
        else:
            tail_error, offset = f"frame {index} has unknown kind {kind!r}", frames[index][2]
            break
    rows = np.frombuffer(b"".join(blocks), dtype=dtype)
    samples = {name: np.array(rows[name]) for name in dtype.names}
    return Trial(path=path, header=header, samples=samples, events=tuple(events), outcome=outcome,
                 discarded_bytes=len(data) - offset, tail_error=tail_error)


def scan_frames(data: bytes, offset: int):
    """Good frames from `offset` on as (kind, payload, start offset), the offset after the last good one,
    and why reading stopped (None at a clean end of file)."""
    frames = []
    while offset < len(data):
        if len(data) - offset < FRAME_HEAD.size:
            return frames, offset, f"torn frame head at byte {offset}"
        sync, kind, length, crc = FRAME_HEAD.unpack_from(data, offset)
        if sync != FRAME_SYNC:
            return frames, offset, f"no frame sync at byte {offset}"
        if length > MAX_PAYLOAD_BYTES:
            return frames, offset, f"implausible frame length {length} at byte {offset}"
        start = offset + FRAME_HEAD.size
        if len(data) - start < length:
            return frames, offset, f"torn frame at byte {offset}: needs {length} payload bytes, {len(data) - start} left"
        payload = data[start:start + length]
        if zlib.crc32(payload, zlib.crc32(kind + struct.pack("<I", length))) != crc:
            return frames, offset, f"CRC mismatch in frame at byte {offset}"
        frames.append((kind, payload, offset))
        offset = start + length
    return frames, offset, None
