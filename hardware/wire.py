"""The proposal service's wire format: what crosses the network between the robot loop and a proposal server.

Owns the message types (`Hello`, `Welcome`, `ObservationRequest`, the proposal reply and the error reply),
their msgpack codec with every field checked (`encode_*` / `decode_*`, raising `WireError` that names the
field and the limit), the limits (`WireLimits`) and the shared secret's form (`read_token`,
`is_loopback_host`). What travels is the shared `paco_jax.observation.Observation` (its sensed fields) and,
only to an oracle source, its `TaskTruth`; decoding builds an `Observation` again, with numpy values as the
robot loop builds them (`hardware.loop.source_observation`). No I/O beyond reading a token file, no sockets,
no JAX: `hardware.proposal_server` and `hardware.remote_service` carry these bytes.

Transport: one WebSocket connection (subprotocol `SUBPROTOCOL`), one binary message per frame, each
message one msgpack map with string keys and a `type`. A text frame, a message that is not one complete
msgpack map (truncated, trailing bytes, ext types), a field of the wrong kind or shape, an unknown field,
or any non-finite float is refused: nothing in this format may be NaN or infinite. Numbers are msgpack
floats (an integer is accepted where a float is asked), integers are int32 unless said, booleans are
msgpack booleans (0/1 are not booleans).

Messages, in the order a connection sees them:

    client -> server  {"type": "hello", "version": 1, "source": NAME, "client": TEXT}
    server -> client  {"type": "welcome", "version": 1, "source": NAME, "oracle": BOOL,
                       "limits": {"max_message_bytes": INT, "max_requests_per_s": FLOAT, "burst": INT,
                                  "max_frames": INT, "max_frame_side": INT}}
    client -> server  {"type": "observe", "id": UINT63, "sensed": SENSED[, "truth": TRUTH]}
    server -> client  {"type": "proposal", "id": UINT63, "proposal": PROPOSAL}
    either way        {"type": "error", "id": UINT63 | nil, "code": CODE, "field": TEXT | nil, "message": TEXT}

    SENSED    the sensed fields of `Observation` (task frame, m / rad, N / N m, s), each key always present:
              {"time_s": F, "dt_s": F, "wrench": [F x 6] | nil, "wrench_stamp_s": F | nil,
               "pose": [F x 6], "reference": [F x 6], "port_position": [F x 6], "port_velocity": [F x 6],
               "theta": {"mass": [F x 6], "damping": [F x 6], "stiffness": [F x 6]},
               "stage": I, "binding": I, "goal_reached": B, "depth_estimate": F, "governor_mode": I,
               "tank_energy": F, "believed_ports": [[F, F, F], ...] (1..max_ports rows),
               "port_present": [B, ...] (one per believed port),
               "program_target": I, "context_id": I,
               "frames": {NAME: {"shape": [H, W, C], "data": BIN}} (uint8, row-major; {} for none),
               "frames_time_s": F | nil, "instruction_tokens": [I, ...] | nil,
               "instruction_embedding": [F, ...] | nil, "loop_time_s": F | nil, "instruction": TEXT | nil}
    TRUTH     `TaskTruth` (oracle sources only):
              {"target_port": I, "material": I, "force_limit_n": F, "port_positions": [[F, F, F], ...],
               "fixture_shift": [F x 3], "instruction_valid": B}  (the last two optional: zeros and true)
    PROPOSAL  {"binding": I, "stage": I, "recovery_cue": B, "mass": [F x 6], "damping": [F x 6],
               "stiffness": [F x 6][, "target_offset": [F x 3]][, "context_id": I][, "binding_valid": B]}

What nil means, each way: the loop's "nothing measured" (a wrench with a non-finite entry, a stamp of -inf)
travels as nil and comes back as NaN x 6 and -inf; an unset `frames_time_s` / `loop_time_s` (NaN) and an
absent instruction travel as nil and come back as NaN / None. `frames` carries uint8 images: an
`hardware.cameras.RGBDFrame` (the robot's vision client) travels as its colour image under its role (its
depth does not travel in this version), a plain (H, W, C) uint8 array as it is; the server's source sees
name -> read-only (H, W, C) uint8 arrays, or `frames=None` when none were sent. `instruction` is the
instruction's text (the `Observation` holds its tokens and embedding; the text travels beside it, in
`ObservationRequest.instruction`).

`time_s` is the robot's loop clock, passed through for the source; the server's clock is never compared
with it (the robot stamps issue and receipt itself). The truth is the task's privileged part (the port the
instruction names, the part's material and admissible force, the true port positions): the server's welcome
says whether its source is an oracle, the client sends the truth only to an oracle (`encode_observation`
with `oracle=False` never writes it), and a server refuses it for any other source, so a non-oracle source
is never handed it (its `Observation.truth` is None, as in-process). Error codes: `ERROR_CODES`.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import os
import re
import socket
import stat
from pathlib import Path
from typing import Mapping, Optional, Tuple

import msgpack
import numpy as np

from hardware.cameras import RGBDFrame
from paco_jax.observation import Observation, TaskTruth
from paco_jax.types import Schedule

PROTOCOL_VERSION = 1
SUBPROTOCOL = "paco-proposal.v1"
TOKEN_ENV = "PACO_PROPOSAL_TOKEN"
MIN_TOKEN_CHARS = 16

ERROR_CODES = (
    "malformed",  # not one msgpack map, truncated, trailing bytes, wrong kind/shape, unknown field
    "nonfinite",  # a NaN or an infinity anywhere
    "oversized",  # over a size or count limit (the message, a frame, the port count, a text)
    "protocol",  # wrong type at this point, wrong version, no hello
    "privileged",  # the task's truth sent to a non-oracle source, or missing for an oracle
    "unknown_source",  # the hello names a source the server does not serve
    "rate_limited",  # over the connection's request rate
    "source_failed",  # the source raised or answered the wrong number of replies
    "invalid_reply",  # the source's reply is not a proposal (wrong shape, non-finite)
)

_INT32 = (-(2 ** 31), 2 ** 31 - 1)
_ID_RANGE = (0, 2 ** 63 - 1)
_NAME = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")
_FRAME_NAME = re.compile(r"^[A-Za-z0-9_]{1,32}$")
_FRAME_CHANNELS = (1, 3, 4)
_AXES6 = ("pose", "reference", "port_position", "port_velocity")
_SCHEDULE_PARTS = ("mass", "damping", "stiffness")
_TRUTH_FIELDS = ("target_port", "material", "force_limit_n", "port_positions")


class WireError(ValueError):
    """A message refused: `code` (one of `ERROR_CODES`), the field it concerns (dotted path, or None) and a
    message that names the field and the limit. `request_id` is the message's id when it could be read."""

    def __init__(self, code: str, message: str, *, field: Optional[str] = None, request_id: Optional[int] = None):
        assert code in ERROR_CODES, code
        super().__init__(message)
        self.code, self.field, self.request_id = code, field, request_id


@dataclasses.dataclass(frozen=True)
class WireLimits:
    """What a message may hold. The server advertises `max_message_bytes`, `max_frames` and `max_frame_side`
    in its welcome; both sides refuse anything larger."""

    max_message_bytes: int = 1 << 20
    max_ports: int = 16
    max_frames: int = 4
    max_frame_side: int = 512
    max_text_chars: int = 512
    max_tokens: int = 256  # instruction_tokens entries
    max_embedding: int = 4096  # instruction_embedding entries

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"WireLimits.{field.name} must be an integer >= 1, got {value!r}")
        if self.max_message_bytes < 4096:
            raise ValueError(f"WireLimits.max_message_bytes must be >= 4096 (an observation without frames), got "
                             f"{self.max_message_bytes}")


DEFAULT_LIMITS = WireLimits()


# --------------------------------------------------------------------------------------------- the types

@dataclasses.dataclass(frozen=True)
class ObservationRequest:
    """One observation as the server reads it: `observation.truth` is None unless the source is an oracle."""

    request_id: int
    observation: Observation
    instruction: Optional[str] = None  # the instruction's text, where the robot sends it


@dataclasses.dataclass(frozen=True)
class Hello:
    source: str
    client: str
    version: int = PROTOCOL_VERSION


@dataclasses.dataclass(frozen=True)
class Welcome:
    source: str
    oracle: bool
    max_message_bytes: int
    max_requests_per_s: float
    burst: int
    max_frames: int
    max_frame_side: int
    version: int = PROTOCOL_VERSION


@dataclasses.dataclass(frozen=True)
class ProposalReply:
    request_id: int
    proposal: dict  # the keys of hardware.sources.proposal_from_reply, checked: 6 finite floats per schedule part


@dataclasses.dataclass(frozen=True)
class ErrorReply:
    request_id: Optional[int]
    code: str
    field: Optional[str]
    message: str


# --------------------------------------------------------------------------------------------- packing

def _pack(message: dict) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def _refuse_ext(code, data):
    raise WireError("malformed", f"msgpack extension type {code} is not part of this format")


def unpack(data, limits: WireLimits = DEFAULT_LIMITS, *, expect: Optional[Tuple[str, ...]] = None) -> dict:
    """One message as a dict with a string `type`; refuses a text frame, an oversized, truncated or
    trailing-byte message, ext types, and a `type` outside `expect`."""
    if isinstance(data, str):
        raise WireError("malformed", "a text frame: this protocol sends binary msgpack frames only")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("malformed", f"a message must be bytes, got {type(data).__name__}")
    if len(data) > limits.max_message_bytes:
        raise WireError("oversized", f"message of {len(data)} bytes exceeds the limit of {limits.max_message_bytes} bytes")
    try:
        message = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True, ext_hook=_refuse_ext,
                                  max_map_len=64,
                                  max_array_len=max(4096, limits.max_ports, limits.max_tokens, limits.max_embedding))
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("malformed", "trailing bytes after one msgpack message") from None
    except (ValueError, TypeError, OverflowError, RecursionError, msgpack.UnpackException) as error:
        raise WireError("malformed", f"not one complete msgpack message (truncated or corrupt): {error}") from None
    if not isinstance(message, dict):
        raise WireError("malformed", f"a message must be a msgpack map, got {type(message).__name__}")
    kind = message.get("type")
    if not isinstance(kind, str):
        raise WireError("malformed", "field 'type' must be a string", field="type")
    if expect is not None and kind not in expect:
        raise WireError("protocol", f"expected a message of type {' or '.join(map(repr, expect))}, got {kind!r}",
                        field="type", request_id=_id_or_none(message))
    return message


def _id_or_none(message: dict) -> Optional[int]:
    value = message.get("id")
    return value if type(value) is int and _ID_RANGE[0] <= value <= _ID_RANGE[1] else None


# --------------------------------------------------------------------------------------------- field checks

class _Fields:
    """Reads the fields of one map, each named by its dotted path in errors; `done()` refuses leftovers."""

    def __init__(self, mapping, where: str, request_id: Optional[int] = None):
        if not isinstance(mapping, dict):
            raise WireError("malformed", f"field {where!r} must be a map, got {type(mapping).__name__}", field=where,
                            request_id=request_id)
        self.mapping, self.where, self.request_id, self.seen = mapping, where, request_id, set()

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, code: str, key: str, text: str) -> WireError:
        return WireError(code, f"field {self.path(key)!r} {text}", field=self.path(key), request_id=self.request_id)

    def get(self, key: str, *, optional: bool = False):
        self.seen.add(key)
        if key not in self.mapping:
            if optional:
                return None
            raise self.error("malformed", key, "is missing")
        return self.mapping[key]

    def integer(self, key: str, low: int = _INT32[0], high: int = _INT32[1], *, optional: bool = False):
        value = self.get(key, optional=optional)
        if value is None and optional:
            return None
        return self._integer(value, key, low, high)

    def _integer(self, value, key: str, low: int = _INT32[0], high: int = _INT32[1]) -> int:
        if type(value) is not int:
            raise self.error("malformed", key, f"must be an integer, got {type(value).__name__}")
        if not low <= value <= high:
            raise self.error("oversized", key, f"must be an integer in [{low}, {high}], got {value}")
        return value

    def boolean(self, key: str, *, optional: bool = False):
        value = self.get(key, optional=optional)
        if value is None and optional:
            return None
        if type(value) is not bool:
            raise self.error("malformed", key, f"must be a boolean, got {type(value).__name__}")
        return value

    def real(self, key: str, *, nullable: bool = False) -> Optional[float]:
        value = self.get(key)
        if value is None and nullable:
            return None
        return self._real(value, key)

    def _real(self, value, key: str) -> float:
        if type(value) not in (int, float):
            raise self.error("malformed", key, f"must be a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error("nonfinite", key, f"must be finite, got {value}")
        return value

    def vector(self, key: str, length: int, *, nullable: bool = False, optional: bool = False) -> Optional[np.ndarray]:
        value = self.get(key, optional=optional)
        if value is None and (nullable or optional):
            return None
        if not isinstance(value, list) or len(value) != length:
            got = f"{len(value)} entries" if isinstance(value, list) else type(value).__name__
            raise self.error("malformed", key, f"must be a list of {length} numbers, got {got}")
        return np.array([self._real(item, f"{key}[{index}]") for index, item in enumerate(value)], dtype=np.float64)

    def rows(self, key: str, limit: int) -> np.ndarray:
        """A list of 1 to `limit` rows of 3 finite numbers, as (P, 3) float64."""
        value = self.get(key)
        if not isinstance(value, list) or not 1 <= len(value) <= limit:
            got = f"{len(value)} rows" if isinstance(value, list) else type(value).__name__
            raise self.error("oversized" if isinstance(value, list) and value else "malformed", key,
                             f"must be a list of 1 to {limit} rows of 3 numbers, got {got}")
        rows = _Fields({f"{key}[{i}]": row for i, row in enumerate(value)}, self.where, self.request_id)
        return np.stack([rows.vector(f"{key}[{i}]", 3) for i in range(len(value))])

    def flags(self, key: str, count: int) -> np.ndarray:
        """A list of exactly `count` booleans, as (count,) bool."""
        value = self.get(key)
        if not isinstance(value, list) or len(value) != count:
            got = f"{len(value)} entries" if isinstance(value, list) else type(value).__name__
            raise self.error("malformed", key, f"must be a list of {count} booleans (one per believed port), got {got}")
        for i, item in enumerate(value):
            if type(item) is not bool:
                raise self.error("malformed", f"{key}[{i}]", f"must be a boolean, got {type(item).__name__}")
        return np.array(value, dtype=bool)

    def sequence(self, key: str, limit: int, *, integers: bool) -> Optional[np.ndarray]:
        """nil, or a list of at most `limit` numbers (int32 integers if `integers`)."""
        value = self.get(key)
        if value is None:
            return None
        if not isinstance(value, list):
            raise self.error("malformed", key, f"must be a list of numbers or nil, got {type(value).__name__}")
        if len(value) > limit:
            raise self.error("oversized", key, f"has {len(value)} entries, over the limit of {limit}")
        if integers:
            return np.array([self._integer(item, f"{key}[{i}]") for i, item in enumerate(value)], dtype=np.int32)
        return np.array([self._real(item, f"{key}[{i}]") for i, item in enumerate(value)], dtype=np.float32)

    def text(self, key: str, limit: int, *, nullable: bool = False) -> Optional[str]:
        value = self.get(key, optional=nullable)
        if value is None and nullable:
            return None
        if not isinstance(value, str):
            raise self.error("malformed", key, f"must be a string, got {type(value).__name__}")
        if len(value) > limit:
            raise self.error("oversized", key, f"has {len(value)} characters, over the limit of {limit}")
        return value

    def name(self, key: str) -> str:
        value = self.text(key, 64)
        if not _NAME.match(value):
            raise self.error("malformed", key, f"must match {_NAME.pattern}, got {value!r}")
        return value

    def done(self) -> None:
        unknown = sorted(str(key) for key in set(self.mapping) - self.seen)
        if unknown:
            raise WireError("malformed", f"unknown field(s) {unknown} in {self.where or 'the message'!r}",
                            field=self.path(unknown[0]), request_id=self.request_id)


def _finite_list(values, where: str, length: Optional[int] = None) -> list:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise WireError("invalid_reply" if where.startswith("proposal") else "malformed",
                        f"field {where!r} must be {length or 'some'} numbers: {error}", field=where) from None
    if array.ndim != 1 or (length is not None and array.shape != (length,)):
        raise WireError("invalid_reply" if where.startswith("proposal") else "malformed",
                        f"field {where!r} must be {length} numbers, got shape {array.shape}", field=where)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise WireError("nonfinite", f"field {where}[{int(bad[0])}] must be finite, got {array[bad[0]]}",
                        field=f"{where}[{int(bad[0])}]")
    return array.tolist()


def _finite_rows(values, where: str, limit: int) -> list:
    rows = np.asarray(values, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 3 or not 1 <= len(rows) <= limit:
        raise WireError("oversized" if rows.ndim == 2 and len(rows) > limit else "malformed",
                        f"field {where!r} must be (P, 3) with 1 <= P <= {limit}, got shape {rows.shape}", field=where)
    return [_finite_list(row, f"{where}[{i}]", 3) for i, row in enumerate(rows)]


def _finite_or_nil(value, where: str) -> Optional[float]:
    """A scalar that is nil on the wire when it is not finite (the loop's 'unset': NaN, -inf)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise WireError("malformed", f"field {where!r} must be a number, got {value!r}", field=where) from None
    return value if math.isfinite(value) else None


def _int32_field(value, where: str, code: str = "malformed") -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise WireError(code, f"field {where!r} must be an integer, got {value!r}", field=where)
    if not _INT32[0] <= int(value) <= _INT32[1]:
        raise WireError(code, f"field {where!r} must fit int32, got {value}", field=where)
    return int(value)


def _integer_like(value, where: str) -> int:
    """An int32 from a Python or numpy integer, or a 0-d integer array (the loop's np.int32 scalars)."""
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in "iu":
        raise WireError("malformed", f"field {where!r} must be an integer, got {value!r}", field=where)
    return _int32_field(int(array), where)


# --------------------------------------------------------------------------------------------- hello / welcome

def encode_hello(hello: Hello) -> bytes:
    return _pack({"type": "hello", "version": int(hello.version), "source": hello.source, "client": hello.client})


def decode_hello(data, limits: WireLimits = DEFAULT_LIMITS) -> Hello:
    fields = _Fields(unpack(data, limits, expect=("hello",)), "")
    fields.get("type")
    version = fields.integer("version", 0, 2 ** 31 - 1)
    if version != PROTOCOL_VERSION:
        raise WireError("protocol", f"field 'version' is {version}; this server speaks version {PROTOCOL_VERSION}",
                        field="version")
    hello = Hello(source=fields.name("source"), client=fields.text("client", limits.max_text_chars), version=version)
    fields.done()
    return hello


def encode_welcome(welcome: Welcome) -> bytes:
    return _pack({"type": "welcome", "version": int(welcome.version), "source": welcome.source,
                  "oracle": bool(welcome.oracle),
                  "limits": {"max_message_bytes": int(welcome.max_message_bytes),
                             "max_requests_per_s": float(welcome.max_requests_per_s), "burst": int(welcome.burst),
                             "max_frames": int(welcome.max_frames), "max_frame_side": int(welcome.max_frame_side)}})


def decode_welcome(data, limits: WireLimits = DEFAULT_LIMITS):
    """A `Welcome`, or an `ErrorReply` when the server refused the hello."""
    message = unpack(data, limits, expect=("welcome", "error"))
    if message["type"] == "error":
        return _decode_error(message)
    fields = _Fields(message, "")
    fields.get("type")
    version = fields.integer("version", 0, 2 ** 31 - 1)
    if version != PROTOCOL_VERSION:
        raise WireError("protocol", f"field 'version' is {version}; this client speaks version {PROTOCOL_VERSION}",
                        field="version")
    source, oracle = fields.name("source"), fields.boolean("oracle")
    bounds = _Fields(fields.get("limits"), "limits")
    welcome = Welcome(source=source, oracle=oracle, max_message_bytes=bounds.integer("max_message_bytes", 4096),
                      max_requests_per_s=bounds.real("max_requests_per_s"), burst=bounds.integer("burst", 1),
                      max_frames=bounds.integer("max_frames", 0), max_frame_side=bounds.integer("max_frame_side", 1),
                      version=version)
    bounds.done()
    fields.done()
    return welcome


# --------------------------------------------------------------------------------------------- observations

def _frame_image(frame) -> np.ndarray:
    """The uint8 image a frame travels as: an RGBDFrame's colour image, or the array itself."""
    return np.asarray(frame.color if isinstance(frame, RGBDFrame) else frame)


def encode_observation(request_id: int, observation: Observation, *, oracle: bool,
                       limits: WireLimits = DEFAULT_LIMITS, instruction: Optional[str] = None) -> bytes:
    """One observation message: the sensed fields of `observation` and, only where the server declared its source
    an `oracle` (the caller decides from the welcome), its `truth`, which must then be there. Raises WireError
    naming the field for anything the server would refuse (non-finite, over a limit, the truth missing)."""
    if not (type(request_id) is int and _ID_RANGE[0] <= request_id <= _ID_RANGE[1]):
        raise WireError("malformed", f"field 'id' must be an integer in {list(_ID_RANGE)}, got {request_id!r}", field="id")
    o = observation
    frames_in = dict(o.frames) if o.frames is not None else {}
    if len(frames_in) > limits.max_frames:
        raise WireError("oversized", f"field 'sensed.frames' has {len(frames_in)} frames, over the limit of "
                        f"{limits.max_frames}", field="sensed.frames")
    frames = {}
    for name, frame in frames_in.items():
        image = _frame_image(frame)
        _check_frame(name, image.shape, image.dtype, limits)
        frames[name] = {"shape": list(image.shape), "data": np.ascontiguousarray(image).tobytes()}
    wrench = np.asarray(o.wrench, dtype=np.float64)
    if instruction is not None and (not isinstance(instruction, str) or len(instruction) > limits.max_text_chars):
        raise WireError("oversized", f"field 'sensed.instruction' must be a text of at most {limits.max_text_chars} "
                        "characters", field="sensed.instruction")
    body = {"time_s": _finite_list([o.time_s], "sensed.time_s")[0], "dt_s": _finite_list([o.dt_s], "sensed.dt_s")[0],
            "wrench": _finite_list(wrench, "sensed.wrench", 6) if np.all(np.isfinite(wrench)) else None,
            "wrench_stamp_s": _finite_or_nil(o.wrench_stamp_s, "sensed.wrench_stamp_s"),
            **{key: _finite_list(getattr(o, key), f"sensed.{key}", 6) for key in _AXES6},
            "theta": {part: _finite_list(getattr(o.theta, part), f"sensed.theta.{part}", 6) for part in _SCHEDULE_PARTS},
            "stage": _integer_like(o.stage, "sensed.stage"), "binding": _integer_like(o.binding, "sensed.binding"),
            "goal_reached": bool(o.goal_reached),
            "depth_estimate": _finite_list([o.depth_estimate], "sensed.depth_estimate")[0],
            "governor_mode": _integer_like(o.governor_mode, "sensed.governor_mode"),
            "tank_energy": _finite_list([o.tank_energy], "sensed.tank_energy")[0],
            "believed_ports": _finite_rows(o.believed_ports, "sensed.believed_ports", limits.max_ports),
            "port_present": [bool(flag) for flag in np.asarray(o.port_present, bool).reshape(-1)],
            "program_target": _integer_like(o.program_target, "sensed.program_target"),
            "context_id": _integer_like(o.context_id, "sensed.context_id"), "frames": frames,
            "frames_time_s": _finite_or_nil(o.frames_time_s, "sensed.frames_time_s"),
            "instruction_tokens": _tokens(o.instruction_tokens, limits),
            "instruction_embedding": _embedding(o.instruction_embedding, limits),
            "loop_time_s": _finite_or_nil(o.loop_time_s, "sensed.loop_time_s"), "instruction": instruction}
    message = {"type": "observe", "id": request_id, "sensed": body}
    if oracle:
        truth = o.truth
        if truth is None:
            raise WireError("privileged", "field 'truth' is missing: the server's source is an oracle and needs the "
                            "task's truth, but this observation carries none (the loop builds it only for an oracle "
                            "method: LoopContext.privileged)", field="truth")
        message["truth"] = {"target_port": _integer_like(truth.target_port, "truth.target_port"),
                            "material": _integer_like(truth.material, "truth.material"),
                            "force_limit_n": _finite_list([truth.force_limit_n], "truth.force_limit_n")[0],
                            "port_positions": _finite_rows(truth.port_positions, "truth.port_positions",
                                                           limits.max_ports),
                            "fixture_shift": _finite_list(np.zeros(3) if truth.fixture_shift is None
                                                          else truth.fixture_shift, "truth.fixture_shift", 3),
                            "instruction_valid": True if truth.instruction_valid is None
                            else bool(truth.instruction_valid)}
    data = _pack(message)
    if len(data) > limits.max_message_bytes:
        raise WireError("oversized", f"observation message of {len(data)} bytes exceeds the limit of "
                        f"{limits.max_message_bytes} bytes (frames: {sorted(frames)})")
    return data


def _tokens(tokens, limits: WireLimits) -> Optional[list]:
    if tokens is None:
        return None
    array = np.asarray(tokens)
    if array.ndim != 1 or array.dtype.kind not in "iu":
        raise WireError("malformed", f"field 'sensed.instruction_tokens' must be (L,) integers, got {array.dtype} "
                        f"of shape {array.shape}", field="sensed.instruction_tokens")
    if len(array) > limits.max_tokens:
        raise WireError("oversized", f"field 'sensed.instruction_tokens' has {len(array)} entries, over the limit of "
                        f"{limits.max_tokens}", field="sensed.instruction_tokens")
    return [_int32_field(int(value), f"sensed.instruction_tokens[{i}]") for i, value in enumerate(array)]


def _embedding(embedding, limits: WireLimits) -> Optional[list]:
    if embedding is None:
        return None
    values = _finite_list(embedding, "sensed.instruction_embedding")
    if len(values) > limits.max_embedding:
        raise WireError("oversized", f"field 'sensed.instruction_embedding' has {len(values)} entries, over the "
                        f"limit of {limits.max_embedding}", field="sensed.instruction_embedding")
    return values


def _check_frame(name, shape, dtype, limits: WireLimits, where: str = "sensed.frames") -> None:
    path = f"{where}.{name}"
    if not isinstance(name, str) or not _FRAME_NAME.match(name):
        raise WireError("malformed", f"frame name {name!r} in {where!r} must match {_FRAME_NAME.pattern}", field=where)
    if np.dtype(dtype) != np.uint8:
        raise WireError("malformed", f"field {path!r} must be uint8, got {np.dtype(dtype)}", field=path)
    if len(shape) != 3 or shape[2] not in _FRAME_CHANNELS:
        raise WireError("malformed", f"field {path!r} must have shape (H, W, C) with C in {_FRAME_CHANNELS}, got "
                        f"{tuple(shape)}", field=path)
    if not (1 <= shape[0] <= limits.max_frame_side and 1 <= shape[1] <= limits.max_frame_side):
        raise WireError("oversized", f"field {path!r} is {shape[0]}x{shape[1]}, over the limit of "
                        f"{limits.max_frame_side} pixels a side", field=path)


def decode_observation(data, *, oracle: bool, limits: WireLimits = DEFAULT_LIMITS) -> ObservationRequest:
    """An observation message as the server reads it for a source that is (`oracle`) or is not an oracle: the
    task's truth is required for an oracle and refused for any other source. The `Observation` it builds has
    numpy values as the robot loop's (`hardware.loop.source_observation`), `truth` None for a non-oracle."""
    message = unpack(data, limits, expect=("observe",))
    fields = _Fields(message, "", request_id=_id_or_none(message))
    fields.get("type")
    request_id = fields.integer("id", *_ID_RANGE)
    fields.request_id = request_id
    body = _Fields(fields.get("sensed"), "sensed", request_id)
    ports = body.rows("believed_ports", limits.max_ports)
    present = body.flags("port_present", len(ports))
    frames_value = body.get("frames")
    if not isinstance(frames_value, dict):
        raise body.error("malformed", "frames", f"must be a map of frame name to frame, got {type(frames_value).__name__}")
    if len(frames_value) > limits.max_frames:
        raise body.error("oversized", "frames", f"has {len(frames_value)} frames, over the limit of {limits.max_frames}")
    frames = {name: _decode_frame(name, frame, limits, request_id) for name, frame in frames_value.items()}
    theta_fields = _Fields(body.get("theta"), "sensed.theta", request_id)
    theta = Schedule(*(theta_fields.vector(part, 6) for part in _SCHEDULE_PARTS))
    theta_fields.done()
    wrench = body.vector("wrench", 6, nullable=True)
    wrench_stamp = body.real("wrench_stamp_s", nullable=True)
    frames_time = body.real("frames_time_s", nullable=True)
    loop_time = body.real("loop_time_s", nullable=True)
    observation = Observation(
        time_s=np.float64(body.real("time_s")), dt_s=np.float64(body.real("dt_s")),
        wrench=np.full(6, np.nan) if wrench is None else wrench,
        wrench_stamp_s=np.float64(-math.inf if wrench_stamp is None else wrench_stamp),
        **{key: body.vector(key, 6) for key in _AXES6}, theta=theta,
        stage=np.int32(body.integer("stage")), binding=np.int32(body.integer("binding")),
        goal_reached=body.boolean("goal_reached"), depth_estimate=body.real("depth_estimate"),
        governor_mode=np.int32(body.integer("governor_mode")), tank_energy=np.float64(body.real("tank_energy")),
        believed_ports=ports, port_present=present, program_target=np.int32(body.integer("program_target")),
        context_id=np.int32(body.integer("context_id")), truth=None, frames=frames or None,
        frames_time_s=math.nan if frames_time is None else frames_time,
        instruction_tokens=body.sequence("instruction_tokens", limits.max_tokens, integers=True),
        instruction_embedding=body.sequence("instruction_embedding", limits.max_embedding, integers=False),
        loop_time_s=math.nan if loop_time is None else loop_time)
    instruction = body.text("instruction", limits.max_text_chars, nullable=True)
    body.done()
    truth_value = fields.get("truth", optional=True)
    if truth_value is not None and not oracle:
        raise WireError("privileged", "field 'truth' (the task's privileged truth) was sent to a source that is not "
                        "an oracle; it must never reach it", field="truth", request_id=request_id)
    if truth_value is None and oracle:
        raise WireError("privileged", "field 'truth' is missing: this source is an oracle and needs target_port, "
                        "material, force_limit_n and port_positions", field="truth", request_id=request_id)
    if truth_value is not None:
        truth = _Fields(truth_value, "truth", request_id)
        observation = observation._replace(truth=TaskTruth(
            target_port=np.int32(truth.integer("target_port")), material=np.int32(truth.integer("material")),
            force_limit_n=np.float64(truth.real("force_limit_n")),
            port_positions=truth.rows("port_positions", limits.max_ports),
            fixture_shift=_or(truth.vector("fixture_shift", 3, optional=True), np.zeros(3)),
            instruction_valid=_or(truth.boolean("instruction_valid", optional=True), True)))
        truth.done()
    fields.done()
    return ObservationRequest(request_id=request_id, observation=observation, instruction=instruction)


def _or(value, default):
    return default if value is None else value


def _decode_frame(name, value, limits: WireLimits, request_id) -> np.ndarray:
    frame = _Fields(value, f"sensed.frames.{name}", request_id)
    shape_value = frame.get("shape")
    if not (isinstance(shape_value, list) and len(shape_value) == 3 and all(type(n) is int for n in shape_value)):
        raise frame.error("malformed", "shape", f"must be 3 integers [H, W, C], got {shape_value!r}")
    try:
        _check_frame(name, shape_value, np.uint8, limits)
    except WireError as error:
        error.request_id = request_id
        raise
    data = frame.get("data")
    if not isinstance(data, bytes):
        raise frame.error("malformed", "data", f"must be binary, got {type(data).__name__}")
    expected = shape_value[0] * shape_value[1] * shape_value[2]
    if len(data) != expected:
        raise frame.error("malformed", "data", f"holds {len(data)} bytes; shape {shape_value} of uint8 needs {expected}")
    frame.done()
    array = np.frombuffer(data, dtype=np.uint8).reshape(shape_value)
    array.flags.writeable = False
    return array


# --------------------------------------------------------------------------------------------- replies

_PROPOSAL_AXES = ("mass", "damping", "stiffness")


def encode_proposal(request_id: int, reply) -> bytes:
    """A source's reply (the keys of `hardware.sources.proposal_from_reply`) as a proposal message; raises
    WireError (`invalid_reply`, `nonfinite`) naming the field if it is not a proposal of finite numbers."""
    if not isinstance(reply, Mapping):
        raise WireError("invalid_reply", f"the source replied a {type(reply).__name__}, not a mapping")
    missing = [key for key in ("binding", "stage", "recovery_cue", *_PROPOSAL_AXES) if key not in reply]
    if missing:
        raise WireError("invalid_reply", f"the source's reply lacks {missing}", field=f"proposal.{missing[0]}")
    body = {"binding": _int32_field(reply["binding"], "proposal.binding", "invalid_reply"),
            "stage": _int32_field(reply["stage"], "proposal.stage", "invalid_reply"),
            "recovery_cue": bool(reply["recovery_cue"])}
    for key in _PROPOSAL_AXES:
        body[key] = _finite_list(reply[key], f"proposal.{key}", 6)
    if "target_offset" in reply:
        body["target_offset"] = _finite_list(reply["target_offset"], "proposal.target_offset", 3)
    if "context_id" in reply:
        body["context_id"] = _int32_field(reply["context_id"], "proposal.context_id", "invalid_reply")
    if "binding_valid" in reply:
        body["binding_valid"] = bool(reply["binding_valid"])
    return _pack({"type": "proposal", "id": int(request_id), "proposal": body})


def decode_reply(data, limits: WireLimits = DEFAULT_LIMITS):
    """A `ProposalReply` (its proposal checked field by field: integers, a boolean, 6 finite floats per
    schedule part, 3 for a target offset) or an `ErrorReply`; anything else raises WireError."""
    message = unpack(data, limits, expect=("proposal", "error"))
    if message["type"] == "error":
        return _decode_error(message)
    fields = _Fields(message, "", request_id=_id_or_none(message))
    fields.get("type")
    request_id = fields.integer("id", *_ID_RANGE)
    body = _Fields(fields.get("proposal"), "proposal", request_id)
    proposal = {"binding": body.integer("binding"), "stage": body.integer("stage"),
                "recovery_cue": body.boolean("recovery_cue")}
    for key in _PROPOSAL_AXES:
        proposal[key] = tuple(body.vector(key, 6).tolist())
    target_offset = body.vector("target_offset", 3, optional=True)
    if target_offset is not None:
        proposal["target_offset"] = tuple(target_offset.tolist())
    context_id = body.integer("context_id", optional=True)
    if context_id is not None:
        proposal["context_id"] = context_id
    binding_valid = body.boolean("binding_valid", optional=True)
    if binding_valid is not None:
        proposal["binding_valid"] = binding_valid
    body.done()
    fields.done()
    return ProposalReply(request_id=request_id, proposal=proposal)


def encode_error(error: WireError, request_id: Optional[int] = None) -> bytes:
    rid = request_id if request_id is not None else error.request_id
    return _pack({"type": "error", "id": rid, "code": error.code, "field": error.field, "message": str(error)[:1000]})


def _decode_error(message: dict) -> ErrorReply:
    fields = _Fields(message, "", request_id=_id_or_none(message))
    fields.get("type")
    request_id = fields.get("id")
    if request_id is not None and _id_or_none(message) is None:
        raise fields.error("malformed", "id", f"must be nil or an integer in {list(_ID_RANGE)}, got {request_id!r}")
    code = fields.text("code", 64)
    if code not in ERROR_CODES:
        raise fields.error("malformed", "code", f"must be one of {ERROR_CODES}, got {code!r}")
    reply = ErrorReply(request_id=request_id, code=code, field=fields.text("field", 256, nullable=True),
                       message=fields.text("message", 1000))
    fields.done()
    return reply


# --------------------------------------------------------------------------------------------- the shared secret

def is_loopback_host(host: Optional[str]) -> bool:
    """True when every address `host` names is a loopback address (127.0.0.0/8, ::1). An empty host, 0.0.0.0
    and :: mean every interface; a name is resolved and must give loopback addresses only."""
    if not host:
        return False
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except OSError:
        return False
    addresses = {info[4][0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)


def read_token(path: Optional[os.PathLike] = None, *, environ: Optional[Mapping[str, str]] = None,
               what: str = "--token-file") -> Optional[bytes]:
    """The shared secret from the file `path` (one line; its permissions must not let group or others read
    it) or, without a path, from the environment variable `TOKEN_ENV`; None when neither is given. It must
    hold at least `MIN_TOKEN_CHARS` printable characters without spaces. Raises ValueError naming the
    source of the token and the rule it breaks (never the token itself)."""
    environ = os.environ if environ is None else environ
    if path is not None:
        path = Path(path)
        try:
            mode = path.stat().st_mode
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:  # not echoed: it may be a token typed where a file name belongs
            raise ValueError(f"{what}: no such file (it takes the name of a file that holds the token; the token "
                             "itself never goes on the command line)") from None
        except (OSError, UnicodeDecodeError) as error:
            raise ValueError(f"{what} {path}: cannot read it ({error})") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ValueError(f"{what} {path}: group or others may access it (mode {stat.S_IMODE(mode):o}); "
                             f"run chmod 600 {path}")
        origin = f"{what} {path}"
    elif environ.get(TOKEN_ENV):
        text, origin = environ[TOKEN_ENV], f"${TOKEN_ENV}"
    else:
        return None
    token = text.strip()
    if len(token) < MIN_TOKEN_CHARS or not token.isprintable() or any(c.isspace() for c in token):
        raise ValueError(f"{origin}: the token must be one line of at least {MIN_TOKEN_CHARS} printable characters "
                         f"without spaces (got {len(token)} characters)")
    return token.encode("utf-8")
