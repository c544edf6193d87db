"""The camera streams of a trial: one crash-safe file per camera beside the trial record, and its reader.

Owns the file format (`VIDEO_MAGIC`, the per-frame record `FRAME_HEAD`), the encoding settings
(`VideoSettings`), the writer (`CameraStreamWriter`: a queue and a thread per camera, so the camera's thread
never waits on the encoder or the disk), the reader (`read_camera_stream` -> `CameraStream`), the decoders
(`decode_color`, `decode_depth`) and the glue to a trial (`camera_stream_path`, `TrialCameras`,
`read_trial_cameras`). The trial record itself (wrench, proposals, shield trace) stays `hardware.recorder`'s;
both are on the loop's clock, so they share one timeline (`hardware.trial_view`). No JAX.

Why this format:

* Colour is H.264 (libx264 through PyAV): preset ultrafast, tune zerolatency, no B-frames, yuv420p, CRF
  `crf`, a keyframe at least every `keyframe_interval` frames. Zerolatency makes the encoder hand back each
  frame's packet at once, one packet per frame, so every frame is complete on disk as soon as it is written,
  and SPS/PPS come in-band before every keyframe (Annex B), so decoding can start at any keyframe. It is
  about 9x smaller than JPEG at quality 90 (640x480: ~4 kB against ~39 kB a frame in our measurement) and
  costs ~7 ms a frame on one core of this 2-core machine; rerun plays these packets natively (`VideoStream`).
* Depth is a 16-bit PNG per frame, lossless (depth must keep its millimetres; H.264 is 8-bit and lossy), which
  any image library reads and rerun shows natively (`EncodedDepthImage`). PNG costs ~30 ms for a noisy
  640x480 depth image here, so the writer keeps depth for every `depth_every`-th frame and skips it (counted,
  `has_depth` false) for a frame that finds the queue more than half full: the colour stream stays complete.
* The container is not MP4 (its index is written at the end, so a killed recorder leaves an unreadable
  file) nor a bare H.264 stream (no per-frame stamps or metadata): it is the framing of `hardware.recorder`
  (sync, kind, length, CRC-32, payload). One `V` frame per camera frame holds its loop-clock stamp, the
  device's frame number, timestamp and exposure, the H.264 packet and the depth PNG. Each is written with
  `os.write` on an unbuffered descriptor as soon as it is encoded: a SIGKILL loses only the frames still in
  the queue and at worst tears the one being written, which the reader discards (`CameraStream.tail_error`).
  The writer thread fsyncs every `fsync_interval_s`.

File: `VIDEO_MAGIC`, then an `H` frame (JSON: format, camera info with intrinsics, depth scale, serial and
model, the settings, the caller's header), `V` frames, `E` event frames (JSON `{"time_s", "kind", "data"}`:
disconnects, reconnects, timestamp jumps, drops, refused frames) and an `F` footer (JSON counters) written
only by `close`. A file without a footer is a cut stream.
"""

from __future__ import annotations

import dataclasses
import fractions
import json
import math
import os
import queue
import struct
import threading
import time
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

import numpy as np

from hardware.cameras import CameraInfo, RGBDFrame
from hardware.recorder import encode_frame, scan_frames

VIDEO_MAGIC = b"PACO-VIDEO v1\n"
FORMAT_VERSION = 1
# sequence, device frame number, stamp_s, arrival_s, device_stamp_ms, exposure_us, flags, colour bytes, depth bytes
FRAME_HEAD = struct.Struct("<qqddddBII")
KEYFRAME, CLOCK_JUMP, HAS_DEPTH = 1, 2, 4
FILE_SUFFIX = ".video"
META_FIELDS = ("sequence", "device_frame_number", "stamp_s", "arrival_s", "device_stamp_ms", "exposure_us",
               "keyframe", "clock_jump", "has_depth")


@dataclasses.dataclass(frozen=True)
class VideoSettings:
    """Encoder and writer settings (see the module docstring for the reasons)."""

    crf: int = 23  # H.264 constant rate factor: 0 lossless .. 51 worst; 23 is x264's default
    keyframe_interval: int = 30  # frames; one second at 30 Hz
    depth_every: int = 1  # keep depth for every n-th frame
    png_compression: int = 1  # zlib level of the depth PNG (1: fastest)
    queue_frames: int = 64  # frames waiting for the encoder before new ones are dropped (counted)
    fsync_interval_s: float = 1.0

    def __post_init__(self):
        for name, low, high in (("crf", 0, 51), ("keyframe_interval", 1, 10_000), ("depth_every", 1, 10_000),
                                ("png_compression", 0, 9), ("queue_frames", 2, 100_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"VideoSettings.{name} must be an integer in [{low}, {high}], got {value!r}")
        value = self.fsync_interval_s
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"VideoSettings.fsync_interval_s must be a finite number > 0, got {value!r}")


def _av():
    import av

    return av


def _cv2():
    import cv2

    return cv2


class _H264Encoder:
    """RGB frames -> one Annex-B H.264 packet each (libx264, zerolatency, no B-frames)."""

    def __init__(self, width: int, height: int, fps: float, settings: VideoSettings):
        if width % 2 or height % 2:
            raise ValueError(f"H.264 in yuv420p needs an even width and height, got {width}x{height}")
        av = _av()
        context = av.CodecContext.create("libx264", "w")
        context.width, context.height, context.pix_fmt = width, height, "yuv420p"
        rate = fractions.Fraction(fps).limit_denominator(1000)
        context.time_base, context.framerate = 1 / rate, rate
        context.gop_size, context.max_b_frames = settings.keyframe_interval, 0
        context.thread_count = 1  # frame threads would delay packets; one core is plenty at ~7 ms a frame
        context.options = {"preset": "ultrafast", "tune": "zerolatency", "crf": str(settings.crf)}
        context.open()
        self._context, self._index = context, 0
        self._av = av

    def encode(self, rgb: np.ndarray) -> tuple:
        """(packet bytes, is keyframe) for one (H, W, 3) uint8 RGB image."""
        yuv = _cv2().cvtColor(rgb, _cv2().COLOR_RGB2YUV_I420)
        frame = self._av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        frame.pts = self._index
        self._index += 1
        packets = self._context.encode(frame)
        if len(packets) != 1:
            raise RuntimeError(f"the H.264 encoder returned {len(packets)} packets for one frame (zerolatency "
                               f"should give exactly one); the stream would lose frame boundaries")
        return bytes(packets[0]), bool(packets[0].is_keyframe)


def encode_depth_png(depth: np.ndarray, compression: int = 1) -> bytes:
    ok, data = _cv2().imencode(".png", np.ascontiguousarray(depth, dtype=np.uint16),
                               [_cv2().IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise RuntimeError("OpenCV could not encode the depth image as PNG")
    return data.tobytes()


def _json(value) -> bytes:
    def default(item):
        if isinstance(item, (np.integer,)):
            return int(item)
        if isinstance(item, (np.floating,)):
            return float(item)
        if isinstance(item, np.ndarray):
            return item.tolist()
        raise TypeError(f"cannot record a {type(item).__name__}")

    def clean(item):
        if isinstance(item, float) and not math.isfinite(item):
            return repr(item)
        if isinstance(item, dict):
            return {str(k): clean(v) for k, v in item.items()}
        if isinstance(item, (list, tuple)):
            return [clean(v) for v in item]
        return item

    return json.dumps(clean(value), default=default, allow_nan=False, separators=(",", ":")).encode("utf-8")


# ------------------------------------------------------------------------------------------ the writer

_STOP = object()


class CameraStreamWriter:
    """Writes one camera's stream to `path` (created; an existing file is never overwritten).

    Subscribe it to the camera (`camera.subscribe(writer)`: it is callable) or call `submit(frame)`;
    neither ever blocks. `event(time_s, kind, data)` records an event in order with the frames (the
    signature of `RealSenseCamera.subscribe_events`). `close(footer)` writes what is queued, the footer
    and fsyncs; without `close` the stream reads as cut, up to its last written frame."""

    def __init__(self, path, info: CameraInfo, *, settings: VideoSettings = VideoSettings(),
                 header: Optional[Mapping] = None, clock=time.monotonic):
        self.path, self.info, self.settings = Path(path), info, settings
        self._clock = clock
        self._encoder = _H264Encoder(info.width, info.height, info.fps, settings)
        self._queue: queue.Queue = queue.Queue(maxsize=settings.queue_frames)
        self._counts = {"submitted": 0, "written": 0, "dropped": 0, "rejected": 0, "depth_written": 0,
                        "depth_skipped": 0, "keyframes": 0, "bytes": 0, "events": 0}
        self._lock = threading.Lock()
        self._error: Optional[BaseException] = None
        self._closed = False
        full_header = {"format": "paco-video", "format_version": FORMAT_VERSION, "camera": info.to_dict(),
                       "settings": dataclasses.asdict(settings), "codec": {"color": "h264", "depth": "png16"},
                       "frame_head": [FRAME_HEAD.format, list(META_FIELDS)], **dict(header or {})}
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        try:
            self._write(VIDEO_MAGIC + encode_frame(b"H", _json(full_header)))
            os.fsync(self._fd)
        except BaseException:
            os.close(self._fd)
            raise
        self._thread = threading.Thread(target=self._run, name=f"video-{info.role}", daemon=True)
        self._thread.start()

    def __call__(self, frame: RGBDFrame) -> None:
        self.submit(frame)

    def submit(self, frame: RGBDFrame) -> bool:
        """Queue one frame; False (and counted as dropped) when the queue is full, closed or failed."""
        with self._lock:
            self._counts["submitted"] += 1
            if self._closed or self._error is not None:
                self._counts["dropped"] += 1
                return False
        try:
            self._queue.put_nowait(frame)
            return True
        except queue.Full:
            with self._lock:
                self._counts["dropped"] += 1
            return False

    def event(self, time_s: float, kind: str, data: Optional[Mapping] = None) -> None:
        """Record an event (queued with the frames, so it lands between the frames around it)."""
        if not (isinstance(kind, str) and kind):
            raise ValueError(f"CameraStreamWriter.event: kind must be a non-empty string, got {kind!r}")
        if not (isinstance(time_s, (int, float)) and math.isfinite(time_s)):
            raise ValueError(f"CameraStreamWriter.event({kind!r}): time_s must be finite, got {time_s!r}")
        if not self._closed:
            try:
                self._queue.put_nowait(("event", float(time_s), kind, dict(data or {})))
            except queue.Full:
                with self._lock:
                    self._counts["dropped"] += 1

    def counters(self) -> dict:
        with self._lock:
            return dict(self._counts)

    def close(self, footer: Optional[Mapping] = None) -> dict:
        """Write everything queued, then the footer (the writer's counters plus `footer`), fsync, close.
        Returns the counters. Raises the writer thread's error, if it had one. A second call does nothing."""
        if self._closed:
            return self.counters()
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        try:
            if self._error is None:
                self._write(encode_frame(b"F", _json({**self.counters(), **dict(footer or {})})))
            os.fsync(self._fd)
        finally:
            os.close(self._fd)
        if self._error is not None:
            raise RuntimeError(f"{self.path}: the camera stream writer failed: {self._error}") from self._error
        return self.counters()

    def __enter__(self) -> "CameraStreamWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close(None if exc[0] is None else {"closed_by": f"{exc[0].__name__}: {exc[1]}"})

    # -- the thread

    def _run(self) -> None:
        last_sync = self._clock()
        written_since_sync = False
        index = 0
        while True:
            try:
                item = self._queue.get(timeout=self.settings.fsync_interval_s)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            try:
                if isinstance(item, tuple):
                    _tag, time_s, kind, data = item
                    self._write(encode_frame(b"E", _json({"time_s": time_s, "kind": kind, "data": data})))
                    self._count("events")
                    written_since_sync = True
                elif item is not None:
                    if self._write_frame(item, index):
                        index += 1
                        written_since_sync = True
                now = self._clock()
                if written_since_sync and now - last_sync >= self.settings.fsync_interval_s:
                    os.fsync(self._fd)
                    last_sync, written_since_sync = now, False
            except Exception as error:  # noqa: BLE001 - kept, reported by close(); the stream stops here
                self._error = error
                return

    def _write_frame(self, frame: RGBDFrame, index: int) -> bool:
        expected = (self.info.height, self.info.width)
        color = frame.color
        if not (isinstance(color, np.ndarray) and color.dtype == np.uint8 and color.shape == expected + (3,)):
            self._count("rejected")
            self._write(encode_frame(b"E", _json({"time_s": frame.arrival_s, "kind": "frame_rejected",
                                                 "data": {"sequence": frame.sequence,
                                                          "reason": f"colour is not {expected + (3,)} uint8"}})))
            return False
        packet, keyframe = self._encoder.encode(np.ascontiguousarray(color))
        depth_bytes = b""
        if frame.depth is not None and frame.depth.shape == expected and index % self.settings.depth_every == 0:
            if self._queue.qsize() > self.settings.queue_frames // 2:
                self._count("depth_skipped")
            else:
                depth_bytes = encode_depth_png(frame.depth, self.settings.png_compression)
        flags = (KEYFRAME if keyframe else 0) | (CLOCK_JUMP if frame.clock_jump else 0) | (HAS_DEPTH if depth_bytes else 0)
        head = FRAME_HEAD.pack(frame.sequence, frame.device_frame_number, frame.stamp_s, frame.arrival_s,
                               frame.device_stamp_ms, frame.exposure_us, flags, len(packet), len(depth_bytes))
        self._write(encode_frame(b"V", head + packet + depth_bytes))
        with self._lock:
            self._counts["written"] += 1
            self._counts["keyframes"] += int(keyframe)
            self._counts["depth_written"] += int(bool(depth_bytes))
        return True

    def _count(self, name: str) -> None:
        with self._lock:
            self._counts[name] += 1

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            with self._lock:
                self._counts["bytes"] += written


# ------------------------------------------------------------------------------------------ the reader

@dataclasses.dataclass(frozen=True)
class CameraStream:
    """One camera stream as read back: `meta` maps each of `META_FIELDS` to an array over frames;
    `color_packets[i]` and `depth_png[i]` (None where no depth was kept) are frame i's payloads."""

    path: Path
    header: dict
    info: CameraInfo
    meta: dict
    color_packets: tuple
    depth_png: tuple
    events: tuple  # (time_s, kind, data)
    footer: Optional[dict]
    discarded_bytes: int
    tail_error: Optional[str]

    @property
    def num_frames(self) -> int:
        return len(self.color_packets)

    @property
    def cut(self) -> bool:
        return self.footer is None

    @property
    def role(self) -> str:
        return self.info.role


def read_camera_stream(path) -> CameraStream:
    """Read a camera stream; stops cleanly at a torn or corrupt tail and says how many bytes it discarded.
    Raises ValueError naming the path when the file is not a camera stream or its header is unreadable."""
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(VIDEO_MAGIC):
        raise ValueError(f"{path}: not a camera stream (does not start with {VIDEO_MAGIC!r})")
    frames, offset, tail_error = scan_frames(data, len(VIDEO_MAGIC))
    if not frames or frames[0][0] != b"H":
        raise ValueError(f"{path}: header frame missing or unreadable ({tail_error or 'first frame is not H'})")
    try:
        header = json.loads(frames[0][1])
        info = CameraInfo.from_dict(header["camera"], str(path))
    except (ValueError, KeyError) as error:
        raise ValueError(f"{path}: header is not a camera stream header: {error}") from None
    columns = {name: [] for name in META_FIELDS}
    packets, depths, events, footer = [], [], [], None
    for index, (kind, payload, start) in enumerate(frames[1:], start=1):
        if footer is not None:
            tail_error, offset = tail_error or f"frame {index} follows the footer", start
            break
        if kind == b"V":
            if len(payload) < FRAME_HEAD.size:
                tail_error, offset = f"video frame {index} is shorter than its head", start
                break
            *values, flags, color_len, depth_len = FRAME_HEAD.unpack_from(payload)
            if FRAME_HEAD.size + color_len + depth_len != len(payload):
                tail_error, offset = f"video frame {index}: lengths do not add up", start
                break
            for name, value in zip(META_FIELDS[:6], values):
                columns[name].append(value)
            columns["keyframe"].append(bool(flags & KEYFRAME))
            columns["clock_jump"].append(bool(flags & CLOCK_JUMP))
            columns["has_depth"].append(bool(flags & HAS_DEPTH))
            body = payload[FRAME_HEAD.size:]
            packets.append(body[:color_len])
            depths.append(body[color_len:] if depth_len else None)
        elif kind == b"E":
            record = json.loads(payload)
            events.append((record["time_s"], record["kind"], record["data"]))
        elif kind == b"F":
            footer = json.loads(payload)
        else:
            tail_error, offset = f"frame {index} has unknown kind {kind!r}", start
            break
    dtypes = {"sequence": np.int64, "device_frame_number": np.int64, "keyframe": bool, "clock_jump": bool,
              "has_depth": bool}
    meta = {name: np.asarray(values, dtype=dtypes.get(name, np.float64)) for name, values in columns.items()}
    return CameraStream(path=path, header=header, info=info, meta=meta, color_packets=tuple(packets),
                        depth_png=tuple(depths), events=tuple(events), footer=footer,
                        discarded_bytes=len(data) - offset, tail_error=tail_error)


def decode_color(stream: CameraStream, indices: Optional[Sequence[int]] = None) -> Iterator[tuple]:
    """(frame index, (H, W, 3) uint8 RGB) for `indices` (default all), decoding from the keyframe before the
    first one wanted. A frame that cannot be decoded (a stream starting without a keyframe) is skipped."""
    wanted = sorted(set(range(stream.num_frames) if indices is None else indices))
    if not wanted:
        return
    keyframes = np.flatnonzero(stream.meta["keyframe"][:wanted[0] + 1])
    start = int(keyframes[-1]) if keyframes.size else 0
    av = _av()
    decoder = av.CodecContext.create("h264", "r")
    wanted_set = set(wanted)
    for index in range(start, wanted[-1] + 1):
        for frame in decoder.decode(av.Packet(stream.color_packets[index])):
            if index in wanted_set:
                yield index, frame.to_ndarray(format="rgb24")


def decode_depth(stream: CameraStream, index: int) -> Optional[np.ndarray]:
    """Frame `index`'s raw uint16 depth (metres = raw * info.depth_scale_m), or None if none was kept."""
    png = stream.depth_png[index]
    if png is None:
        return None
    cv2 = _cv2()
    depth = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16:
        raise ValueError(f"{stream.path}: depth of frame {index} is not a 16-bit PNG")
    return depth


# ------------------------------------------------------------------------------------------ a trial's cameras

def camera_stream_path(trial_path, role: str) -> Path:
    """`runs/trials/paco-000.trial` -> `runs/trials/paco-000.wrist.video`."""
    trial_path = Path(trial_path)
    return trial_path.with_name(f"{trial_path.stem}.{role}{FILE_SUFFIX}")


class TrialCameras:
    """The camera streams of one trial: a writer per camera, subscribed for the trial's duration.

    Open it before the `TrialRecorder` and put `header_entry()` in the trial header under "cameras", so the
    trial record names its streams:

        with TrialCameras(trial_path, cameras) as streams:
            header["cameras"] = streams.header_entry()
            with TrialRecorder(trial_path, header) as recorder:
                ...
    """

    def __init__(self, trial_path, cameras: Sequence, *, settings: VideoSettings = VideoSettings(),
                 header: Optional[Mapping] = None):
        self.trial_path = Path(trial_path)
        self.cameras = list(cameras)
        self.writers: dict = {}
        try:
            for camera in self.cameras:
                info = camera.info()
                if info.role in self.writers:
                    raise ValueError(f"TrialCameras: two cameras with role {info.role!r}")
                writer = CameraStreamWriter(camera_stream_path(self.trial_path, info.role), info, settings=settings,
                                            header={"trial": self.trial_path.name, **dict(header or {})})
                self.writers[info.role] = writer
                camera.subscribe(writer)
                if hasattr(camera, "subscribe_events"):
                    camera.subscribe_events(writer.event)
        except BaseException:
            self.close()
            raise

    def header_entry(self) -> dict:
        return {role: {"file": writer.path.name, "serial": writer.info.serial, "model": writer.info.model,
                       "intrinsics": writer.info.intrinsics.to_dict(), "depth_scale_m": writer.info.depth_scale_m,
                       "extrinsics": None if writer.info.extrinsics is None else writer.info.extrinsics.to_dict()}
                for role, writer in self.writers.items()}

    def event(self, time_s: float, kind: str, **data) -> None:
        """An event in every stream (the vision client's refusals, say)."""
        for writer in self.writers.values():
            writer.event(time_s, kind, data)

    def close(self) -> dict:
        """Unsubscribe and close every writer (each with its camera's counters in the footer)."""
        counts, errors = {}, []
        for camera in self.cameras:
            try:
                role = camera.info().role
            except RuntimeError:
                continue
            writer = self.writers.get(role)
            if writer is None:
                continue
            camera.unsubscribe(writer)
            if hasattr(camera, "subscribe_events"):
                camera.unsubscribe(writer.event)
            try:
                counts[role] = writer.close({"camera_counters": camera.counters()})
            except RuntimeError as error:
                errors.append(error)
        self.writers = {}
        if errors:
            raise errors[0]
        return counts

    def __enter__(self) -> "TrialCameras":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_trial_cameras(trial_path, header: Optional[Mapping] = None) -> dict:
    """role -> `CameraStream` of a trial: the files its header names under "cameras" (or, for a header
    without them, the `<stem>.<role>.video` files beside it). A named file that is missing raises
    FileNotFoundError naming it."""
    trial_path = Path(trial_path)
    named = (header or {}).get("cameras") or {}
    if named:
        return {role: read_camera_stream(trial_path.with_name(entry["file"])) for role, entry in named.items()}
    streams = {}
    for path in sorted(trial_path.parent.glob(f"{trial_path.stem}.*{FILE_SUFFIX}")):
        stream = read_camera_stream(path)
        streams[stream.role] = stream
    return streams
