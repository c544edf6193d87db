"""`python -m hardware.camera_cli list|check|calibrate|selftest`: the cameras from the command line (hooked
under `paco robot camera ...`).

Owns the option checking of these commands, `capture_view` (one calibration view: the robot held still, a
frame captured after it settled, and the TCP pose it was captured at) and the commands themselves, each a
function of parsed options that prints what it found and returns data (for the tests). No JAX.

    list                                   the RealSense devices on USB (serial, model, firmware, USB type)
    check --role wrist --serial S          stream a few seconds: intrinsics, depth scale, timestamp domain,
                                           clock mapping, rate, latency, counters, the staleness verdict
    calibrate CAPTURE_DIR --out FILE       detect the target in a capture set (`save_capture`'s folder),
                                           calibrate its camera, save only if it meets the quality limits
    selftest [--out DIR]                   without a camera: the SDK's software device through the driver
                                           (align, stamps, reconnect), a .db3 recording played back, a
                                           camera stream written and read, both calibrations on a synthetic cell
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from hardware.cameras import FrameLimits, frame_verdict, refusal_names


class UsageError(Exception):
    """A bad option: the message names it and what it accepts."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hardware.camera_cli",
                                     description="RealSense cameras: list, check, calibrate, self-test.")
    commands = parser.add_subparsers(dest="action", required=True)
    commands.add_parser("list", help="the RealSense devices connected now")
    check = commands.add_parser("check", help="stream one camera for a few seconds and report")
    check.add_argument("--role", required=True, help="wrist (D435i) or external (D415)")
    check.add_argument("--serial", required=True, help="the camera's serial number (see `list`)")
    check.add_argument("--seconds", default="3", help="how long to stream (default 3)")
    check.add_argument("--width", default="640")
    check.add_argument("--height", default="480")
    check.add_argument("--fps", default="30")
    calibrate = commands.add_parser("calibrate", help="calibrate a camera from a capture set")
    calibrate.add_argument("capture", type=Path, help="a capture folder (capture.json and view-NNN.png)")
    calibrate.add_argument("--out", type=Path, required=True, help="the calibration JSON to write")
    selftest = commands.add_parser("selftest", help="check the SDK, the recorder and the calibration without a camera")
    selftest.add_argument("--out", type=Path, default=None, help="keep the self-test's files here")
    return parser


def _integer(option: str, text: str, low: int, high: int) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"{option} must be an integer in [{low}, {high}], got {text!r}") from None
    if not low <= value <= high:
        raise UsageError(f"{option} must be an integer in [{low}, {high}], got {value}")
    return value


# ------------------------------------------------------------------------------------------ list / check

def list_command(out) -> list:
    from hardware.realsense import list_devices

    devices = list_devices()
    if not devices:
        print("no RealSense camera connected", file=out)
    for device in devices:
        print(f"{device['serial_number']}  {device['name']}  firmware {device['firmware_version']}  "
              f"USB {device['usb_type_descriptor'] or '?'}", file=out)
    return devices


def check_command(args, out, *, source=None) -> dict:
    """Stream one camera for `--seconds` and report; `source` replaces the USB lookup (the tests and the
    self-test pass a software device)."""
    from hardware.realsense import RealSenseCamera, RealSenseConfig

    if args.role not in ("wrist", "external"):
        raise UsageError(f"--role must be wrist or external, got {args.role!r}")
    seconds = _integer("--seconds", args.seconds, 1, 600)
    config = RealSenseConfig(role=args.role, serial=args.serial, width=_integer("--width", args.width, 2, 4096),
                             height=_integer("--height", args.height, 2, 4096), fps=_integer("--fps", args.fps, 1, 300))
    camera = RealSenseCamera(config, source)
    frames = []
    camera.subscribe(frames.append)
    camera.start()  # a missing camera raises CameraNotFound naming the role and serial
    try:
        time.sleep(seconds)
        info, counts, latest = camera.info(), camera.counters(), camera.latest()
    finally:
        camera.stop()
    report = {"info": info.to_dict(), "counters": counts, "frames": len(frames)}
    k = info.intrinsics
    print(f"{args.role} camera {info.model} serial {info.serial} ({info.extra.get('firmware') or 'firmware ?'})", file=out)
    print(f"  colour {info.width}x{info.height}@{info.fps:g}: fx {k.fx:.2f} fy {k.fy:.2f} ppx {k.ppx:.2f} ppy {k.ppy:.2f} "
          f"{k.model} {list(k.coeffs)}; depth scale {info.depth_scale_m:g} m", file=out)
    if frames:
        stamps = np.array([f.stamp_s for f in frames])
        latency = np.array([f.latency_s for f in frames])
        rate = (len(frames) - 1) / (stamps[-1] - stamps[0]) if len(frames) > 1 and stamps[-1] > stamps[0] else math.nan
        report.update(rate_hz=rate, latency_mean_s=float(np.nanmean(latency)), latency_max_s=float(np.nanmax(latency)))
        print(f"  {len(frames)} frames, {rate:.1f} Hz, timestamps {frames[-1].timestamp_domain} -> loop clock by the "
              f"{info.extra.get('clock_mapping', '?')} mapping, latency mean {1e3 * report['latency_mean_s']:.1f} ms max "
              f"{1e3 * report['latency_max_s']:.1f} ms", file=out)
    print(f"  counters {counts}", file=out)
    verdict = frame_verdict(latest, time.monotonic(), FrameLimits()) if latest is not None else None
    if verdict is not None:
        print(f"  last frame after stopping: {'admissible' if verdict.admissible else refusal_names(verdict.reasons)} "
              f"(age {verdict.age_s:.3f} s)", file=out)
    return report


# ------------------------------------------------------------------------------------------ calibration

def capture_view(robot, camera, *, settle_s: float = 0.3, timeout_s: float = 2.0, still_m: float = 1e-4,
                 still_rad: float = 1e-3, clock=time.monotonic, sleep=time.sleep) -> tuple:
    """One calibration view: read the TCP pose, wait `settle_s`, take the first frame captured after that,
    read the pose again; the two poses must agree within `still_m` / `still_rad` (the arm was still, so the
    frame and the pose belong together). Returns (RGB image, TCP pose (6,)). Raises RuntimeError naming what
    was missing or moving."""
    first = robot.tcp_pose()
    if first is None:
        raise RuntimeError("capture_view: no TCP pose from the robot")
    settled = clock() + settle_s
    sleep(settle_s)
    deadline = settled + timeout_s
    frame = None
    while clock() < deadline:
        latest = camera.latest()
        if latest is not None and latest.stamp_s >= settled and not latest.clock_jump:
            frame = latest
            break
        sleep(0.01)
    if frame is None:
        raise RuntimeError(f"capture_view: no frame captured within {timeout_s} s after the arm settled")
    second = robot.tcp_pose()
    if second is None:
        raise RuntimeError("capture_view: no TCP pose from the robot after the frame")
    moved_m = float(np.linalg.norm(second.pose[:3] - first.pose[:3]))
    moved_rad = float(np.linalg.norm(second.pose[3:] - first.pose[3:]))
    if moved_m > still_m or moved_rad > still_rad:
        raise RuntimeError(f"capture_view: the arm moved {1e3 * moved_m:.3f} mm / {moved_rad:.4f} rad during the "
                           f"capture (limits {1e3 * still_m:g} mm / {still_rad:g} rad): hold it still")
    return frame.color.copy(), np.asarray(second.pose, dtype=np.float64)


def calibrate_command(args, out):
    from hardware.camera_calibration import PoorCalibration, calibrate_capture

    if not (args.capture / "capture.json").is_file():
        raise UsageError(f"{args.capture} is not a capture folder (no capture.json)")
    calibration, skipped = calibrate_capture(args.capture)
    kept = calibration.view_count
    print(f"{calibration.role} camera {calibration.serial or '?'}: {kept} views"
          + (f" ({len(skipped)} without the target, left out: {skipped})" if skipped else "")
          + f", {calibration.method}", file=out)
    print(f"  camera in {calibration.parent}: translation {np.round(calibration.translation_m, 5).tolist()} m, "
          f"rotation vector {np.round(_rotvec(calibration.rotation), 5).tolist()} rad", file=out)
    print(f"  residual {1e3 * calibration.residual_translation_rms_m:.3f} mm / {calibration.residual_rotation_rms_deg:.3f} "
          f"deg rms, reprojection {calibration.reprojection_rms_px:.3f} px rms, tool rotations span "
          f"{calibration.rotation_spread_deg:.1f} deg (axis ratio {calibration.axis_ratio:.2f})", file=out)
    try:
        calibration.save(args.out)
    except PoorCalibration as error:
        print(f"not saved: {error}", file=out)
        raise UsageError(str(error)) from None
    print(f"wrote {args.out}", file=out)
    return calibration


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(rotation)[0].ravel()


# ------------------------------------------------------------------------------------------ self-test

def selftest_command(args, out) -> dict:
    """What can be checked without a camera, each step printed with its result; returns step -> detail."""
    from hardware.camera_calibration import (calibrate_external_camera, calibrate_wrist_camera, synthetic_capture,
                                             transform_error)
    from hardware.cameras import Intrinsics
    from hardware.realsense import DeviceSource, PlaybackSource, RealSenseCamera, RealSenseConfig, import_sdk
    from hardware.realsense_software import SoftwareRealSense
    from hardware.video import CameraStreamWriter, decode_color, read_camera_stream

    folder = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="camera-selftest-"))
    folder.mkdir(parents=True, exist_ok=True)
    results = {}
    rs = import_sdk()
    results["sdk"] = f"pyrealsense2 {getattr(rs, '__version__', '?')}"
    print(f"sdk: {results['sdk']}", file=out)

    color = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0, "inverse_brown_conrady")
    software = SoftwareRealSense(serial="000000000042", color_intrinsics=color)
    config = RealSenseConfig(role="wrist", width=64, height=48, fps=30, frame_timeout_s=0.5, reconnect_initial_s=0.05)
    camera = RealSenseCamera(config, DeviceSource(software.device))
    camera.start()
    image, depth = np.zeros((48, 64, 3), np.uint8), np.full((48, 64), 800, np.uint16)
    try:
        for index in range(15):
            software.inject(image, depth, timestamp_ms=time.time() * 1000.0 - 20.0, frame_number=index)
            time.sleep(1 / 30)
        time.sleep(0.1)
        frame, counts = camera.latest(), camera.counters()
    finally:
        camera.stop()
    if frame is None:
        raise RuntimeError("selftest: the software device delivered no frame through the driver")
    results["driver"] = f"{counts['frames']} frames, latency {1e3 * frame.latency_s:.1f} ms (20 ms injected)"
    print(f"driver on the software device: {results['driver']}", file=out)

    recording = folder / "software.db3"
    if recording.exists():
        recording.unlink()
    base_ms = time.time() * 1000.0
    software.record(recording, [(image, depth, base_ms + i * 1000 / 30, i) for i in range(10)])
    played = RealSenseCamera(config, PlaybackSource(recording))
    seen = []
    played.subscribe(seen.append)
    played.start()
    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and played.counters()["disconnects"] == 0:
            time.sleep(0.05)
    finally:
        played.stop()
    results["playback"] = f"{len(seen)} frames played back from {recording.name}"
    print(f"recording and playback: {results['playback']}", file=out)

    stream_path = folder / "selftest.wrist.video"
    if stream_path.exists():
        stream_path.unlink()
    writer = CameraStreamWriter(stream_path, camera_info_of(frame))
    for index in range(10):
        writer.submit(frame)
    writer.close()
    stream = read_camera_stream(stream_path)
    results["video"] = f"{stream.num_frames} frames written, {len(dict(decode_color(stream)))} decoded"
    print(f"camera stream: {results['video']}", file=out)

    for role, solve in (("wrist", calibrate_wrist_camera), ("external", calibrate_external_camera)):
        capture = synthetic_capture(role, views=12 if role == "wrist" else 20, seed=0)
        views = [capture["target"].detect(im, capture["intrinsics"]) for im in capture["images"]]
        calibration = solve(capture["tool_poses"], views, capture["intrinsics"], target=capture["target"])
        error_m, error_deg = transform_error(calibration.matrix, capture["truth"])
        results[f"calibration_{role}"] = (f"{1e3 * error_m:.2f} mm, {error_deg:.3f} deg from the truth; quality "
                                          f"{'ok' if not calibration.failures() else calibration.failures()}")
        print(f"{role} calibration on a synthetic cell: {results[f'calibration_{role}']}", file=out)
    print(f"files in {folder}", file=out)
    return results


def camera_info_of(frame):
    from hardware.cameras import CameraInfo

    return CameraInfo(role=frame.role, serial="selftest", model="software", width=frame.intrinsics.width,
                      height=frame.intrinsics.height, fps=30.0, intrinsics=frame.intrinsics,
                      depth_scale_m=frame.depth_scale_m)


def main(argv: Optional[Sequence[str]] = None, out=None) -> int:
    out = sys.stdout if out is None else out
    parser = build_parser()
    args = parser.parse_args(argv)
    from hardware.realsense import CameraError

    try:
        if args.action == "list":
            list_command(out)
        elif args.action == "check":
            check_command(args, out)
        elif args.action == "calibrate":
            calibrate_command(args, out)
        else:
            selftest_command(args, out)
    except (UsageError, CameraError, ValueError) as error:
        parser.exit(2, f"camera_cli: error: {error}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
