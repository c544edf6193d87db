"""The RealSense driver on the real SDK without a camera: librealsense's software device (frames injected with
chosen stamps, numbers and exposure) and a recording made from it and played back.

Exercised here: sensor and profile selection, `rs.syncer`, `rs.align` to colour (checked pixel by pixel
against the projection geometry), intrinsics from the stream profile, the depth scale from the depth
sensor, exposure metadata, the global-time and playback timestamp paths, the missing-camera, wrong-model and
missing-mode errors, the disconnect / reconnect-with-backoff cycle, drop, stale and jump counting, and
`rs.recorder` -> `.db3` -> playback. Not exercised (no camera): USB enumeration and hot-plug, firmware
options (`global_time_enabled`), real firmware timing and metadata.
"""

import math
import time

import numpy as np
import pytest

from hardware.cameras import FrameRefusal, Intrinsics, RigidTransform, frame_verdict
from hardware.realsense import (CameraError, CameraNotFound, DeviceSource, PlaybackSource, RealSenseCamera,
                                RealSenseConfig, import_sdk, list_devices)
from hardware.realsense_software import SoftwareRealSense

import_sdk()  # a clear CameraError here says what is missing

PERIOD_S = 1 / 30
COLOR = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, "inverse_brown_conrady")
DEPTH = Intrinsics(80, 60, 70.0, 70.0, 40.0, 30.0, "brown_conrady")
BASELINE = RigidTransform(np.eye(3), [0.05, 0.0, 0.0], "color", "depth")  # p_color = p_depth + (0.05, 0, 0)


def software(name="Intel RealSense D435I", serial="843112070001", **kw):
    return SoftwareRealSense(serial=serial, name=name, color_intrinsics=COLOR, depth_intrinsics=DEPTH,
                             depth_scale_m=0.001, depth_to_color=BASELINE, **kw)


def config(**changes):
    base = dict(role="wrist", width=64, height=48, depth_width=80, depth_height=60, fps=30, frame_timeout_s=0.4, reconnect_initial_s=0.05,
                reconnect_max_s=0.2, poll_s=0.05)
    return RealSenseConfig(**{**base, **changes})


def color_image(index):
    image = np.zeros((48, 64, 3), np.uint8)
    image[..., 0] = index % 256
    image[:, :, 1] = np.arange(64, dtype=np.uint8)[None, :]
    return image


def step_depth():
    depth = np.full((60, 80), 500, np.uint16)  # 0.5 m on the right half of the depth image
    depth[:, :40] = 1000  # 1.0 m on the left half
    return depth


def inject(sw, count, *, start=0, latency_s=0.02, stamp=None, number=None, exposure=None):
    """Inject `count` frame pairs at 30 Hz; `stamp(i, now_ms)` and `number(i)` override the defaults."""
    for i in range(start, start + count):
        now_ms = time.time() * 1000.0
        sw.inject(color_image(i), step_depth(),
                  timestamp_ms=stamp(i, now_ms) if stamp else now_ms - 1000.0 * latency_s,
                  frame_number=number(i) if number else i, exposure_us=exposure(i) if exposure else None)
        time.sleep(PERIOD_S)
    time.sleep(0.1)


def wait_for(predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def rig():
    sw = software()
    camera = RealSenseCamera(config(), DeviceSource(sw.device))
    events = []
    camera.subscribe_events(lambda t, kind, data: events.append((t, kind, data)))
    camera.start()
    yield sw, camera, events
    camera.stop()


def expected_aligned_row():
    """Colour row 24 of the aligned depth, from the geometry: each depth pixel's horizontal extent
    [u - 0.5, u + 0.5], deprojected at its depth, moved by the baseline and projected into colour, covers
    the colour pixels whose centres it contains. Columns covered by both depths are ambiguous (None)."""
    covered = [set() for _ in range(64)]
    for u in range(80):
        z = 1.0 if u < 40 else 0.5
        ends = [COLOR.fx * ((edge - DEPTH.ppx) / DEPTH.fx * z + 0.05) / z + COLOR.ppx for edge in (u - 0.5, u + 0.5)]
        for column in range(64):
            if ends[0] <= column <= ends[1]:
                covered[column].add(1000 if u < 40 else 500)
    values = [next(iter(c)) if len(c) == 1 else (0 if not c else None) for c in covered]
    # the SDK rasterises each depth pixel's footprint by its own rounding: a column next to a change of
    # value may go either way, so only columns whose neighbours agree are decided
    return [v if 0 < c < 63 and values[c - 1] == v == values[c + 1] else None for c, v in enumerate(values)]


def test_frames_are_aligned_to_colour_with_the_devices_intrinsics_scale_stamp_and_exposure(rig):
    sw, camera, _events = rig
    start = time.monotonic()
    inject(sw, 20, latency_s=0.02, exposure=lambda i: 200 + i)
    frame = camera.latest()
    assert frame is not None and frame.role == "wrist"
    info = camera.info()
    assert info.intrinsics == COLOR and info.serial == "843112070001" and info.model == "Intel RealSense D435I"
    assert frame.intrinsics == COLOR and frame.depth_scale_m == pytest.approx(0.001)
    assert frame.color.shape == (48, 64, 3) and frame.depth.shape == (48, 64) and frame.depth.dtype == np.uint16
    assert np.array_equal(frame.color, color_image(frame.device_frame_number))
    assert frame.exposure_us == 200 + frame.device_frame_number
    assert frame.timestamp_domain == "global_time" and not frame.clock_jump
    # host mapping: stamped 20 ms before injection on the wall clock -> 20 ms before arrival on the loop clock
    # (the upper bound leaves room for a loaded machine delaying the driver's thread; a wrong mapping is off by
    # the wall clock's distance from the monotonic one, years)
    assert 0.0195 <= frame.latency_s <= 0.25 and frame.stamp_s > start
    row = frame.depth[24]
    expected = expected_aligned_row()
    checked = [c for c in range(64) if expected[c] is not None]
    assert len(checked) >= 50
    assert [int(row[c]) for c in checked] == [expected[c] for c in checked]
    assert {1000, 500} <= set(row.tolist())
    counts = camera.counters()
    assert counts["frames"] >= 18 and counts["drops"] == 0 and counts["timestamp_jumps"] == 0 and counts["stale"] == 0
    assert frame_verdict(frame, frame.stamp_s + 0.05).admissible


def test_a_missing_camera_names_its_role_model_and_serial():
    camera = RealSenseCamera(RealSenseConfig(role="external", serial="912345678"))
    with pytest.raises(CameraNotFound, match=r"external camera \(D415\) serial 912345678 is not connected; "
                                             r"connected RealSense devices: none"):
        camera.start()
    with pytest.raises(ValueError, match="needs RealSenseConfig.serial"):
        RealSenseCamera(RealSenseConfig(role="wrist"))
    assert list_devices() == []


def test_a_wrong_model_or_a_missing_stream_mode_is_refused_with_what_the_device_offers():
    with pytest.raises(CameraError, match="is 'Intel RealSense D415', expected a D435I"):
        RealSenseCamera(config(), DeviceSource(software(name="Intel RealSense D415").device)).start()
    with pytest.raises(CameraError, match=r"no color stream 1280x720@30 rgb8; it offers \['64x48@30 rgb8'\]"):
        RealSenseCamera(config(width=1280, height=720), DeviceSource(software().device)).start()
    with pytest.raises(CameraError, match="serial is 843112070001, configured 1"):
        RealSenseCamera(config(serial="1"), DeviceSource(software().device)).start()


def test_other_modes_of_the_sensor_are_passed_over():
    sw = software(extra_color_modes=[(32, 24, 15)])
    camera = RealSenseCamera(config(), DeviceSource(sw.device))
    camera.start()
    try:
        inject(sw, 6)
        assert camera.latest().color.shape == (48, 64, 3)
    finally:
        camera.stop()


def test_an_unplugged_camera_is_closed_its_last_frame_goes_stale_and_it_reconnects_with_backoff(rig):
    sw, camera, events = rig
    inject(sw, 10)
    last = camera.latest()
    assert wait_for(lambda: camera.counters()["disconnects"] == 1, timeout_s=2.0)
    assert camera.health()["state"] == "reconnecting" and "no frame for" in camera.health()["last_error"]
    assert camera.latest() is last  # kept, never replaced by nothing
    verdict = frame_verdict(camera.latest(), time.monotonic())
    assert verdict.reasons & FrameRefusal.STALE and not verdict.admissible
    failures = camera.counters()["open_failures"]
    time.sleep(0.8)  # reopened devices that stay silent back off: 0.05, 0.1, 0.2, 0.2 ... s
    assert 1 <= camera.counters()["open_failures"] - failures <= 6
    inject(sw, 10, start=10)
    assert wait_for(lambda: camera.counters()["reconnects"] == 1)
    frame = camera.latest()
    assert frame.sequence > last.sequence and frame.device_frame_number >= 15
    assert camera.health()["state"] == "streaming"
    kinds = [kind for _t, kind, _d in events]
    assert kinds.count("disconnected") == 1 and kinds.count("reconnected") == 1


def test_a_drop_burst_is_counted_from_the_sensors_frame_numbers(rig):
    sw, camera, events = rig
    inject(sw, 20, number=lambda i: i if i < 10 else i + 12)  # 12 frames lost after frame 9
    counts = camera.counters()
    assert counts["drops"] == 12
    assert ("drop", 12) in [(kind, data.get("frames")) for _t, kind, data in events]
    assert frame_verdict(camera.latest(), camera.latest().stamp_s + 0.03).admissible  # a drop alone refuses nothing


@pytest.mark.parametrize("case, shift_ms", [("forward", 2000.0), ("backward", -2000.0)])
def test_a_timestamp_jump_is_flagged_counted_and_no_frame_after_it_is_admissible(rig, case, shift_ms):
    sw, camera, events = rig
    delivered = []
    camera.subscribe(delivered.append)
    inject(sw, 24, stamp=lambda i, now_ms: now_ms - 20.0 + (shift_ms if i >= 12 else 0.0))
    before = [f for f in delivered if f.device_frame_number < 12]
    after = [f for f in delivered if f.device_frame_number >= 12]
    assert len(before) >= 8 and len(after) >= 8
    assert all(frame_verdict(f, f.stamp_s + 0.03).admissible for f in before)  # good stamps, fresh
    assert not any(frame_verdict(f, f.arrival_s).admissible for f in after)  # never a proposal from them
    counts = camera.counters()
    assert counts["timestamp_jumps"] >= 1 and any(kind == "timestamp_jump" for _t, kind, _d in events)
    if case == "forward":  # the SDK's global time now lies ahead of the wall clock: every frame is future-dated
        assert all(f.clock_jump and frame_verdict(f, f.arrival_s).reasons & FrameRefusal.FUTURE for f in after)
    else:  # the first frame is a jump (its stamp went back); those after it are two seconds old: stale
        assert after[0].clock_jump and counts["stale"] >= len(after) - 1
        assert all(frame_verdict(f, f.arrival_s).reasons & FrameRefusal.STALE for f in after)


def test_a_single_frame_stamped_out_of_line_is_dropped_by_the_sdks_syncer_and_counted(rig):
    sw, camera, _events = rig
    delivered = []
    camera.subscribe(delivered.append)
    inject(sw, 24, stamp=lambda i, now_ms: now_ms - 20.0 - (500.0 if i == 12 else 0.0))
    assert 12 not in [f.device_frame_number for f in delivered] and camera.counters()["drops"] >= 1
    assert all(frame_verdict(f, f.stamp_s + 0.03).admissible for f in delivered[2:])


def test_frames_old_on_arrival_are_counted_stale_and_refused(rig):
    sw, camera, _events = rig
    inject(sw, 10, latency_s=0.3)
    assert camera.counters()["stale"] >= 8
    frame = camera.latest()
    assert 0.2995 <= frame.latency_s < 0.5
    assert frame_verdict(frame, frame.arrival_s).reasons == FrameRefusal.STALE


def test_a_recording_made_through_the_sdk_plays_back_as_a_camera_and_its_end_reads_as_unplugged(tmp_path):
    path = tmp_path / "wrist.db3"
    sw = software(serial="843112070002")
    # recorded yesterday on the wall clock (global time): played back, the stamps need the device mapping.
    # (With stamps of ~1e6 ms, as a hardware_clock stream has, SDK 2.59's syncer does not pair the played-back
    # software frames at all; wall-clock stamps, what a D400 in global time records, pair.)
    base_ms = time.time() * 1000.0 - 86400e3
    frames = [(color_image(i), step_depth(), base_ms + 1000.0 * PERIOD_S * i, i, 300 + i) for i in range(24)]
    assert sw.record(path, frames) == 24 and path.stat().st_size > 0
    camera = RealSenseCamera(config(frame_timeout_s=1.0), PlaybackSource(path, real_time=True))
    delivered, events = [], []
    camera.subscribe(delivered.append)
    camera.subscribe_events(lambda t, kind, data: events.append((t, kind, data)))
    camera.start()
    try:
        assert camera.info().serial == "843112070002" and camera.info().intrinsics == COLOR
        assert camera.info().depth_scale_m == pytest.approx(0.001)
        assert wait_for(lambda: camera.counters()["reconnects"] >= 1, timeout_s=4.0)  # reopened: played again
    finally:
        camera.stop()
    ended = [t for t, kind, data in events if kind == "disconnected"]
    assert ended and "wrist.db3 ended" in events[0][2]["reason"]
    first_pass = [f for f in delivered if f.arrival_s < ended[0]]
    numbers = [f.device_frame_number for f in first_pass]
    assert len(numbers) >= 18 and numbers == sorted(numbers) and numbers[-1] == 23
    assert all(f.exposure_us == 300 + f.device_frame_number for f in first_pass)
    assert all(np.array_equal(f.color, color_image(f.device_frame_number)) for f in first_pass)
    assert all(f.timestamp_domain == "global_time" for f in first_pass)
    stamps = np.array([f.stamp_s for f in first_pass])
    device = np.array([f.device_stamp_ms for f in first_pass]) / 1000.0
    # device mapping: one offset (the fastest frame's) for the pass, so stamps keep the recorded spacing
    # except where a new fastest frame lowered it, by the playback's jitter (more on a loaded machine)
    assert np.all(np.diff(stamps) > 0) and np.all(np.abs(np.diff(stamps) - np.diff(device)) <= 0.05)
    assert np.all(np.array([f.latency_s for f in first_pass]) >= -1e-6)  # stamps of ~1.7e9 s carry ~0.4 us
    assert camera.counters()["timestamp_jumps"] == 0


def test_a_missing_recording_names_the_file(tmp_path):
    with pytest.raises(CameraNotFound, match="recording .*nothing.db3 does not exist"):
        RealSenseCamera(config(), PlaybackSource(tmp_path / "nothing.db3")).start()


def test_a_failing_frame_callback_is_counted_and_does_not_stop_the_camera(rig):
    sw, camera, _events = rig

    def broken(_frame):
        raise ValueError("consumer bug")

    camera.subscribe(broken)
    inject(sw, 8)
    assert camera.counters()["callback_errors"] >= 6 and camera.counters()["frames"] >= 6
    assert "consumer bug" in camera.health()["last_error"]


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="RealSenseConfig.role"):
        RealSenseConfig(role="chest")
    with pytest.raises(ValueError, match="RealSenseConfig.fps must be an integer >= 1"):
        RealSenseConfig(role="wrist", fps=0)
    with pytest.raises(ValueError, match="reconnect_max_s"):
        RealSenseConfig(role="wrist", reconnect_initial_s=2.0, reconnect_max_s=1.0)
    with pytest.raises(ValueError, match="frame_timeout_s"):
        RealSenseConfig(role="wrist", frame_timeout_s=math.inf)


def test_a_software_camera_records_beside_a_trial_and_views_on_the_trials_timeline(tmp_path):
    """Driver -> TrialCameras -> trial record -> trial_view, end to end on the SDK's software device."""
    import rerun  # the dev extra installs it (viz): missing, the test fails rather than skips
    import pyarrow as pa

    from hardware.recorder import SCHEMA, TrialRecorder
    from hardware.trial_view import record_trial_view
    from hardware.video import TrialCameras, decode_depth, read_trial_cameras

    sw = SoftwareRealSense(serial="843112070003", color_intrinsics=COLOR, depth_scale_m=0.001)
    camera = RealSenseCamera(config(depth_width=None, depth_height=None), DeviceSource(sw.device))
    camera.start()
    trial_path = tmp_path / "paco-001.trial"
    row = {f.name: (np.zeros(f.shape) if f.shape else (0.0 if f.dtype == "<f8" else 0 if f.dtype == "<i4" else False))
           for f in SCHEMA}
    try:
        with TrialCameras(trial_path, [camera]) as streams:
            with TrialRecorder(trial_path, {"trial_id": "paco-001", "method": "paco",
                                            "cameras": streams.header_entry()}) as recorder:
                for index in range(15):
                    depth = np.full((48, 64), 600 + index, np.uint16)
                    sw.inject(color_image(index), depth, timestamp_ms=time.time() * 1000.0 - 20.0, frame_number=index)
                    for _ in range(8):  # eight 4 ms samples per 30 Hz frame
                        recorder.append(**{**row, "time_s": time.monotonic()})
                        time.sleep(PERIOD_S / 8)
                time.sleep(0.1)
    finally:
        camera.stop()
    stream = read_trial_cameras(trial_path)["wrist"]
    assert stream.num_frames >= 12 and stream.footer["camera_counters"]["frames"] == stream.num_frames
    assert stream.info.serial == "843112070003" and stream.info.intrinsics == COLOR
    numbers = stream.meta["device_frame_number"]
    for i in range(stream.num_frames):  # the aligned depth, frame by frame (align leaves a border of holes)
        depth = decode_depth(stream, i)
        assert set(np.unique(depth)) <= {0, 600 + numbers[i]} and np.mean(depth > 0) > 0.85
    summary = record_trial_view(trial_path, tmp_path / "t.rrd")
    chunks = [c for c in rerun.chunk.RrdReader(tmp_path / "t.rrd").stream()
              if c.entity_path.lstrip("/") == "cameras/wrist/rgb" and not c.is_static]
    times = [t / 1e9 for c in chunks for t in c.to_record_batch().column("time").cast(pa.int64()).to_pylist()]
    assert np.allclose(sorted(times), stream.meta["stamp_s"] - summary["start_s"], atol=1e-6)
    assert 0.0 < np.median(times) < 0.6  # the frames fall inside the trial's own second
