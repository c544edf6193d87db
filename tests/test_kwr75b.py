"""KWR75B driver: frame codec, parser fault handling, drop estimate, URLs, and the driver against the
loopback emulator over real TCP (and a pty for the serial path)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware.ft_emulator import FAULT_KINDS, FaultInjector, FaultPlan, FTEmulator
from hardware.interfaces import ForceTorqueSensor
from hardware.kwr75b import (FRAME_SIZE, START_COMMAND, STOP_COMMAND, TCP_DATA_PORT, KWR75B, DropEstimator,
                             FrameParser, SerialTransport, TcpTransport, decode_payload, encode_frame,
                             open_sensor, transport_from_url)
from paco_jax.config import ShieldConfig

G = 9.80665
STALE_WRENCH_S = ShieldConfig().stale_wrench_s
# A wrench whose float32 bytes hold neither 0x48 nor 0xAA in either byte order, so no header can appear
# inside a payload and fault counts are exact by construction (checked in `test_reference_wrench_...`).
REFERENCE_KG = np.array([1.25, -2.5, 3.75, 0.125, -0.25, 0.375])
STEP_KG = np.array([0.5, -0.5, 0.5, 0.05, -0.05, 0.05])

float32s = st.floats(width=32, allow_nan=False, allow_infinity=False)
wrenches_kg = st.lists(float32s, min_size=6, max_size=6).map(np.array)
byte_orders = st.sampled_from(["<", ">"])


def reference(index: int) -> np.ndarray:
    """The wrench (kg, kg m) of the `index`th test frame."""
    return REFERENCE_KG + index * STEP_KG


def frame(index: int, byte_order: str = "<") -> bytes:
    return encode_frame(reference(index), byte_order)


def wait_until(predicate, timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


# --- codec -------------------------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(wrench=wrenches_kg, byte_order=byte_orders)
def test_frame_round_trips_any_float32_wrench_in_both_byte_orders(wrench, byte_order):
    encoded = encode_frame(wrench, byte_order)
    assert len(encoded) == FRAME_SIZE and encoded[:2] == b"\x48\xaa" and encoded[-2:] == b"\x0d\x0a"
    np.testing.assert_array_equal(decode_payload(encoded[2:26], byte_order), wrench.astype(np.float32))
    parsed = FrameParser(byte_order, max_abs_value=np.finfo(np.float32).max).feed(encoded)
    np.testing.assert_array_equal(parsed, wrench.astype(np.float32)[None])


def test_byte_order_decides_the_float_layout_on_the_wire():
    one = encode_frame([1.0, 0, 0, 0, 0, 0], "<")[2:6]
    assert one == b"\x00\x00\x80\x3f"  # IEEE-754 1.0f, little endian
    assert encode_frame([1.0, 0, 0, 0, 0, 0], ">")[2:6] == one[::-1]
    big_frame = encode_frame(REFERENCE_KG, ">")
    assert not np.allclose(FrameParser("<").feed(big_frame), REFERENCE_KG)  # a wrong byte order is visible


def test_codec_rejects_bad_shape_byte_order_and_float32_overflow():
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        encode_frame(np.zeros(5))
    with pytest.raises(ValueError, match="byte_order"):
        encode_frame(np.zeros(6), "little")
    with pytest.raises(ValueError, match="float32 range"):
        encode_frame([1e39, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="24 bytes"):
        decode_payload(b"\x00" * 23)


def test_reference_wrench_bytes_hold_no_header_byte():
    for byte_order in "<>":
        for index in range(14):
            payload = frame(index, byte_order)[2:26]
            assert 0x48 not in payload and 0xAA not in payload


# --- parser ------------------------------------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(count=st.integers(1, 12), cuts=st.lists(st.integers(0, 12 * FRAME_SIZE), max_size=20),
       byte_order=byte_orders)
def test_parser_output_does_not_depend_on_how_the_stream_is_chunked(count, cuts, byte_order):
    stream = b"".join(frame(index, byte_order) for index in range(count))
    parser = FrameParser(byte_order)
    bounds = [0, *sorted(cut for cut in cuts if cut <= len(stream)), len(stream)]
    parsed = [parser.feed(stream[start:end]) for start, end in zip(bounds, bounds[1:])]
    np.testing.assert_allclose(np.concatenate(parsed), [reference(index) for index in range(count)],
                               rtol=1e-7)
    assert parser.counters() == {"frames": count, "corrupt": 0, "corrupt_framing": 0, "corrupt_nonfinite": 0,
                                 "corrupt_range": 0, "resyncs": 0, "bytes_discarded": 0}


@settings(max_examples=100, deadline=None)
@given(gaps=st.lists(st.binary(max_size=40).map(lambda noise: noise.replace(b"\x48", b"")), min_size=1,
                     max_size=8))
def test_parser_skips_noise_between_frames_and_counts_each_gap_once(gaps):
    stream = b"".join(noise + frame(index) for index, noise in enumerate(gaps))
    parser = FrameParser()
    parsed = parser.feed(stream)
    assert len(parsed) == len(gaps)
    assert parser.resyncs == sum(1 for noise in gaps if noise)
    assert parser.bytes_discarded == sum(len(noise) for noise in gaps)
    assert parser.corrupt == 0


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_parser_delivers_exactly_the_good_frames_and_counts_each_planted_fault(byte_order):
    def good(index):
        return frame(index, byte_order)

    short = good(1)[:15]  # header and part of a payload, then the next frame
    shifted = bytearray(good(3))
    shifted.insert(10, 0x00)  # one extra byte: the trailer arrives one byte late
    nan = encode_frame([0.0, np.nan, 0, 0, 0, 0], byte_order)
    damaged_trailer = bytearray(good(5))
    damaged_trailer[-1] = 0x0B
    out_of_range = encode_frame([0, 0, 2.0e5, 0, 0, 0], byte_order)  # finite, beyond max_abs_value
    garbage = b"\x00\x13\x0d\x0a\xaa\x01"
    damaged_header = bytearray(good(9))
    damaged_header[0] = 0x47
    stream = (good(0) + short + good(2) + bytes(shifted) + good(4) + nan + good(6) + bytes(damaged_trailer)
              + good(7) + out_of_range + good(8) + garbage + good(10) + bytes(damaged_header) + good(11)
              + encode_frame([np.inf, 0, 0, 0, 0, -np.inf], byte_order) + good(12))
    parser = FrameParser(byte_order)
    parsed = np.concatenate([parser.feed(stream[start:start + 7]) for start in range(0, len(stream), 7)])

    delivered = [0, 2, 4, 6, 7, 8, 10, 11, 12]
    np.testing.assert_allclose(parsed, [reference(index) for index in delivered], rtol=1e-7)
    assert np.all(np.isfinite(parsed))
    assert parser.counters() == {
        "frames": len(delivered),
        "corrupt": 6,
        "corrupt_framing": 3,  # short, shifted, damaged trailer
        "corrupt_nonfinite": 2,  # NaN, +-inf
        "corrupt_range": 1,
        "resyncs": 5,  # short, shifted, damaged trailer, garbage, damaged header
        "bytes_discarded": len(short) + len(shifted) + len(damaged_trailer) + len(garbage) + FRAME_SIZE,
    }


def test_parser_drops_a_partial_frame_at_stream_start_as_one_resync():
    stream = frame(0)[11:] + frame(1) + frame(2)
    parser = FrameParser()
    np.testing.assert_allclose(parser.feed(stream), [reference(1), reference(2)], rtol=1e-7)
    assert (parser.resyncs, parser.bytes_discarded, parser.corrupt) == (1, FRAME_SIZE - 11, 0)


def test_parser_counts_agree_with_the_emulators_fault_injector():
    kinds = ("drop", "corrupt", "short", "shift", "nan", "garbage")
    injector = FaultInjector(FaultPlan(rates={kind: 0.05 for kind in kinds}, seed=11))
    faults = [injector.fault_at(slot) for slot in range(3000)]
    stream = b"".join(injector.render(fault, REFERENCE_KG) for fault in faults)
    parser = FrameParser()
    parsed = parser.feed(stream)
    planted = {kind: faults.count(kind) for kind in kinds}
    assert min(planted.values()) > 100  # every kind is exercised
    assert len(parsed) == faults.count(None) + planted["garbage"]
    np.testing.assert_allclose(parsed, np.broadcast_to(REFERENCE_KG, parsed.shape), rtol=1e-7)
    assert parser.corrupt_framing == planted["corrupt"] + planted["short"] + planted["shift"]
    assert parser.corrupt_nonfinite == planted["nan"]


def test_parser_rejects_invalid_configuration():
    with pytest.raises(ValueError, match="max_abs_value"):
        FrameParser(max_abs_value=float("nan"))
    with pytest.raises(ValueError, match="byte_order"):
        FrameParser("=")


# --- drop estimate -----------------------------------------------------------------------------------------

def observe_all(estimator, arrivals):
    for stamp, frames in arrivals:
        estimator.observe(stamp, frames)
    return estimator.dropped


def on_time(start_s, count, period_s=0.001):
    return [(start_s + step * period_s, 1) for step in range(count)]


def test_drop_estimator_counts_missing_periods_once_they_persist():
    assert observe_all(DropEstimator(0.001), on_time(0.0, 100)) == 0
    # 5 periods between two frames: 4 missing, counted once the later frames confirm the schedule
    assert observe_all(DropEstimator(0.001), on_time(0.0, 2) + on_time(0.006, 20)) == 4
    assert observe_all(DropEstimator(0.002), on_time(0.0, 2, 0.002) + on_time(0.502, 20, 0.002)) == 249  # stall
    # rejected frames were sent: a read that brought 3 of them and 1 good one is not a gap
    assert observe_all(DropEstimator(0.001), on_time(0.0, 5) + [(0.008, 4)] + on_time(0.009, 20)) == 0


def test_drop_estimator_forgives_late_and_batched_arrivals():
    batched = [(0.0, 1)] + [(step * 0.010 + 0.0008 * (step % 3 == 1), 10) for step in range(1, 30)]
    assert observe_all(DropEstimator(0.001), batched) == 0  # 10 frames per 10 periods, some reads late
    late_one = on_time(0.0, 10) + [(0.0108, 1)] + on_time(0.011, 20)  # one frame 0.8 period late
    assert observe_all(DropEstimator(0.001), late_one) == 0


def test_drop_estimator_threshold_is_one_and_a_half_periods():
    assert observe_all(DropEstimator(0.001), on_time(0.0, 5) + on_time(0.0054, 20)) == 0  # 1.4 periods
    assert observe_all(DropEstimator(0.001), on_time(0.0, 5) + on_time(0.0056, 20)) == 1  # 1.6 periods
    with pytest.raises(ValueError, match="nominal_period_s"):
        DropEstimator(0.0)


# --- driver on a scripted link (deterministic) -------------------------------------------------------------

class ScriptedTransport:
    """A loopback transport: hands out `chunks` one read at a time, then times out or fails."""

    def __init__(self, chunks, fail_at_end: bool = False):
        self.chunks = list(chunks)
        self.fail_at_end = fail_at_end
        self.written = []
        self.opened = self.closed = 0
        self.drained = threading.Event()

    def open(self):
        self.opened += 1

    def write(self, data):
        self.written.append(bytes(data))

    def read(self, max_bytes):
        if self.chunks:
            return self.chunks.pop(0)
        self.drained.set()
        if self.fail_at_end:
            raise ConnectionError("cable pulled")
        time.sleep(0.002)
        return b""

    def close(self):
        self.closed += 1


class StepClock:
    def __init__(self, step_s: float = 0.01):
        self.now, self.step_s = 100.0, step_s

    def __call__(self):
        self.now += self.step_s
        return self.now


def run_scripted(chunks, fail_at_end=False, **options):
    transport = ScriptedTransport(chunks, fail_at_end)
    sensor = KWR75B(transport, clock=StepClock(), **options)
    sensor.start()
    assert transport.drained.wait(5.0)  # every chunk was read, hence ingested
    return sensor, transport


def test_driver_is_a_force_torque_sensor_and_sends_start_then_stop():
    sensor, transport = run_scripted([frame(0)])
    assert isinstance(sensor, ForceTorqueSensor)
    sensor.stop()
    assert transport.written == [START_COMMAND, STOP_COMMAND]
    assert (transport.opened, transport.closed) == (1, 1)


@pytest.mark.parametrize("byte_order, force_scale, torque_scale", [("<", G, G), (">", 10.0, 0.5)])
def test_driver_converts_frames_to_newtons_with_the_configured_scales(byte_order, force_scale, torque_scale):
    sensor, _ = run_scripted([frame(0, byte_order) + frame(1, byte_order)], byte_order=byte_order,
                             force_scale=force_scale, torque_scale=torque_scale)
    sensor.stop()
    scale = np.array([force_scale] * 3 + [torque_scale] * 3)
    np.testing.assert_allclose(sensor.latest().wrench, reference(1) * scale, rtol=1e-6)
    assert sensor.latest().sequence == 2


def test_driver_stamps_every_sample_with_its_read_and_numbers_them():
    chunks = [frame(0) + frame(1) + frame(2)[:10], frame(2)[10:], frame(3)]
    sensor, _ = run_scripted(chunks)
    sensor.stop()
    samples = sensor.recent()
    assert [sample.sequence for sample in samples] == [1, 2, 3, 4]
    stamps = [sample.stamp_s for sample in samples]
    assert stamps[0] == stamps[1] < stamps[2] < stamps[3]  # one read, one stamp; later reads, later stamps
    assert sensor.recent() == []  # handed over once


def test_driver_never_delivers_a_nonfinite_frame():
    nan_frame = encode_frame([np.nan] * 6)
    sensor, _ = run_scripted([frame(0), nan_frame, encode_frame([0, 0, np.inf, 0, 0, 0])])
    sensor.stop()
    assert np.all(np.isfinite(sensor.latest().wrench))
    assert sensor.latest().sequence == 1
    assert sensor.counters()["corrupt_nonfinite"] == 2


def test_driver_keeps_the_last_sample_and_its_old_stamp_when_the_link_is_lost():
    sensor, transport = run_scripted([frame(0), frame(1)], fail_at_end=True)
    wait_until(lambda: sensor.lost, what="lost flag")
    last = sensor.latest()
    assert sensor.counters()["connection_losses"] == 1 and "cable pulled" in sensor.last_error
    assert not sensor.running
    assert sensor.latest() is last and last.sequence == 2  # nothing invented after the loss
    sensor.stop()
    assert transport.written == [START_COMMAND]  # no stop command into a dead link
    assert transport.closed == 1


def test_driver_rejects_a_second_start_and_bad_scales():
    sensor, _ = run_scripted([frame(0)])
    with pytest.raises(RuntimeError, match="already started"):
        sensor.start()
    sensor.stop()
    with pytest.raises(ValueError, match="force_scale"):
        KWR75B(ScriptedTransport([]), force_scale=0.0)


# --- URLs --------------------------------------------------------------------------------------------------

def test_open_sensor_parses_serial_and_tcp_urls():
    serial = transport_from_url("serial:///dev/ttyUSB0")
    assert isinstance(serial, SerialTransport) and (serial.device, serial.baudrate) == ("/dev/ttyUSB0", 460800)
    assert transport_from_url("serial:///dev/ttyS1?baud=115200").baudrate == 115200
    tcp = transport_from_url("tcp://192.168.1.10")
    assert isinstance(tcp, TcpTransport) and (tcp.host, tcp.port) == ("192.168.1.10", TCP_DATA_PORT)
    assert transport_from_url("tcp://sensor.local:9000").port == 9000
    assert isinstance(open_sensor("tcp://127.0.0.1:1", force_scale=1.0), KWR75B)  # not connected yet


@pytest.mark.parametrize("url", ["udp://10.0.0.1:8886", "tcp://", "tcp://host:port", "tcp://host:70000",
                                 "tcp://host:0", "tcp://host:8886/data", "serial://", "serial://dev/ttyUSB0",
                                 "serial:///dev/ttyUSB0?baud=fast", "serial:///dev/ttyUSB0?parity=E",
                                 "/dev/ttyUSB0"])
def test_open_sensor_rejects_bad_urls_naming_the_url_and_the_accepted_forms(url):
    with pytest.raises(ValueError) as error:
        open_sensor(url)
    assert repr(url) in str(error.value) and "tcp://HOST" in str(error.value)


def test_tcp_transport_reports_a_refused_connection_as_connection_error():
    import socket

    with socket.socket() as probe:  # a port that was free a moment ago: nothing listens there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    sensor = open_sensor(f"tcp://127.0.0.1:{port}")
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        sensor.start()
    assert not sensor.running


# --- driver against the loopback emulator over real TCP ----------------------------------------------------

SOURCE_N = REFERENCE_KG * G


@pytest.fixture
def emulator_factory():
    made = []

    def make(**options):
        options.setdefault("rate_hz", 500.0)
        emulator = FTEmulator(lambda: SOURCE_N, **options).start()
        made.append(emulator)
        return emulator

    yield make
    for emulator in made:
        emulator.close()


@pytest.fixture
def sensors():
    made = []

    def make(url, **options):
        options.setdefault("nominal_period_s", 1 / 500)
        sensor = open_sensor(url, **options)
        made.append(sensor)
        return sensor

    yield make
    for sensor in made:
        sensor.stop()


def read_for(transport, seconds: float) -> bytes:
    received, deadline = b"", time.monotonic() + seconds
    while time.monotonic() < deadline:
        received += transport.read(4096)
    return received


def test_emulator_is_silent_until_the_start_command_and_after_the_stop_command(emulator_factory):
    emulator = emulator_factory()
    link = transport_from_url(emulator.url)
    link.open()
    try:
        assert read_for(link, 0.1) == b""
        link.write(START_COMMAND)
        wait_until(lambda: emulator.stats()["slots"] >= 20, what="20 frame slots")
        link.write(STOP_COMMAND)
        wait_until(lambda: emulator.stats()["stops"] == 1, what="the stop command")
        streamed = read_for(link, 0.05)
        assert read_for(link, 0.1) == b""  # nothing after the stop command
    finally:
        link.close()
    parser = FrameParser()
    parsed = parser.feed(streamed)
    assert len(parsed) == emulator.stats()["good_frames_sent"] >= 20 and parser.corrupt == 0
    np.testing.assert_allclose(parsed, np.broadcast_to(REFERENCE_KG, parsed.shape), rtol=1e-7)


def test_driver_against_the_emulator_gets_stamped_genuine_samples_from_start_to_stop(emulator_factory, sensors):
    emulator = emulator_factory()
    sensor = sensors(emulator.url)
    sensor.start()
    wait_until(lambda: (sensor.latest() is not None and sensor.latest().sequence >= 50), what="50 samples")
    assert emulator.stats()["starts"] == 1
    samples = sensor.recent()
    stamps = [sample.stamp_s for sample in samples]
    assert all(later >= earlier for earlier, later in zip(stamps, stamps[1:])) and stamps[-1] > stamps[0]
    np.testing.assert_allclose([sample.wrench for sample in samples], np.broadcast_to(SOURCE_N, (len(samples), 6)),
                               rtol=1e-6)
    sensor.stop()
    wait_until(lambda: emulator.stats()["stops"] == 1, what="the stop command")
    assert not emulator.streaming.is_set()
    slots = emulator.stats()["slots"]
    time.sleep(0.05)
    assert emulator.stats()["slots"] == slots  # no frame after the stop command
    assert sensor.counters()["corrupt"] == 0 and sensor.counters()["connection_losses"] == 0


def test_driver_over_tcp_rejects_every_planted_fault_and_counts_it(emulator_factory, sensors):
    kinds = ["corrupt", "short", "shift", "nan", "garbage", "drop"]
    schedule = {slot: kinds[index % len(kinds)] for index, slot in enumerate(range(40, 400, 9))}
    emulator = emulator_factory(faults=FaultPlan(schedule=schedule, seed=5))
    sensor = sensors(emulator.url)
    sensor.start()
    wait_until(lambda: sensor.counters()["frames"] >= 450, what="450 frames")  # all planted slots parsed
    sensor.stop()
    planted = emulator.stats()["faults"]
    counters = sensor.counters()
    assert counters["corrupt_framing"] == planted["corrupt"] + planted["short"] + planted["shift"]
    assert counters["corrupt_nonfinite"] == planted["nan"]
    assert counters["resyncs"] >= planted["garbage"]
    wrenches = np.array([sample.wrench for sample in sensor.recent()])
    assert len(wrenches) == counters["frames"]
    np.testing.assert_allclose(wrenches, np.broadcast_to(SOURCE_N, wrenches.shape), rtol=1e-6)  # only genuine


def test_stalled_sensor_leaves_latest_stale_and_counts_the_gap_as_dropped(emulator_factory, sensors):
    emulator = emulator_factory(faults=FaultPlan(schedule={100: "stall"}, stall_s=0.4))
    sensor = sensors(emulator.url)
    sensor.start()
    assert emulator.stall_started.wait(5.0)
    wait_until(lambda: time.monotonic() - sensor.latest().stamp_s > STALE_WRENCH_S, timeout_s=0.35,
               what="the sample to age past the stale-F/T limit")
    stale = sensor.latest()
    assert stale.sequence <= 100  # no sample was made up during the stall
    wait_until(lambda: sensor.latest().sequence > stale.sequence + 20, what="frames after the stall")
    sensor.stop()
    assert sensor.counters()["dropped"] >= 100  # 0.4 s at 500 Hz is 200 slots never sent
    assert not sensor.lost


def test_disconnect_sets_lost_keeps_the_old_sample_and_a_restart_reconnects(emulator_factory, sensors):
    emulator = emulator_factory(faults=FaultPlan(schedule={100: "disconnect"}))
    sensor = sensors(emulator.url)
    sensor.start()
    wait_until(lambda: sensor.lost, what="the lost flag")
    assert emulator.disconnected.is_set()
    last = sensor.latest()
    assert last.sequence == 100 and sensor.counters()["connection_losses"] == 1
    time.sleep(0.02)
    assert sensor.latest() is last and time.monotonic() - last.stamp_s > 0.02  # ages, never refreshed
    sensor.stop()
    sensor.start()
    assert not sensor.lost
    wait_until(lambda: sensor.latest().sequence > last.sequence + 10, what="frames after reconnecting")
    assert emulator.stats()["connections"] == 2 and emulator.stats()["starts"] == 2


def test_driver_reads_the_emulator_over_a_pty_as_a_serial_port(emulator_factory, sensors):
    emulator = emulator_factory(link="pty", faults=FaultPlan(schedule={30: "short", 60: "nan"}))
    assert emulator.url.startswith("serial:///dev/")
    sensor = sensors(emulator.url)
    sensor.start()
    wait_until(lambda: sensor.latest() is not None and sensor.latest().sequence >= 100, what="100 samples")
    sensor.stop()
    assert emulator.stats()["starts"] == 1
    counters = sensor.counters()
    assert (counters["corrupt_framing"], counters["corrupt_nonfinite"]) == (1, 1)
    np.testing.assert_allclose(sensor.latest().wrench, SOURCE_N, rtol=1e-6)


def test_fault_plan_rejects_unknown_kinds_and_bad_rates():
    assert set(FAULT_KINDS) >= {"drop", "corrupt", "short", "shift", "nan", "stall", "disconnect"}
    with pytest.raises(ValueError, match="unknown fault 'flip'"):
        FaultPlan(rates={"flip": 0.1})
    with pytest.raises(ValueError, match="sum to <= 1"):
        FaultPlan(rates={"drop": 0.6, "nan": 0.6})
    with pytest.raises(ValueError, match=r"schedule\[3\]"):
        FaultPlan(schedule={3: "melt"})
    with pytest.raises(ValueError, match="stall_s"):
        FaultPlan(stall_s=0.0)


def test_fault_injector_is_deterministic_for_a_seed():
    def stream(seed):
        injector = FaultInjector(FaultPlan(rates={kind: 0.1 for kind in ("corrupt", "short", "nan")}, seed=seed))
        return b"".join(injector.render(injector.fault_at(slot), REFERENCE_KG) for slot in range(200))

    assert stream(3) == stream(3) and stream(3) != stream(4)
