"""Camera timestamps onto the loop clock: the stated error bounds hold, drift is followed, and every kind of
jump is detected, counted and never makes a frame look fresher than it is."""

import math

import numpy as np
import pytest

from hardware.camera_clock import ClockSettings, TimestampMapper, mode_for_domain, wall_minus_loop_s

PERIOD_S = 1 / 30


def device_stream(count, *, offset_s=123.0, drift_ppm=0.0, latency_s=(0.004, 0.030), seed=0, start_s=10.0):
    """(device_s, arrival_s, capture_s) of a 30 Hz stream: the device clock runs at (1 + drift) and is
    `offset_s` behind the loop clock; each frame arrives a random transport latency after capture."""
    rng = np.random.default_rng(seed)
    capture = start_s + PERIOD_S * np.arange(count)
    device = (capture - offset_s) * (1 + drift_ppm * 1e-6)
    arrival = capture + rng.uniform(*latency_s, count)
    return device, arrival, capture


def map_all(mapper, device, arrival, offsets=None):
    return [mapper.map(float(d), float(a), None if offsets is None else float(offsets[i]))
            for i, (d, a) in enumerate(zip(device, arrival))]


def test_device_mapping_is_late_by_at_most_the_smallest_latency_and_never_before_capture():
    device, arrival, capture = device_stream(600, latency_s=(0.004, 0.030))
    mapped = map_all(TimestampMapper("device"), device, arrival)
    error = np.array([m.stamp_s for m in mapped]) - capture
    assert not any(m.jump for m in mapped)
    # after the first frame, the window's minimum latency is close to the true minimum 4 ms
    assert np.all(error[30:] >= 0.004 - 1e-9) and np.all(error[30:] <= 0.0045)
    assert np.all(np.array([m.latency_s for m in mapped]) >= -1e-9)  # never a stamp after its own arrival


@pytest.mark.parametrize("drift_ppm", [100.0, -100.0])
def test_device_mapping_follows_a_100_ppm_drift_within_the_window_bound(drift_ppm):
    settings = ClockSettings(window_s=5.0)
    device, arrival, capture = device_stream(30 * 120, drift_ppm=drift_ppm, latency_s=(0.004, 0.010))
    mapped = map_all(TimestampMapper("device", settings), device, arrival)
    error = np.array([m.stamp_s for m in mapped]) - capture
    bound = 0.004 + 100e-6 * settings.window_s + 0.0007  # min latency + drift over the window + the minimum's spread
    assert np.all(np.abs(error[30 * 6:]) <= bound), float(np.abs(error[30 * 6:]).max())
    assert np.all(error >= -100e-6 * settings.window_s)  # never fresher than capture beyond the drift term


def test_without_the_sliding_window_a_slow_device_clock_drifts_away():
    # a device clock running slow makes (arrival - device) grow, so an unforgetting minimum stays behind:
    # 100 ppm over 2 minutes is 12 ms, less the 4 ms latency bias: 8 ms too fresh. The 5 s window keeps the
    # stamp within the bound of the docstring (late by the 4 ms minimum latency, plus at most 0.5 ms drift)
    device, arrival, capture = device_stream(30 * 120, drift_ppm=-100.0, latency_s=(0.004, 0.010))
    stuck = map_all(TimestampMapper("device", ClockSettings(window_s=1e6)), device, arrival)
    windowed = map_all(TimestampMapper("device", ClockSettings(window_s=5.0)), device, arrival)
    assert capture[-1] - stuck[-1].stamp_s > 0.007
    assert abs(windowed[-1].stamp_s - capture[-1]) < 0.0052


def test_device_clock_leaping_forward_is_a_jump_and_the_mapping_reanchors():
    device, arrival, capture = device_stream(120)
    device[60:] += 2.0  # the device clock leaps 2 s ahead
    mapper = TimestampMapper("device")
    mapped = map_all(mapper, device, arrival)
    assert [i for i, m in enumerate(mapped) if m.jump] == [60] and mapper.jumps == 1
    assert "ahead" in mapped[60].reason
    error = np.array([m.stamp_s for m in mapped]) - capture
    assert np.all(error[61:] >= 0) and np.all(error[61:] <= 0.031)  # re-anchored on frame 60's own latency


def test_device_clock_going_back_is_a_jump_and_frames_never_look_fresher():
    device, arrival, capture = device_stream(120)
    device[60:] -= 1.0
    mapper = TimestampMapper("device")
    mapped = map_all(mapper, device, arrival)
    assert [i for i, m in enumerate(mapped) if m.jump] == [60] and "went back" in mapped[60].reason
    error = np.array([m.stamp_s for m in mapped]) - capture
    assert np.all(error[61:] >= 0)


def test_small_backward_slip_is_not_a_jump_but_frames_look_older_until_the_window_passes():
    device, arrival, capture = device_stream(30 * 10, latency_s=(0.004, 0.006))
    device[100:] -= 0.020  # 20 ms back: stamps still increase (a 33 ms period), below the jump threshold
    mapper = TimestampMapper("device", ClockSettings(window_s=2.0))
    mapped = map_all(mapper, device, arrival)
    error = np.array([m.stamp_s for m in mapped]) - capture
    assert mapper.jumps == 0
    assert np.all(error[100:100 + 55] <= -0.015)  # older than true capture: refused sooner, never later
    assert np.all(np.abs(error[100 + 70:]) <= 0.007)  # the window forgot the old offset


def test_a_late_frame_is_late_not_a_jump():
    device, arrival, capture = device_stream(90, latency_s=(0.004, 0.006))
    arrival[45] += 0.200  # one frame held up 200 ms in USB
    mapper = TimestampMapper("device")
    mapped = map_all(mapper, device, arrival)
    assert mapper.jumps == 0 and mapper.late == 1
    assert mapped[45].latency_s > 0.19 and abs(mapped[45].stamp_s - capture[45]) < 0.007


def test_a_drop_burst_is_neither_a_jump_nor_a_late_frame():
    device, arrival, capture = device_stream(120)
    keep = np.r_[0:50, 80:120]  # 30 frames lost
    mapper = TimestampMapper("device")
    mapped = map_all(mapper, device[keep], arrival[keep])
    assert mapper.jumps == 0 and mapper.late == 0
    assert np.all(np.array([m.stamp_s for m in mapped]) - capture[keep] >= 0)


def test_host_mapping_subtracts_the_wall_to_loop_offset():
    capture = 50.0 + PERIOD_S * np.arange(60)
    wall_offset = 1.7e9  # wall clock = loop clock + 1.7e9 s
    device = capture + wall_offset  # librealsense's global time: the capture on the host's wall clock
    arrival = capture + 0.02
    mapper = TimestampMapper("host")
    mapped = map_all(mapper, device, arrival, np.full(60, wall_offset))
    assert np.allclose([m.stamp_s for m in mapped], capture, atol=1e-6) and mapper.jumps == 0
    assert np.allclose([m.latency_s for m in mapped], 0.02, atol=1e-6)


def test_host_mapping_flags_a_future_stamp_a_stepped_wall_clock_and_a_backward_stamp():
    capture = 50.0 + PERIOD_S * np.arange(90)
    offsets = np.full(90, 1.0e9)
    device = capture + offsets
    device[30] += 0.5  # one frame stamped half a second ahead
    offsets[60:] += 1.0  # NTP steps the wall clock by 1 s at frame 60 (stamps after it are on the new wall clock)
    device[60:] += 1.0
    device[75] = device[74] - 0.001  # a stamp that goes back
    mapper = TimestampMapper("host")
    mapped = map_all(mapper, device, capture + 0.02, offsets)
    jumps = [i for i, m in enumerate(mapped) if m.jump]
    assert jumps == [30, 31, 60, 75], [(i, mapped[i].reason) for i in jumps]
    assert "after its own arrival" in mapped[30].reason and "went back" in mapped[31].reason
    assert "wall clock stepped" in mapped[60].reason
    assert mapper.jumps == 4


def test_host_mapping_requires_the_offset_and_nonfinite_stamps_map_to_nan():
    mapper = TimestampMapper("host")
    with pytest.raises(ValueError, match="wall_minus_loop"):
        mapper.map(1.0, 2.0, None)
    assert math.isnan(TimestampMapper("device").map(math.nan, 2.0).stamp_s)
    with pytest.raises(ValueError, match="arrival_s"):
        mapper.map(1.0, math.inf, 0.0)
    with pytest.raises(ValueError, match="mode"):
        TimestampMapper("gps")
    with pytest.raises(ValueError, match="ClockSettings.window_s"):
        ClockSettings(window_s=0)


def test_the_domain_chooses_the_mapping_and_playback_is_always_device():
    assert mode_for_domain("global_time") == "host" and mode_for_domain("system_time") == "host"
    assert mode_for_domain("hardware_clock") == "device"
    assert mode_for_domain("global_time", playback=True) == "device"


def test_wall_minus_loop_takes_the_tightest_bracket():
    readings = iter([0.0, 0.5,  # a preempted reading: bracket 0.5 s
                     1.0, 1.001])  # a tight one
    walls = iter([100.2, 101.0005])

    value = wall_minus_loop_s(wall=lambda: next(walls), loop=lambda: next(readings), tries=2)
    assert value == pytest.approx(101.0005 - 1.0005)
