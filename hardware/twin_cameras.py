"""The digital twin's cameras: the wrist D435i and the external D415, rendered from the twin's own C MuJoCo state.

Owns `TwinCameraSpec` (one camera: role, the RealSense it stands for, its intrinsics and its extrinsics),
`nominal_specs` (both cameras with a D400 colour stream's nominal intrinsics and the scene's camera mounts, or
the intrinsics and extrinsics of a `hardware.camera_calibration.CameraCalibration` when one is given),
`TwinCamera` (one `hardware.cameras.Camera`: latest frame, subscribers, counters) and `TwinCameraRig` (both
cameras of one `hardware.twin.Twin`, rendered together at the camera rate). A twin camera is a
`hardware.cameras.Camera` like the RealSense driver, so the vision client (`hardware.vision_client`), the
trial's video streams (`hardware.video.TrialCameras`) and the viewer (`hardware.trial_view`) run on the twin
exactly as on the arm.

Renderer: the environment's own JAX ray caster (`envs.camera.render`), fed with C MuJoCo's kinematics of the
twin (geom_xpos, geom_xmat) and the twin's model (geom sizes, colours; the collider's hidden group skipped),
with the camera's pinhole intrinsics (`envs.camera.CameraConfig.intrinsics`) and its extrinsics composed on
the TCP pose (wrist) or the base frame (external). Why not MuJoCo's GL renderer: it needs an OpenGL context,
which the CPU machines this project runs on do not have (`envs.camera.GLUnavailable`), while the JAX camera
runs anywhere and draws the scene the simulated sources were trained on (the same shading, colours and
finishes). JAX is imported lazily, when the first rig is built: the robot's own path (`hardware.loop`, the
drivers, the RealSense cameras) never imports it (`tests/test_hardware_imports.py`).

Frames (the RealSense conventions of `hardware.cameras`): colour RGB uint8; depth uint16 aligned to colour in
units of `DEPTH_SCALE_M` (the D400's default 1 mm), 0 where the ray hits nothing (a stereo sensor's "no
depth"); `stamp_s` is the twin clock at the physics state rendered (simulated time in lock-step,
`time.monotonic` in real time); `timestamp_domain` "loop". Both cameras are rendered from one snapshot, so
they share a stamp.

Timing. Lock-step (`poll`, called by the pacer after every physics step): frame k is captured at
k / `fps` after the reset and delivered `latency_s` later on the simulated clock (a D400 frame reaches the
host 30-70 ms after capture; 0.03 s by default). Real time (`start_realtime`): a thread captures at `fps`
on the twin's clock and delivers each frame when its rendering is done, so a renderer slower than the rate
shows as late and dropped frames (`counters()["drops"]`, `"stale"`), as a starved camera would.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Mapping, Optional, Sequence

import numpy as np

from envs.scene import MATERIALS, camera_mounts
from hardware.cameras import COUNTER_NAMES, CameraInfo, FrameLimits, Intrinsics, RGBDFrame, RigidTransform

DEPTH_SCALE_M = 0.001  # D400 default depth unit
TWIN_FPS = 30.0
# A D400 colour stream at 640 x 480 (the 69 x 42 degree OV2740 sensor read out 4:3): fx = fy ~ 615 px, the
# principal point near the centre. Nominal values; a calibration's own intrinsics replace them.
NOMINAL_FOCAL_PX_640 = 615.0
MODELS = {"wrist": "Intel RealSense D435I (twin)", "external": "Intel RealSense D415 (twin)"}
# MuJoCo's camera frame (x right, y up, looking along -z) -> the optical frame (x right, y down, z forward)
_MJ_TO_OPTICAL = np.diag([1.0, -1.0, -1.0])


def nominal_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """A D400 colour stream's nominal pinhole at `width` x `height` (the 640 x 480 one scaled), no distortion."""
    scale = width / 640.0
    if not math.isclose(height / 480.0, scale, rel_tol=1e-9):
        raise ValueError(f"nominal_intrinsics: {width} x {height} is not 4:3 like the D400 colour modes")
    return Intrinsics(width, height, NOMINAL_FOCAL_PX_640 * scale, NOMINAL_FOCAL_PX_640 * scale,
                      (width - 1) / 2, (height - 1) / 2)


@dataclasses.dataclass(frozen=True, eq=False)
class TwinCameraSpec:
    """One twin camera: what it stands for and where it is (the wrist one in the tool frame, the external
    one in the base frame, optical-frame conventions of `hardware.cameras`)."""

    role: str
    intrinsics: Intrinsics
    extrinsics: RigidTransform
    fps: float = TWIN_FPS
    serial: str = ""

    def __post_init__(self):
        parents = {"wrist": "tool", "external": "base"}
        if self.role not in parents:
            raise ValueError(f"TwinCameraSpec.role must be 'wrist' or 'external', got {self.role!r}")
        if self.extrinsics.parent != parents[self.role]:
            raise ValueError(f"TwinCameraSpec.extrinsics of the {self.role} camera must have parent "
                             f"{parents[self.role]!r}, got {self.extrinsics.parent!r}")
        if self.intrinsics.distorted:
            raise ValueError(f"TwinCameraSpec.intrinsics of the {self.role} camera: the twin renders an undistorted "
                             f"pinhole, got model {self.intrinsics.model!r} with coefficients "
                             f"{list(self.intrinsics.coeffs)}")
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and 0 < self.fps <= 90):
            raise ValueError(f"TwinCameraSpec.fps must be in (0, 90], got {self.fps!r}")
        if not self.serial:
            object.__setattr__(self, "serial", f"twin-{self.role}")

    def info(self) -> CameraInfo:
        return CameraInfo(role=self.role, serial=self.serial, model=MODELS[self.role], width=self.intrinsics.width,
                          height=self.intrinsics.height, fps=float(self.fps), intrinsics=self.intrinsics,
                          depth_scale_m=DEPTH_SCALE_M, extrinsics=self.extrinsics,
                          extra={"renderer": "envs.camera (JAX ray caster)", "timestamp_domain": "loop"})


def _mount_extrinsics(mount, parent: str) -> RigidTransform:
    x, y = np.asarray(mount.xyaxes[:3]), np.asarray(mount.xyaxes[3:])
    rotation = np.stack([x, y, np.cross(x, y)], axis=1) @ _MJ_TO_OPTICAL
    return RigidTransform(rotation, np.asarray(mount.pos, float), parent, "camera_color_optical")


def nominal_specs(scene, *, width: int = 640, height: int = 480, fps: float = TWIN_FPS,
                  calibrations: Optional[Mapping] = None) -> dict:
    """role -> `TwinCameraSpec`: the scene's camera mounts (`envs.scene.camera_mounts`: the wrist bracket on
    the carrier, whose origin is the TCP; the overview stand in the world, which is the twin's base frame)
    with nominal D400 intrinsics, or, per role given in `calibrations` (role -> CameraCalibration), that
    calibration's intrinsics and extrinsics: the twin then sees from where the arm's cameras were found."""
    overview, wrist = camera_mounts(scene)
    specs = {"wrist": TwinCameraSpec("wrist", nominal_intrinsics(width, height), _mount_extrinsics(wrist, "tool"), fps),
             "external": TwinCameraSpec("external", nominal_intrinsics(width, height),
                                        _mount_extrinsics(overview, "base"), fps)}
    for role, calibration in (calibrations or {}).items():
        if role not in specs:
            raise ValueError(f"nominal_specs: calibrations has unknown role {role!r}")
        specs[role] = TwinCameraSpec(role, calibration.intrinsics, calibration.extrinsics, fps, calibration.serial)
    return specs


class TwinCamera:
    """A `hardware.cameras.Camera` whose frames the rig pushes (see the module docstring)."""

    def __init__(self, spec: TwinCameraSpec):
        self.spec = spec
        self._info = spec.info()
        self._lock = threading.Lock()
        self._latest: Optional[RGBDFrame] = None
        self._callbacks: list = []
        self._counts = {name: 0 for name in COUNTER_NAMES}
        self._sequence = 0
        self._running = False

    @property
    def role(self) -> str:
        return self.spec.role

    def start(self) -> None:
        self._running = True

    def stop(self) -> None:
        self._running = False

    def latest(self) -> Optional[RGBDFrame]:
        with self._lock:
            return self._latest

    def info(self) -> CameraInfo:
        return self._info

    def counters(self) -> dict:
        with self._lock:
            return dict(self._counts)

    def subscribe(self, callback) -> None:
        with self._lock:
            self._callbacks.append(callback)

    def unsubscribe(self, callback) -> None:
        with self._lock:
            self._callbacks = [c for c in self._callbacks if c != callback]

    def clear(self) -> None:
        """Forget the latest frame (a twin reset: the old scene is gone; its frame must not be used)."""
        with self._lock:
            self._latest = None

    def count(self, name: str, by: int = 1) -> None:
        with self._lock:
            self._counts[name] += by

    def deliver(self, color: np.ndarray, depth: np.ndarray, stamp_s: float, arrival_s: float) -> RGBDFrame:
        with self._lock:
            frame = RGBDFrame(role=self.spec.role, sequence=self._sequence, device_frame_number=self._sequence,
                              stamp_s=float(stamp_s), arrival_s=float(arrival_s), color=color, depth=depth,
                              depth_scale_m=DEPTH_SCALE_M, intrinsics=self.spec.intrinsics, timestamp_domain="loop")
            self._sequence += 1
            self._counts["frames"] += 1
            if arrival_s - stamp_s > FrameLimits().max_age_s:
                self._counts["stale"] += 1
            self._latest = frame
            callbacks = list(self._callbacks)
        for callback in callbacks:
            callback(frame)
        return frame


class TwinCameraRig:
    """Both cameras of one twin, rendered together from one snapshot of its physics (module docstring)."""

    def __init__(self, twin, specs: Mapping[str, TwinCameraSpec], *, latency_s: float = 0.03):
        if not specs:
            raise ValueError("TwinCameraRig needs at least one camera spec")
        rates = {spec.fps for spec in specs.values()}
        if len(rates) != 1:
            raise ValueError(f"TwinCameraRig: the cameras render together, so they need one rate, got {sorted(rates)}")
        if not (isinstance(latency_s, (int, float)) and math.isfinite(latency_s) and 0 <= latency_s < 1):
            raise ValueError(f"TwinCameraRig.latency_s must be in [0, 1) s, got {latency_s!r}")
        self.twin = twin
        self.specs = dict(specs)
        self.cameras = {role: TwinCamera(spec) for role, spec in self.specs.items()}
        self.period_s = 1.0 / rates.pop()
        self.latency_s = float(latency_s)
        self._render = None
        self._tables_for = None
        self._pending: list = []  # (deliver at, stamp, {role: (color, depth)}) in lock-step
        self._origin_s = 0.0
        self._captured = 0
        self._thread: Optional[threading.Thread] = None
        self._stopping = threading.Event()
        self.render_times_s: list = []
        self.reset()

    # --- rendering ----------------------------------------------------------------------------------------

    def _renderer(self):
        """The jitted renderer of every camera (built once; the scene's geometry arrays are its arguments,
        so a new task's model does not recompile it)."""
        if self._render is None:
            import jax
            import jax.numpy as jnp

            from envs.camera import CameraConfig, render

            model = self.twin.model
            types = tuple(int(t) for t in model.geom_type)
            skip = tuple(int(g) for g in np.flatnonzero(model.geom_group >= 3))
            configs = {}
            for role, spec in self.specs.items():
                k = spec.intrinsics
                configs[role] = CameraConfig(width=k.width, height=k.height, intrinsics=(k.fx, k.fy, k.ppx, k.ppy),
                                             near_m=0.005, far_m=3.0)

            def render_all(geometry, poses, cameras):
                out = {}
                for role, config in configs.items():
                    frame = render(config, camera_pos=cameras[role][0], camera_xmat=cameras[role][1],
                                   geom_types=types, geom_size=geometry["size"], geom_xpos=poses[0],
                                   geom_xmat=poses[1], geom_rgba=geometry["rgba"], geom_specular=geometry["specular"],
                                   geom_shininess=geometry["shininess"], skip_geoms=skip)
                    hit = frame.segmentation >= 0
                    raw = jnp.where(hit, jnp.round(frame.depth / DEPTH_SCALE_M), 0)
                    out[role] = (frame.rgb, jnp.clip(raw, 0, 65535).astype(jnp.uint16))
                return out

            self._render = jax.jit(render_all)
        return self._render

    def _geometry(self):
        """The twin model's geometry tables for the renderer (rebuilt when the twin compiled a new model)."""
        model = self.twin.model
        if self._tables_for is not model:
            import mujoco

            from envs.camera import MATERIAL_FINISH, SceneCameras

            cameras = SceneCameras.of(model, width=8, height=8)  # its colour and finish tables, not its views
            specular = np.asarray(cameras.geom_specular, np.float32)
            shininess = np.asarray(cameras.geom_shininess, np.float32)
            peg = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "peg")
            finish = MATERIAL_FINISH[MATERIALS[self.twin.task.material].name]
            specular[peg], shininess[peg] = finish
            self._tables = {"size": model.geom_size.astype(np.float32),
                            "rgba": np.asarray(cameras.geom_rgba(model.geom_rgba.astype(np.float32))),
                            "specular": specular, "shininess": shininess}
            self._tables_for = model
        return self._tables

    def snapshot(self):
        """(stamp, geom poses, camera poses) of the twin now, under its lock."""
        state = self.twin.kinematics()
        tcp_rotation = state["tip_xmat"]
        cameras = {}
        for role, spec in self.specs.items():
            rotation, translation = spec.extrinsics.rotation, spec.extrinsics.translation_m
            if spec.extrinsics.parent == "tool":
                rotation, translation = tcp_rotation @ rotation, state["tip_xpos"] + tcp_rotation @ translation
            cameras[role] = (np.asarray(translation, np.float32), np.asarray(rotation @ _MJ_TO_OPTICAL, np.float32))
        poses = (state["geom_xpos"].astype(np.float32), state["geom_xmat"].astype(np.float32))
        return state["stamp_s"], poses, cameras

    def render_snapshot(self, poses, cameras) -> dict:
        start = time.perf_counter()
        images = self._renderer()(self._geometry(), poses, cameras)
        images = {role: (np.asarray(color), np.asarray(depth)) for role, (color, depth) in images.items()}
        self.render_times_s.append(time.perf_counter() - start)
        return images

    # --- timing -------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """A new trial on the twin: forget every frame of the old scene; the next capture is now."""
        for camera in self.cameras.values():
            camera.clear()
        self._pending = []
        self._origin_s = self.twin.clock()
        self._captured = 0

    def poll(self) -> None:
        """Lock-step: capture the frame due by the twin's clock (from the state found now; captures missed by
        a late caller are counted as drops) and deliver those whose latency has passed."""
        now = self.twin.clock()
        due = self._origin_s + self._captured * self.period_s
        if due <= now + 1e-9:
            missed = int(math.floor((now - due) / self.period_s + 1e-9))
            if missed:
                for camera in self.cameras.values():
                    camera.count("drops", missed)
            self._captured += missed + 1
            stamp, poses, cameras = self.snapshot()
            self._pending.append((stamp + self.latency_s, stamp, self.render_snapshot(poses, cameras)))
        while self._pending and self._pending[0][0] <= now + 1e-9:
            deliver_at, stamp, images = self._pending.pop(0)
            for role, (color, depth) in images.items():
                self.cameras[role].deliver(color, depth, stamp, deliver_at)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start_realtime(self) -> None:
        """Capture at the rate on the twin's (monotonic) clock in a thread; deliver as rendering finishes."""
        if self.running:
            raise RuntimeError("TwinCameraRig.start_realtime: already running")
        self._renderer()
        self._stopping.clear()
        self._thread = threading.Thread(target=self._realtime_loop, name="twin-cameras", daemon=True)
        self._thread.start()

    def stop_realtime(self) -> None:
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join(timeout=5.0)
        self._thread = None

    def _realtime_loop(self) -> None:
        while not self._stopping.is_set():
            now = self.twin.clock()
            due = self._origin_s + self._captured * self.period_s
            if now < due:
                time.sleep(min(due - now, 0.005))
                continue
            missed = int(math.floor((now - due) / self.period_s))
            if missed:  # the renderer fell behind: those captures never happened
                for camera in self.cameras.values():
                    camera.count("drops", missed)
            self._captured += missed + 1
            stamp, poses, cameras = self.snapshot()
            images = self.render_snapshot(poses, cameras)
            arrival = self.twin.clock()
            for role, (color, depth) in images.items():
                self.cameras[role].deliver(color, depth, stamp, arrival)

    def close(self) -> None:
        self.stop_realtime()


def open_rig(twin, *, width: int = 640, height: int = 480, fps: float = TWIN_FPS, latency_s: float = 0.03,
             calibrations: Optional[Mapping] = None, roles: Sequence[str] = ("wrist", "external")) -> TwinCameraRig:
    """A rig of the twin's cameras (`nominal_specs`), only `roles`."""
    specs = nominal_specs(twin.scene, width=width, height=height, fps=fps, calibrations=calibrations)
    unknown = sorted(set(roles) - set(specs))
    if unknown:
        raise ValueError(f"open_rig: unknown camera role(s) {unknown}; known: {sorted(specs)}")
    return TwinCameraRig(twin, {role: specs[role] for role in roles}, latency_s=latency_s)
