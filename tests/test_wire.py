"""The proposal service's message format: round trips, and every bad message refused naming the field and the
limit (no sockets here; tests/test_proposal_service.py puts these bytes on a loopback WebSocket)."""

from __future__ import annotations

import math
import os

import msgpack
import numpy as np
import pytest

from hardware import wire
from hardware.remote_service import RefusedReply, parse_vla_url
from hardware.shield_np import gate, shield_init
from hardware.sources import oracle_service, proposal_from_reply
from hardware.wire import WireError, WireLimits
from paco_jax.config import GateReason, ShieldConfig
from paco_jax.observation import Observation, TaskTruth
from paco_jax.types import Schedule, ShieldInput
from tests.camera_builders import make_frame

TRUTH = TaskTruth(target_port=np.int32(2), material=np.int32(1), force_limit_n=np.float64(8.5),
                  port_positions=np.array([[0.0402, 0.0098, 0.0]]), fixture_shift=np.array([0.0002, 0.0, 0.0]),
                  instruction_valid=False)


def observation(time_s=1.5, wrench=(1.0, -2.0, 3.0, 0.01, 0.02, 0.03), wrench_stamp_s=1.499, truth=TRUTH,
                **changes) -> Observation:
    """An observation as the robot loop builds it (`hardware.loop.source_observation`: numpy values)."""
    base = Observation(
        time_s=np.float64(time_s), dt_s=np.float64(0.004), wrench=np.array(wrench, dtype=float),
        wrench_stamp_s=np.float64(wrench_stamp_s), pose=np.array([0.001, -0.002, 0.01, 0.001, -0.002, 0.0]),
        reference=np.array([0.0, 0.0, 0.012, 0.0, 0.0, 0.0]), port_position=np.array([0.001, 0.0, -0.002, 0, 0, 0]),
        port_velocity=np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]),
        theta=Schedule(np.array([1, 1, 1, .1, .1, .1]), np.full(6, 120.0), np.full(6, 300.0)),
        stage=np.int32(1), binding=np.int32(0), goal_reached=True, depth_estimate=-0.01, governor_mode=np.int32(0),
        tank_energy=np.float64(9.5), believed_ports=np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.04, 0.01, 0.0]]),
        port_present=np.ones(3, bool), program_target=np.int32(-1), context_id=np.int32(7), truth=truth)
    return base._replace(**changes)


def frames():
    rng = np.random.default_rng(5)
    return {"wrist": rng.integers(0, 256, (64, 64, 4), dtype=np.uint8),
            "scene": rng.integers(0, 256, (64, 64, 4), dtype=np.uint8)}


def observe_message(oracle=False, **sensed_changes) -> dict:
    """A valid observation message as a dict, with fields of `sensed` replaced."""
    message = msgpack.unpackb(wire.encode_observation(3, observation(), oracle=oracle))
    message["sensed"].update(sensed_changes)
    return message


def refused(data, *, oracle=False) -> WireError:
    with pytest.raises(WireError) as caught:
        wire.decode_observation(data, oracle=oracle)
    return caught.value


def assert_same_observation(got: Observation, sent: Observation, *, truth: bool):
    """Every sensed field as sent (arrays exactly, scalars equal), the truth only where asked."""
    for name in Observation._fields:
        if name in ("truth", "frames"):
            continue
        expected, value = getattr(sent, name), getattr(got, name)
        if name == "theta":
            for part in Schedule._fields:
                np.testing.assert_array_equal(getattr(value, part), getattr(expected, part))
        elif expected is None:
            assert value is None, name
        else:
            np.testing.assert_array_equal(np.asarray(value), np.asarray(expected), err_msg=name)
    if truth:
        for name in TaskTruth._fields:
            np.testing.assert_array_equal(np.asarray(getattr(got.truth, name)), np.asarray(getattr(sent.truth, name)))
    else:
        assert got.truth is None


# ------------------------------------------------------------------------------------------- round trips

def test_an_observation_round_trips_every_sensed_field_the_truth_and_the_frames_exactly():
    images = frames()
    sent = observation(frames=images, frames_time_s=1.46, loop_time_s=1.5,
                       instruction_tokens=np.array([4, 17, 2], dtype=np.int32),
                       instruction_embedding=np.linspace(-1, 1, 384, dtype=np.float32))
    data = wire.encode_observation(41, sent, oracle=True, instruction="insert the blue connector")
    request = wire.decode_observation(data, oracle=True)
    assert request.request_id == 41 and request.instruction == "insert the blue connector"
    got = request.observation
    assert isinstance(got, Observation)
    assert_same_observation(got, sent, truth=True)
    assert got.instruction_tokens.dtype == np.int32 and got.instruction_embedding.dtype == np.float32
    assert sorted(got.frames) == ["scene", "wrist"]
    for name, image in images.items():
        assert got.frames[name].dtype == np.uint8 and got.frames[name].shape == (64, 64, 4)
        np.testing.assert_array_equal(got.frames[name], image)
    assert 2 * 64 * 64 * 4 < len(data) < 2 * 64 * 64 * 4 + 6144  # raw bytes, not text (plus a 384-float embedding)


def test_what_the_robot_did_not_measure_or_set_travels_as_nil_and_comes_back_as_the_loop_has_it():
    sent = observation(wrench=(np.nan,) * 6, wrench_stamp_s=-math.inf)  # the loop's "nothing measured"
    message = msgpack.unpackb(wire.encode_observation(1, sent, oracle=False))["sensed"]
    assert message["wrench"] is None and message["wrench_stamp_s"] is None and message["frames"] == {}
    assert message["frames_time_s"] is None and message["instruction_tokens"] is None
    got = wire.decode_observation(wire.encode_observation(1, sent, oracle=False), oracle=False).observation
    assert np.all(np.isnan(got.wrench)) and got.wrench_stamp_s == -math.inf
    assert got.frames is None and math.isnan(got.frames_time_s) and math.isnan(got.loop_time_s)
    assert got.instruction_tokens is None and got.instruction_embedding is None


def test_a_camera_frame_travels_as_its_colour_image_under_its_role():
    rgbd = make_frame(3, role="wrist", stamp_s=1.45)  # an RGBDFrame as the robot's cameras deliver it
    got = wire.decode_observation(wire.encode_observation(1, observation(frames={"wrist": rgbd}), oracle=False),
                                  oracle=False).observation
    np.testing.assert_array_equal(got.frames["wrist"], rgbd.color)


def test_the_truth_is_on_the_wire_only_for_an_oracle_and_refused_otherwise():
    plain = wire.encode_observation(1, observation(), oracle=False)  # the truth is there, and not sent
    with_truth = wire.encode_observation(1, observation(), oracle=True)
    assert "truth" not in msgpack.unpackb(plain) and "truth" in msgpack.unpackb(with_truth)
    assert b"force_limit_n" not in plain and b"target_port" not in plain
    error = refused(with_truth, oracle=False)
    assert error.code == "privileged" and "not an oracle" in str(error)
    error = refused(plain, oracle=True)
    assert error.code == "privileged" and "target_port" in str(error)
    # what a non-oracle source is called with: no truth at all, the sensed fields as sent
    got = wire.decode_observation(plain, oracle=False).observation
    assert_same_observation(got, observation(), truth=False)
    # an oracle's observation must carry the truth: the client refuses to send one without it
    with pytest.raises(WireError, match="field 'truth' is missing") as caught:
        wire.encode_observation(1, observation(truth=None), oracle=True)
    assert caught.value.code == "privileged"


def test_a_proposal_reply_round_trips_and_a_service_reply_is_checked_before_it_is_sent():
    reply = {**oracle_service(observation()), "target_offset": (0.0004, -0.0002, 0.0)}
    decoded = wire.decode_reply(wire.encode_proposal(9, reply))
    assert decoded.request_id == 9
    assert decoded.proposal == {**reply, "mass": tuple(reply["mass"]), "damping": tuple(reply["damping"]),
                                "stiffness": tuple(reply["stiffness"])}
    proposal = proposal_from_reply(decoded.proposal, issued_s=1.0, received_s=1.01, source_id=10, context_id=7)
    np.testing.assert_array_equal(proposal.target_offset, reply["target_offset"])
    without = {key: value for key, value in reply.items() if key != "target_offset"}
    no_offset = wire.decode_reply(wire.encode_proposal(9, without)).proposal
    assert "target_offset" not in no_offset  # optional: proposal_from_reply reads zeros
    for bad, code, field in (({**reply, "damping": (np.nan,) * 6}, "nonfinite", "proposal.damping[0]"),
                             ({**reply, "stiffness": (1.0,) * 5}, "invalid_reply", "proposal.stiffness"),
                             ({**reply, "target_offset": (0.0, math.inf, 0.0)}, "nonfinite", "proposal.target_offset[1]"),
                             ({**reply, "target_offset": (0.0, 0.0)}, "invalid_reply", "proposal.target_offset"),
                             ({**reply, "binding": 2 ** 40}, "invalid_reply", "proposal.binding"),
                             ({k: v for k, v in reply.items() if k != "mass"}, "invalid_reply", "proposal.mass"),
                             ("not a mapping", "invalid_reply", None)):
        with pytest.raises(WireError) as caught:
            wire.encode_proposal(9, bad)
        assert caught.value.code == code and caught.value.field == field


# ------------------------------------------------------------------------------------------- refusals

def _pack(message) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


BAD_OBSERVATIONS = {
    "truncated": (lambda: wire.encode_observation(3, observation(), oracle=False)[:-7], "malformed", "truncated"),
    "trailing bytes": (lambda: wire.encode_observation(3, observation(), oracle=False) + b"\x00",
                       "malformed", "trailing"),
    "not msgpack": (lambda: b"\xc1\xc1\xc1", "malformed", "msgpack"),
    "a list": (lambda: _pack([1, 2, 3]), "malformed", "map"),
    "a text frame": (lambda: "observe", "malformed", "text frame"),
    "an ext type": (lambda: _pack({"type": "observe", "id": msgpack.ExtType(5, b"x")}), "malformed", "extension"),
    "wrong type": (lambda: _pack({**observe_message(), "type": "hello"}), "protocol", "'observe'"),
    "NaN pose": (lambda: _pack(observe_message(pose=[0.0, math.nan, 0.0, 0.0, 0.0, 0.0])), "nonfinite",
                 "sensed.pose[1]"),
    "inf schedule": (lambda: _pack(observe_message(theta={"mass": [1.0] * 6, "damping": [1.0] * 6,
                                                          "stiffness": [1.0] * 5 + [math.inf]})), "nonfinite",
                     "sensed.theta.stiffness[5]"),
    "schedule part missing": (lambda: _pack(observe_message(theta={"mass": [1.0] * 6, "damping": [1.0] * 6})),
                              "malformed", "'sensed.theta.stiffness' is missing"),
    "NaN embedding": (lambda: _pack(observe_message(instruction_embedding=[0.1, math.nan])), "nonfinite",
                      "sensed.instruction_embedding[1]"),
    "float token": (lambda: _pack(observe_message(instruction_tokens=[3, 4.0])), "malformed",
                    "sensed.instruction_tokens[1]"),
    "too many tokens": (lambda: _pack(observe_message(instruction_tokens=[1] * 257)), "oversized", "limit of 256"),
    "inf time": (lambda: _pack(observe_message(time_s=math.inf)), "nonfinite", "sensed.time_s"),
    "NaN wrench": (lambda: _pack(observe_message(wrench=[0.0] * 5 + [math.nan])), "nonfinite", "sensed.wrench[5]"),
    "short wrench": (lambda: _pack(observe_message(wrench=[0.0] * 5)), "malformed", "list of 6 numbers"),
    "float stage": (lambda: _pack(observe_message(stage=1.0)), "malformed", "sensed.stage"),
    "bool as int": (lambda: _pack(observe_message(binding=True)), "malformed", "sensed.binding"),
    "int as bool": (lambda: _pack(observe_message(goal_reached=1)), "malformed", "sensed.goal_reached"),
    "int32 overflow": (lambda: _pack(observe_message(context_id=2 ** 40)), "oversized", "[-2147483648, 2147483647]"),
    "too many ports": (lambda: _pack(observe_message(believed_ports=[[0.0, 0.0, 0.0]] * 17)), "oversized",
                       "1 to 16 rows"),
    "no ports": (lambda: _pack(observe_message(believed_ports=[])), "malformed", "1 to 16 rows"),
    "unknown field": (lambda: _pack(observe_message(material=1)), "malformed", "unknown field(s) ['material']"),
    "truth in sensed": (lambda: _pack(observe_message(target_port=1)), "malformed",
                        "unknown field(s) ['target_port']"),
    "missing field": (lambda: _pack({**observe_message(), "sensed": {
        k: v for k, v in observe_message()["sensed"].items() if k != "governor_mode"}}), "malformed",
                      "'sensed.governor_mode' is missing"),
    "instruction too long": (lambda: _pack(observe_message(instruction="x" * 513)), "oversized", "limit of 512"),
    "frame too large": (lambda: _pack(observe_message(frames={"wrist": {"shape": [600, 600, 1],
                                                                        "data": bytes(360000)}})),
                        "oversized", "limit of 512 pixels"),
    "frame bytes short": (lambda: _pack(observe_message(frames={"wrist": {"shape": [64, 64, 4], "data": bytes(100)}})),
                          "malformed", "needs 16384"),
    "frame channels": (lambda: _pack(observe_message(frames={"wrist": {"shape": [8, 8, 2], "data": bytes(128)}})),
                       "malformed", "C in (1, 3, 4)"),
    "too many frames": (lambda: _pack(observe_message(frames={f"v{i}": {"shape": [2, 2, 1], "data": bytes(4)}
                                                              for i in range(5)})), "oversized", "limit of 4"),
    "frame name": (lambda: _pack(observe_message(frames={"../x": {"shape": [2, 2, 1], "data": bytes(4)}})),
                   "malformed", "frame name"),
}


@pytest.mark.parametrize("case", list(BAD_OBSERVATIONS))
def test_a_bad_observation_is_refused_naming_the_field_and_the_limit(case):
    make, code, text = BAD_OBSERVATIONS[case]
    error = refused(make())
    assert error.code == code, str(error)
    assert text in str(error), str(error)


def test_an_observation_over_the_size_limit_is_refused_before_it_is_parsed():
    limits = WireLimits(max_message_bytes=8192)
    with_frames = observation(frames=frames())
    with pytest.raises(WireError, match="exceeds the limit of 8192 bytes") as caught:
        wire.encode_observation(1, with_frames, oracle=False, limits=limits)  # the client refuses to send it
    assert caught.value.code == "oversized"
    data = wire.encode_observation(1, with_frames, oracle=False)
    with pytest.raises(WireError, match=f"message of {len(data)} bytes exceeds the limit of 8192 bytes"):
        wire.decode_observation(data, oracle=False, limits=limits)  # and the server to read it


@pytest.mark.parametrize("reply", [
    b"\xc1", b"", "text", _pack([1]),
    _pack({"type": "proposal", "id": 1, "proposal": {**oracle_service(observation()), "damping": [math.nan] * 6}}),
    _pack({"type": "proposal", "id": 1, "proposal": {**oracle_service(observation()), "stiffness": [math.inf] * 6}}),
    _pack({"type": "proposal", "id": 1, "proposal": {**oracle_service(observation()), "mass": [1.0] * 5}}),
    _pack({"type": "proposal", "id": 1, "proposal": {**oracle_service(observation()), "target_offset": [0.0, math.nan, 0]}}),
    _pack({"type": "proposal", "id": 1, "proposal": {**oracle_service(observation()), "extra": 1}}),
    _pack({"type": "proposal", "id": -1, "proposal": oracle_service(observation())}),
    _pack({"type": "welcome"}),
], ids=["reserved byte", "empty", "text", "list", "nan damping", "inf stiffness", "short mass", "nan offset", "extra field",
        "negative id", "wrong type"])
def test_a_bad_reply_never_decodes_and_becomes_a_proposal_the_gate_rejects(reply):
    with pytest.raises(WireError):
        wire.decode_reply(reply)
    proposal = proposal_from_reply(RefusedReply("test"), issued_s=1.0, received_s=1.01, source_id=10, context_id=0)
    config = ShieldConfig()
    inputs = ShieldInput(proposal=proposal, wrench=np.zeros(6), wrench_stamp_s=np.float64(1.0), position=np.zeros(6),
                         velocity=np.zeros(6), state_stamp_s=np.float64(1.0), time_s=np.float64(1.02),
                         dt_s=np.float64(0.004), context_id=np.int32(0), num_bindings=np.int32(1))
    result = gate(config, shield_init(config), inputs)
    assert bool(proposal.present) and not bool(result.accepted) and int(result.reasons) & int(GateReason.NONFINITE)


def test_an_error_reply_carries_its_code_field_and_message():
    error = WireError("nonfinite", "field 'sensed.time_s' must be finite, got nan", field="sensed.time_s", request_id=4)
    decoded = wire.decode_reply(wire.encode_error(error))
    assert (decoded.request_id, decoded.code, decoded.field) == (4, "nonfinite", "sensed.time_s")
    assert "must be finite" in decoded.message
    with pytest.raises(WireError, match="must be one of"):
        wire.decode_reply(_pack({"type": "error", "id": None, "code": "whatever", "field": None, "message": ""}))


def test_hello_and_welcome_are_checked_for_version_and_names():
    assert wire.decode_hello(wire.encode_hello(wire.Hello("oracle", "robot"))).source == "oracle"
    with pytest.raises(WireError, match="version") as caught:
        wire.decode_hello(_pack({"type": "hello", "version": 2, "source": "oracle", "client": "x"}))
    assert caught.value.code == "protocol"
    with pytest.raises(WireError, match="must match"):
        wire.decode_hello(_pack({"type": "hello", "version": 1, "source": "../etc", "client": "x"}))
    welcome = wire.Welcome("nonsemantic", False, 1 << 20, 100.0, 10, 4, 512)
    assert wire.decode_welcome(wire.encode_welcome(welcome)) == welcome


# ------------------------------------------------------------------------------------------- the secret, the URL

def test_a_token_comes_from_a_private_file_or_the_environment_and_must_be_long(tmp_path):
    path = tmp_path / "token"
    path.write_text("s3cret-token-0123456789\n")
    path.chmod(0o600)
    assert wire.read_token(path, environ={}) == b"s3cret-token-0123456789"
    assert wire.read_token(None, environ={wire.TOKEN_ENV: "another-token-abcdef"}) == b"another-token-abcdef"
    assert wire.read_token(None, environ={}) is None
    path.chmod(0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        wire.read_token(path, environ={})
    path.write_text("short")
    path.chmod(0o600)
    with pytest.raises(ValueError, match="at least 16 printable characters") as caught:
        wire.read_token(path, environ={})
    assert "short" not in str(caught.value)  # never echoes the token
    with pytest.raises(ValueError, match="no such file") as caught:
        wire.read_token(tmp_path / "s3cret-typed-as-a-file-name", environ={})
    assert "s3cret" not in str(caught.value)
    assert os.stat(path).st_mode & 0o077 == 0


@pytest.mark.parametrize("host, loopback", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True),
                                             ("localhost", True), ("0.0.0.0", False), ("::", False),
                                             ("10.1.2.3", False), ("", False)])
def test_only_loopback_addresses_count_as_loopback(host, loopback):
    assert wire.is_loopback_host(host) is loopback


@pytest.mark.parametrize("text, message", [
    ("http://127.0.0.1:8765", "not understood"), ("ws://127.0.0.1", "not understood"),
    ("ws://127.0.0.1:99999", "port must be an integer"), ("ws://me:pw@127.0.0.1:8765", "no credentials"),
    ("ws://127.0.0.1:8765/path", "not understood"), ("ws://127.0.0.1:8765?token=x", "not understood")])
def test_vla_urls_other_than_ws_host_port_are_refused_naming_the_form(text, message):
    with pytest.raises(ValueError, match=message):
        parse_vla_url(text)
    assert parse_vla_url("ws://127.0.0.1:8765/") == "ws://127.0.0.1:8765"


def test_the_wire_carries_every_sensed_field_of_the_shared_observation_and_the_truth_apart():
    sensed = set(msgpack.unpackb(wire.encode_observation(1, observation(), oracle=True))["sensed"])
    assert sensed == (set(Observation._fields) - {"truth"}) | {"instruction"}  # + the instruction's text
    truth = set(msgpack.unpackb(wire.encode_observation(1, observation(), oracle=True))["truth"])
    assert truth == set(TaskTruth._fields) and not truth & sensed
