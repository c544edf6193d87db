"""A RealSense that is not plugged in: librealsense's own software device, so the driver runs without a camera.

Owns `SoftwareRealSense`: an `rs.software_device` with a depth sensor ("Stereo Module", z16, a depth-units
option) and a colour sensor ("RGB Camera", rgb8), each stream with its own intrinsics, the depth-to-colour
extrinsics registered, and a frame matcher, so that the SDK's syncer, `rs.align`, frame metadata and
recorder treat it like a D400. Frames are injected (`inject`) with the timestamp, timestamp domain, frame
number and exposure the caller chooses, which is how the tests make drops, stale frames and timestamp jumps;
`record` writes such frames to a librealsense recording (`.db3`) through `rs.recorder`, which
`hardware.realsense.PlaybackSource` plays back. Used by the tests and by `python -m hardware.camera_cli
selftest`; nothing on the robot's control path imports it.

What librealsense 2.59 does *not* allow here: a software device added to a context (`add_to`) is not
listed by `query_devices`, so `rs.pipeline` cannot open it; the driver therefore opens sensors itself on
every source (live, playback, software), and the live USB lookup is exercised only in its not-found path.
"""

from __future__ import annotations

import collections
import time
from typing import Iterable, Optional

import numpy as np

from hardware.cameras import Intrinsics, RigidTransform
from hardware.realsense import import_sdk

_MODELS = {"none": "none", "brown_conrady": "brown_conrady", "inverse_brown_conrady": "inverse_brown_conrady",
           "modified_brown_conrady": "modified_brown_conrady"}


def _rs_intrinsics(rs, intrinsics: Intrinsics):
    out = rs.intrinsics()
    out.width, out.height = intrinsics.width, intrinsics.height
    out.fx, out.fy, out.ppx, out.ppy = intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    out.model = getattr(rs.distortion, _MODELS[intrinsics.model])
    out.coeffs = list(intrinsics.coeffs)
    return out


class SoftwareRealSense:
    """A software D400: `device` is the `rs.software_device` to hand to `hardware.realsense.DeviceSource`."""

    def __init__(self, *, serial: str = "000000000001", name: str = "Intel RealSense D435I", fps: int = 30,
                 color_intrinsics: Intrinsics, depth_intrinsics: Optional[Intrinsics] = None,
                 depth_scale_m: float = 0.001, depth_to_color: Optional[RigidTransform] = None,
                 extra_color_modes: Iterable[tuple] = ()):
        rs = self.rs = import_sdk()
        self.color_intrinsics = color_intrinsics
        self.depth_intrinsics = depth_intrinsics or color_intrinsics
        self.fps = int(fps)
        device = self.device = rs.software_device()
        device.register_info(rs.camera_info.serial_number, serial)
        device.register_info(rs.camera_info.name, name)
        device.register_info(rs.camera_info.firmware_version, "software")
        self.depth_sensor = device.add_sensor("Stereo Module")
        self.color_sensor = device.add_sensor("RGB Camera")
        self.depth_profile = self._add_stream(self.depth_sensor, rs.stream.depth, rs.format.z16, 2,
                                              self.depth_intrinsics, self.fps, uid=0)
        self.color_profile = self._add_stream(self.color_sensor, rs.stream.color, rs.format.rgb8, 3,
                                              color_intrinsics, self.fps, uid=1)
        for uid, (width, height, mode_fps) in enumerate(extra_color_modes, start=2):
            scale = width / color_intrinsics.width
            other = Intrinsics(width, height, color_intrinsics.fx * scale, color_intrinsics.fy * scale,
                               color_intrinsics.ppx * scale, color_intrinsics.ppy * scale)
            self._add_stream(self.color_sensor, rs.stream.color, rs.format.rgb8, 3, other, mode_fps, uid=uid)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale_m))
        extrinsics = rs.extrinsics()
        transform = depth_to_color or RigidTransform(np.eye(3), np.zeros(3), "color", "depth")
        extrinsics.rotation = transform.rotation.T.reshape(-1).tolist()  # librealsense stores it column-major
        extrinsics.translation = transform.translation_m.tolist()
        self.depth_profile.register_extrinsics_to(self.color_profile, extrinsics)
        device.create_matcher(rs.matchers.dlr_c)
        self._buffers: collections.deque = collections.deque(maxlen=512)  # pixels stay alive while the SDK may read them

    @staticmethod
    def _add_stream(sensor, stream, fmt, bpp, intrinsics: Intrinsics, fps: int, uid: int):
        rs = import_sdk()
        video = rs.video_stream()
        video.type, video.index, video.uid = stream, 0, uid
        video.width, video.height, video.fps, video.bpp, video.fmt = intrinsics.width, intrinsics.height, fps, bpp, fmt
        video.intrinsics = _rs_intrinsics(rs, intrinsics)
        return sensor.add_video_stream(video)

    def inject(self, color: np.ndarray, depth: Optional[np.ndarray], *, timestamp_ms: float, frame_number: int,
               domain: str = "global_time", exposure_us: Optional[float] = None,
               depth_timestamp_ms: Optional[float] = None) -> None:
        """Push one colour image (H, W, 3) uint8 and one depth image (h, w) uint16 (None: colour only) into the
        sensors, stamped `timestamp_ms` in the named librealsense timestamp domain."""
        rs = self.rs
        domain_value = getattr(rs.timestamp_domain, domain)
        pairs = [(self.depth_sensor, self.depth_profile, depth, 2, depth_timestamp_ms or timestamp_ms),
                 (self.color_sensor, self.color_profile, color, 3, timestamp_ms)]
        for sensor, profile, image, bpp, stamp in pairs:
            if image is None:
                continue
            pixels = np.ascontiguousarray(image)
            self._buffers.append(pixels)
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = pixels.shape[1] * bpp
            frame.timestamp = float(stamp)
            frame.domain = domain_value
            frame.frame_number = int(frame_number)
            frame.profile = profile.as_video_stream_profile()
            if exposure_us is not None:
                sensor.set_metadata(rs.frame_metadata_value.actual_exposure, int(exposure_us))
            sensor.on_video_frame(frame)

    def record(self, path, frames: Iterable[tuple], *, pace_s: Optional[float] = None) -> int:
        """Write frames `(color, depth, timestamp_ms, frame_number[, exposure_us])` to the librealsense
        recording `path` (.db3) by streaming them through the SDK's recorder; returns how many were injected.

        The recorder files each frame under the host time it arrived, and real-time playback paces by that
        time, so frames are injected `pace_s` apart (default one frame period): a recording injected in a
        burst plays back as a burst, one sensor's frames before the other's, which no syncer can pair."""
        pace_s = 1.0 / self.fps if pace_s is None else pace_s
        rs = self.rs
        recorder = rs.recorder(str(path), self.device)
        syncer = rs.syncer(64)
        sensors = [(self.depth_sensor, self.depth_profile), (self.color_sensor, self.color_profile)]
        count = 0
        try:
            for sensor, profile in sensors:
                sensor.open(profile)
                sensor.start(syncer)
            for item in frames:
                color, depth, stamp, number = item[:4]
                self.inject(color, depth, timestamp_ms=stamp, frame_number=number,
                            exposure_us=item[4] if len(item) > 4 else None)
                count += 1
                while syncer.poll_for_frames():  # keep the syncer's queue from filling
                    pass
                if pace_s:
                    time.sleep(pace_s)
            time.sleep(0.05)
        finally:
            for sensor, _profile in sensors:
                try:
                    sensor.stop()
                    sensor.close()
                except RuntimeError:
                    pass
            del recorder  # the recording is finalised when the recorder goes
        return count
