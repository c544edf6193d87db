"""`python -m hardware.camera_cli`: list, check (on the SDK's software device, and a missing camera), calibrate
a capture set (saved only when good), the self-test, and the capture of one calibration view."""

import threading
import time

import numpy as np
import pytest

from hardware import camera_cli
from hardware.camera_calibration import CameraCalibration, pose_to_matrix, save_capture, synthetic_capture
from hardware.cameras import Intrinsics
from hardware.interfaces import PoseSample
from hardware.realsense import DeviceSource
from hardware.realsense_software import SoftwareRealSense
from tests.camera_builders import ClockedCamera


def run(argv, capsys):
    code = camera_cli.main(argv)
    return code, capsys.readouterr()


def test_list_says_when_no_camera_is_connected(capsys):
    code, printed = run(["list"], capsys)
    assert code == 0 and "no RealSense camera connected" in printed.out


def test_check_of_a_missing_camera_names_its_role_and_serial(capsys):
    with pytest.raises(SystemExit) as exit_info:
        camera_cli.main(["check", "--role", "wrist", "--serial", "123456", "--seconds", "1"])
    assert exit_info.value.code == 2
    assert "wrist camera (D435I) serial 123456 is not connected" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        camera_cli.main(["check", "--role", "chest", "--serial", "1"])
    assert "--role must be wrist or external" in capsys.readouterr().err


def test_check_streams_a_camera_and_reports_what_it_read(capsys):
    color = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, "inverse_brown_conrady")
    software = SoftwareRealSense(serial="555", color_intrinsics=color)
    stop = threading.Event()

    def stream():
        index = 0
        while not stop.is_set():
            software.inject(np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 700, np.uint16),
                            timestamp_ms=time.time() * 1000.0 - 25.0, frame_number=index)
            index += 1
            time.sleep(1 / 30)

    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    try:
        args = camera_cli.build_parser().parse_args(["check", "--role", "wrist", "--serial", "555", "--seconds", "1",
                                                     "--width", "64", "--height", "48"])
        report = camera_cli.check_command(args, None, source=DeviceSource(software.device))
    finally:
        stop.set()
        feeder.join()
    printed = capsys.readouterr().out
    assert report["frames"] >= 15 and 15 < report["rate_hz"] < 35  # 30 Hz injected, slower on a loaded machine
    assert 0.0245 <= report["latency_mean_s"] <= 0.2  # 25 ms injected
    assert "serial 555" in printed and "fx 50.00" in printed and "host mapping" in printed
    assert "last frame after stopping" in printed


def test_calibrate_writes_a_good_capture_set_and_refuses_a_poor_one(tmp_path, capsys):
    capture = synthetic_capture("wrist", views=10, seed=5)
    save_capture(tmp_path / "good", capture["images"], capture["tool_poses"], capture["intrinsics"], role="wrist",
                 serial="843112070001")
    code, printed = run(["calibrate", str(tmp_path / "good"), "--out", str(tmp_path / "wrist.json")], capsys)
    assert code == 0 and f"wrote {tmp_path / 'wrist.json'}" in printed.out
    assert CameraCalibration.load(tmp_path / "wrist.json").view_count == 10
    rng = np.random.default_rng(1)
    shaken = [p @ pose_to_matrix(np.concatenate([rng.normal(0, 0.004, 3), rng.normal(0, 0.01, 3)]))
              for p in capture["tool_poses"]]
    save_capture(tmp_path / "poor", capture["images"], shaken, capture["intrinsics"], role="wrist")
    with pytest.raises(SystemExit) as exit_info:
        camera_cli.main(["calibrate", str(tmp_path / "poor"), "--out", str(tmp_path / "poor.json")])
    assert exit_info.value.code == 2 and "refusing to save a poor wrist camera calibration" in capsys.readouterr().err
    assert not (tmp_path / "poor.json").exists()
    with pytest.raises(SystemExit):
        camera_cli.main(["calibrate", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.json")])
    assert "is not a capture folder" in capsys.readouterr().err


def test_selftest_runs_every_step_without_a_camera(tmp_path, capsys):
    code, printed = run(["selftest", "--out", str(tmp_path)], capsys)
    assert code == 0, printed.err
    for line in ("sdk: pyrealsense2", "driver on the software device:", "recording and playback:", "camera stream: 10 frames written, 10 decoded",
                 "wrist calibration on a synthetic cell:", "external calibration on a synthetic cell:"):
        assert line in printed.out, printed.out
    assert printed.out.count("quality ok") == 2


class StillRobot:
    def __init__(self, clock, drift_m_per_s=0.0):
        self.clock, self.drift = clock, drift_m_per_s

    def tcp_pose(self):
        pose = np.array([0.4, 0.0, 0.3, 3.14, 0.0, 0.0])
        pose[0] += self.drift * self.clock()
        return PoseSample(pose, np.zeros(6), self.clock())


class FakeTime:
    def __init__(self):
        self.now = 50.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds


def test_capture_view_takes_a_frame_captured_after_the_arm_settled():
    clock = FakeTime()
    camera = ClockedCamera(clock, t0=49.0)
    image, pose = camera_cli.capture_view(StillRobot(clock), camera, settle_s=0.3, clock=clock, sleep=clock.sleep)
    assert image.shape == (48, 64, 3) and pose[0] == pytest.approx(0.4)
    assert camera.latest().stamp_s >= 50.3
    with pytest.raises(RuntimeError, match="the arm moved"):
        camera_cli.capture_view(StillRobot(clock, drift_m_per_s=0.01), camera, clock=clock, sleep=clock.sleep)
    gone = ClockedCamera(clock, t0=49.0, plan=lambda k: None)
    with pytest.raises(RuntimeError, match="no frame captured within"):
        camera_cli.capture_view(StillRobot(clock), gone, clock=clock, sleep=clock.sleep)
