"""The camera stream of a trial: what is written reads back (H.264 colour close to the original, depth exact,
every stamp and metadata field), it survives a SIGKILL up to its last written frame, and the writer never
blocks the camera."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hardware import video
from hardware.recorder import TrialRecorder, read_trial
from hardware.video import (CameraStreamWriter, TrialCameras, VideoSettings, camera_stream_path, decode_color,
                            decode_depth, read_camera_stream, read_trial_cameras)
from tests.camera_builders import PushCamera, camera_info, color_pattern, depth_pattern, make_frame, psnr

ROOT = Path(__file__).resolve().parents[1]


def write_stream(path, count, settings=VideoSettings(queue_frames=1000), **frame_changes):
    """All frames at once (faster than a camera): a queue deep enough that no depth is shed."""
    writer = CameraStreamWriter(path, camera_info(), settings=settings, header={"trial": "t-000"})
    for index in range(count):
        assert writer.submit(make_frame(index, **frame_changes))
    return writer.close({"note": "done"})


def test_a_stream_reads_back_frame_for_frame(tmp_path):
    path = tmp_path / "t.wrist.video"
    counts = write_stream(path, 40)
    assert counts["written"] == 40 and counts["dropped"] == 0 and counts["keyframes"] >= 2
    stream = read_camera_stream(path)
    assert not stream.cut and stream.tail_error is None and stream.discarded_bytes == 0
    assert stream.footer["note"] == "done" and stream.footer["written"] == 40
    assert stream.header["trial"] == "t-000" and stream.info.serial == "wrist-0001"
    assert stream.info.intrinsics == camera_info().intrinsics and stream.info.depth_scale_m == 0.001
    frames = [make_frame(i) for i in range(40)]
    assert np.array_equal(stream.meta["sequence"], np.arange(40))
    for name in ("stamp_s", "arrival_s", "device_stamp_ms", "exposure_us"):
        assert np.array_equal(stream.meta[name], [getattr(f, name) for f in frames]), name
    assert np.array_equal(stream.meta["device_frame_number"], [f.device_frame_number for f in frames])
    assert stream.meta["keyframe"][0] and stream.meta["keyframe"][30] and stream.meta["has_depth"].all()
    decoded = dict(decode_color(stream))
    assert sorted(decoded) == list(range(40))
    assert min(psnr(decoded[i], color_pattern(i)) for i in range(40)) > 30.0
    assert all(np.array_equal(decode_depth(stream, i), depth_pattern(i)) for i in range(40))


def test_decoding_from_the_middle_starts_at_the_keyframe_before(tmp_path):
    path = tmp_path / "t.wrist.video"
    write_stream(path, 40)
    stream = read_camera_stream(path)
    decoded = dict(decode_color(stream, [35, 36]))
    assert sorted(decoded) == [35, 36] and psnr(decoded[35], color_pattern(35)) > 30.0


def test_a_torn_tail_is_discarded_and_reported(tmp_path):
    path = tmp_path / "t.wrist.video"
    write_stream(path, 10)
    data = path.read_bytes()
    stream = read_camera_stream(path)
    cut = tmp_path / "cut.wrist.video"
    cut.write_bytes(data[:len(data) - len(b"F") - 40])  # into the footer and the last frame
    torn = read_camera_stream(cut)
    assert torn.cut and torn.tail_error is not None and torn.discarded_bytes > 0
    assert torn.num_frames in (9, 10) and torn.num_frames <= stream.num_frames
    with pytest.raises(ValueError, match="not a camera stream"):
        (tmp_path / "junk.video").write_bytes(b"hello")
        read_camera_stream(tmp_path / "junk.video")


def test_a_stream_is_never_overwritten_and_bad_settings_name_the_field(tmp_path):
    path = tmp_path / "t.wrist.video"
    write_stream(path, 2)
    with pytest.raises(FileExistsError):
        CameraStreamWriter(path, camera_info())
    with pytest.raises(ValueError, match=r"VideoSettings.crf must be an integer in \[0, 51\]"):
        VideoSettings(crf=60)
    with pytest.raises(ValueError, match="fsync_interval_s"):
        VideoSettings(fsync_interval_s=0.0)


def test_a_frame_of_the_wrong_size_is_rejected_and_recorded(tmp_path):
    path = tmp_path / "t.wrist.video"
    writer = CameraStreamWriter(path, camera_info())
    writer.submit(make_frame(0))
    writer.submit(make_frame(1, color=np.zeros((10, 10, 3), np.uint8)))
    writer.submit(make_frame(2, depth=None))
    counts = writer.close()
    assert counts["written"] == 2 and counts["rejected"] == 1
    stream = read_camera_stream(path)
    assert [kind for _t, kind, _d in stream.events] == ["frame_rejected"]
    assert list(stream.meta["has_depth"]) == [True, False] and decode_depth(stream, 1) is None


def test_a_slow_encoder_drops_frames_at_the_queue_and_sheds_depth_first(tmp_path, monkeypatch):
    original = video._H264Encoder.encode

    def slow(self, rgb):
        time.sleep(0.02)
        return original(self, rgb)

    monkeypatch.setattr(video._H264Encoder, "encode", slow)
    writer = CameraStreamWriter(tmp_path / "t.wrist.video", camera_info(), settings=VideoSettings(queue_frames=8))
    start = time.perf_counter()
    accepted = [writer.submit(make_frame(i)) for i in range(40)]
    assert time.perf_counter() - start < 0.5  # the camera's thread never waited (40 encodes take 0.8 s)
    counts = writer.close()
    assert counts["written"] == sum(accepted) and counts["dropped"] == 40 - sum(accepted) > 0
    assert counts["depth_skipped"] >= 1
    stream = read_camera_stream(tmp_path / "t.wrist.video")
    assert stream.footer["dropped"] == counts["dropped"]
    assert np.all(np.diff(stream.meta["sequence"]) >= 1)  # in order, gaps where dropped


KILL_CHILD = r"""
import sys, time
sys.path.insert(0, sys.argv[2])
from hardware.video import CameraStreamWriter, VideoSettings
from tests.camera_builders import camera_info, make_frame
writer = CameraStreamWriter(sys.argv[1], camera_info(), settings=VideoSettings(fsync_interval_s=0.2))
print("ready", flush=True)
index, reported = 0, 0
while True:
    writer.submit(make_frame(index))
    index += 1
    time.sleep(1 / 30)
    written = writer.counters()["written"]
    if written != reported:
        reported = written
        print("written", written, flush=True)
"""


def test_a_stream_killed_by_sigkill_reads_back_up_to_its_last_written_frame(tmp_path):
    path = tmp_path / "kill.wrist.video"
    child = subprocess.Popen([sys.executable, "-c", KILL_CHILD, str(path), str(ROOT)], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        reported = 0
        for line in child.stdout:
            reported = int(line.split()[1])
            if reported >= 20:
                break
        os.kill(child.pid, signal.SIGKILL)
        rest, errors = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL, errors
    for line in rest.splitlines():
        reported = max(reported, int(line.split()[1]))
    stream = read_camera_stream(path)
    assert stream.cut  # no footer: it was killed
    # every frame reported written was on disk (the kernel had it); at most the one being written is extra
    assert reported <= stream.num_frames <= reported + 1
    assert np.array_equal(stream.meta["sequence"], np.arange(stream.num_frames))
    assert np.array_equal(stream.meta["stamp_s"], [make_frame(i).stamp_s for i in range(stream.num_frames)])
    decoded = dict(decode_color(stream))
    assert sorted(decoded) == list(range(stream.num_frames))
    assert min(psnr(decoded[i], color_pattern(i)) for i in decoded) > 30.0
    assert all(np.array_equal(decode_depth(stream, i), depth_pattern(i)) for i in range(stream.num_frames))


def test_a_trials_cameras_are_named_in_its_record_and_read_back_beside_it(tmp_path):
    wrist, external = PushCamera("wrist"), PushCamera("external")
    trial_path = tmp_path / "paco-000.trial"
    with TrialCameras(trial_path, [wrist, external]) as streams:
        entry = streams.header_entry()
        with TrialRecorder(trial_path, {"trial_id": "paco-000", "method": "paco", "cameras": entry}):
            for index in range(12):
                wrist.push(make_frame(index, role="wrist"))
                if index % 2 == 0:
                    external.push(make_frame(index // 2, role="external", stamp_s=100.0 + index / 30.0))
            wrist.emit(100.2, "disconnected", reason="test")
            streams.event(100.3, "vision_refused", reasons=["STALE"])
    assert entry["wrist"]["file"] == "paco-000.wrist.video" and entry["external"]["serial"] == "external-0001"
    assert camera_stream_path(trial_path, "wrist") == tmp_path / "paco-000.wrist.video"
    trial = read_trial(trial_path)
    cameras = read_trial_cameras(trial_path, trial.header)
    assert cameras["wrist"].num_frames == 12 and cameras["external"].num_frames == 6
    assert cameras["wrist"].footer["camera_counters"]["frames"] == 12
    kinds = [kind for _t, kind, _d in cameras["wrist"].events]
    assert kinds == ["disconnected", "vision_refused"]
    assert [kind for _t, kind, _d in cameras["external"].events] == ["vision_refused"]
    assert not wrist._callbacks and not wrist._events  # the trial's writers left the cameras
    assert read_trial_cameras(trial_path).keys() == {"wrist", "external"}  # found by name without a header
