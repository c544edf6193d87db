"""Rerun recordings of one insertion trial, written to an `.rrd` file without a viewer.

Owns `record_trial` (one trial's records -> one `.rrd` file), `RecordingOptions`, `RecordingSummary`,
the entity layout (`SIGNALS`, `geom_entity`, `body_entity`, ...) and the numpy steps it is built from:
`trial_length`, `joint_coordinates`, `body_poses` (C MuJoCo forward kinematics of recorded joint
coordinates) and `scene_boxes` (every geom of a C model as a box in its body's frame).

What the file holds, on two timelines (`sample`: the control sample k; `time`: its end time in s):

* `world/<body>/<geom>`: static `Boxes3D`, the instance's own geometry (clearance, chamfer, colours) in
  the body's frame, written once; `world/<geom>` for geoms of the world body (the table).
* `world/<body>`: a `Transform3D` per sample (the carrier and connector from the recorded pose, the ports
  from the fixture's scheduled motion), so the viewer moves static geometry instead of re-logging it.
* `world/contact_force`: the contact force on the connector at the tip, as an arrow per sample.
* camera frames at `camera_hz`, from the environment's own JAX camera (`envs.camera`, the frames a source
  sees, rendered on C MuJoCo's kinematics of the recorded poses; `renderer="jax"`, the default):
  `world/cameras/overview/image` and `.../depth` under a static pinhole placed where the MJCF camera is,
  and `cameras/wrist/image` and `.../depth` (the wrist camera rides on the carrier). With
  `renderer="mujoco"`, MuJoCo's offscreen GL renderer draws `camera_name` instead; without a GL context (no
  display, no EGL/OSMesa selected through `MUJOCO_GL`) those frames are skipped and `events/camera` says why.
* `signals/...`: one `Scalars` row per sample: the wrench fed to the shield, the applied schedule theta,
  tank energy, beta, the margin minimum, governor mode and event mask, stage, binding, acceptance,
  velocity scale, depth and lateral error (`SIGNALS` lists the paths).
* `events/governor`: a text entry wherever the governor mode changes; `trial/outcome`: the outcome.

Only the samples the trial actually took are written (up to and including the first `done`; a scanned
rollout repeats the frozen state after that). It must not spawn a viewer, use rerun's global recording,
or change the simulation: it reads records, and rebuilds body transforms with C MuJoCo kinematics.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import uuid
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import mujoco
import numpy as np
import rerun as rr

from envs.camera import SceneCameras, part_finish, render_views
from envs.insertion import Failure, InsertionEnv, Outcome, SampleRecord, c_model_with_params
from envs.scene import HOME_TIP_HEIGHT_M
from envs.tasks import TaskParams
from paco_jax.config import GovernorEvent, GovernorMode

AXES = ("x", "y", "z", "rx", "ry", "rz")
WRENCH_AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
SAMPLE_TIMELINE = "sample"
TIME_TIMELINE = "time"
FORCE_ARROW_M_PER_N = 0.002  # arrow length per newton of contact force (a 5 N push is a 1 cm arrow)


def _signal_paths() -> tuple:
    wrench = [f"signals/wrench/{name}" for name in WRENCH_AXES]
    theta = [f"signals/theta/{part}/{axis}" for part in ("mass", "damping", "stiffness") for axis in AXES]
    scalars = [f"signals/{name}" for name in ("tank_energy", "beta", "margin_min", "governor_mode",
                                              "governor_events", "stage", "binding", "accepted",
                                              "velocity_scale", "depth", "lateral_error")]
    return tuple(wrench + theta + scalars)


SIGNALS = _signal_paths()  # every per-sample scalar series, one row per logged sample
FORCE_ENTITY = "world/contact_force"
GOVERNOR_EVENTS_ENTITY = "events/governor"
CAMERA_EVENTS_ENTITY = "events/camera"
OUTCOME_ENTITY = "trial/outcome"


@dataclasses.dataclass(frozen=True)
class RecordingOptions:
    """What `record_trial` writes besides the always-present geometry, transforms and signals."""

    camera: bool = True  # write camera frames
    renderer: str = "jax"  # "jax": envs.camera, both views; "mujoco": MuJoCo's GL renderer (skipped without GL)
    camera_name: str = "overview"
    camera_hz: float = 10.0
    width: int = 320  # pixels; at most the model's offscreen buffer (640 x 480)
    height: int = 240
    application_id: str = "paco_jax_insertion"

    def __post_init__(self):
        def fail(field, limit, value):
            raise ValueError(f"RecordingOptions.{field} must be {limit}, got {value!r}")

        if not (isinstance(self.camera_hz, (int, float)) and 0 < self.camera_hz < float("inf")):
            fail("camera_hz", "a finite number > 0", self.camera_hz)
        for name in ("width", "height"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                fail(name, "an integer >= 1", getattr(self, name))
        if not self.application_id:
            fail("application_id", "a non-empty string", self.application_id)
        if self.renderer not in ("jax", "mujoco"):
            fail("renderer", "'jax' or 'mujoco'", self.renderer)


class RecordingSummary(NamedTuple):
    path: Path
    num_samples: int  # rows of every time series and body transform
    camera_frames: int  # images written (0 when skipped)
    camera_skipped: str | None  # why no frames were rendered (None: rendered, or camera off)
    entities: tuple  # every entity path written


class SceneBox(NamedTuple):
    """One geom of a C model as a box in its body's frame."""

    geom: int
    body: int
    name: str
    center: np.ndarray  # (3,) m, body frame
    half_size: np.ndarray  # (3,) m
    quaternion_xyzw: np.ndarray  # (4,) body frame
    rgba: np.ndarray  # (4,) uint8


# ------------------------------------------------------------------------------------------- numpy steps


def _numpy_tree(tree):
    return jax.tree.map(np.asarray, tree)


def trial_length(done) -> int:
    """Samples the trial took: up to and including the first `done`, or all of them if none is done."""
    done = np.asarray(done, bool)
    if done.ndim != 1 or done.size == 0:
        raise ValueError(f"records.done must have shape (num_samples,) with num_samples >= 1, got {done.shape}")
    finished = np.flatnonzero(done)
    return int(finished[0]) + 1 if finished.size else int(done.size)


def joint_coordinates(pose) -> np.ndarray:
    """The carrier's joint coordinates from recorded tip poses (N, 6): the slides are the tip's displacement
    from its home point, the hinges the small-angle rotation as recorded (`InsertionEnv.tip_pose` inverted)."""
    pose = np.asarray(pose, float)
    if pose.ndim != 2 or pose.shape[1] != 6:
        raise ValueError(f"pose must have shape (num_samples, 6), got {pose.shape}")
    return pose - np.array([0.0, 0.0, HOME_TIP_HEIGHT_M, 0.0, 0.0, 0.0])


def body_poses(model: mujoco.MjModel, joint_qpos, mocap_pos):
    """World transforms of every body at every sample: `(positions (N, B, 3), quaternions xyzw (N, B, 4))`.

    `joint_qpos` (N, 6) are the carrier's joint coordinates, `mocap_pos` (N, nmocap, 3) the ports' mouth
    positions; everything else stays at the model's reference configuration. Kinematics only, no dynamics.
    """
    joint_qpos = np.asarray(joint_qpos, float)
    mocap_pos = np.asarray(mocap_pos, float)
    n = joint_qpos.shape[0]
    if joint_qpos.shape != (n, 6) or model.nq < 6:
        raise ValueError(f"joint_qpos must have shape (num_samples, 6) for a model with nq >= 6, "
                         f"got {joint_qpos.shape} and nq = {model.nq}")
    if mocap_pos.shape != (n, model.nmocap, 3):
        raise ValueError(f"mocap_pos must have shape ({n}, nmocap = {model.nmocap}, 3), got {mocap_pos.shape}")
    data = mujoco.MjData(model)
    positions = np.empty((n, model.nbody, 3))
    quaternions = np.empty((n, model.nbody, 4))
    for k in range(n):
        data.qpos[:] = model.qpos0
        data.qpos[:6] = joint_qpos[k]
        data.mocap_pos[:] = mocap_pos[k]
        mujoco.mj_kinematics(model, data)
        positions[k] = data.xpos
        quaternions[k] = np.roll(data.xquat, -1, axis=1)  # MuJoCo w, x, y, z -> rerun x, y, z, w
    return positions, quaternions


def _to_rgba8(rgba) -> np.ndarray:
    return np.clip(np.round(np.asarray(rgba, float) * 255), 0, 255).astype(np.uint8)


def scene_boxes(model: mujoco.MjModel, *, plane_half_thickness_m: float = 1e-4) -> list:
    """Every geom as a box in its body's frame. Planes become thin boxes whose top face is the plane;
    the scene generator makes nothing else (MJX's collision table), so any other type is refused."""
    boxes = []
    for g in range(model.ngeom):
        kind = int(model.geom_type[g])
        size = np.array(model.geom_size[g], float)
        center = np.array(model.geom_pos[g], float)
        quat_xyzw = np.roll(np.array(model.geom_quat[g], float), -1)
        if kind == mujoco.mjtGeom.mjGEOM_PLANE:
            rotation = np.zeros(9)
            mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
            center = center - plane_half_thickness_m * rotation.reshape(3, 3)[:, 2]
            size = np.array([size[0], size[1], plane_half_thickness_m])
        elif kind != mujoco.mjtGeom.mjGEOM_BOX:
            raise ValueError(f"geom {g} ({model.geom(g).name!r}) has type {mujoco.mjtGeom(kind).name}; "
                             "the recording draws only box and plane geoms")
        material = int(model.geom_matid[g])
        rgba = model.mat_rgba[material] if material >= 0 else model.geom_rgba[g]
        boxes.append(SceneBox(geom=g, body=int(model.geom_bodyid[g]), name=model.geom(g).name or f"geom{g}",
                              center=center, half_size=size, quaternion_xyzw=quat_xyzw, rgba=_to_rgba8(rgba)))
    return boxes


def body_entity(model: mujoco.MjModel, body: int) -> str:
    """`world` for the world body, `world/<name>` for the others."""
    return "world" if body == 0 else f"world/{model.body(body).name or f'body{body}'}"


def geom_entity(model: mujoco.MjModel, box: SceneBox) -> str:
    return f"{body_entity(model, box.body)}/{box.name}"


def _signal_columns(records: SampleRecord) -> dict:
    """Entity path -> (N,) float64 values, for every path in `SIGNALS`."""
    shield = records.shield
    columns = {f"signals/wrench/{name}": records.wrench[:, i] for i, name in enumerate(WRENCH_AXES)}
    for part in ("mass", "damping", "stiffness"):
        values = getattr(shield.theta, part)
        columns.update({f"signals/theta/{part}/{axis}": values[:, i] for i, axis in enumerate(AXES)})
    columns.update({
        "signals/tank_energy": shield.tank_energy, "signals/beta": shield.beta,
        "signals/margin_min": shield.margin_min, "signals/governor_mode": shield.governor_mode,
        "signals/governor_events": shield.governor_events, "signals/stage": shield.stage,
        "signals/binding": shield.binding, "signals/accepted": shield.accepted,
        "signals/velocity_scale": shield.velocity_scale, "signals/depth": records.depth,
        "signals/lateral_error": records.lateral_error,
    })
    return {path: np.asarray(columns[path], np.float64) for path in SIGNALS}


def _event_names(mask: int) -> str:
    names = [flag.name for flag in GovernorEvent if flag.value and mask & flag.value]
    return "|".join(names) if names else "none"


def governor_changes(mode, events):
    """(sample indices, texts, levels) for the first sample and every sample where the governor mode changes."""
    mode = np.asarray(mode, np.int64)
    events = np.asarray(events, np.int64)
    changed = np.flatnonzero(np.concatenate([[True], mode[1:] != mode[:-1]]))
    level_of = {GovernorMode.SAFE: rr.TextLogLevel.INFO, GovernorMode.STOP: rr.TextLogLevel.ERROR}
    texts = [f"governor {GovernorMode(int(mode[k])).name} (events: {_event_names(int(events[k]))})" for k in changed]
    levels = [level_of.get(GovernorMode(int(mode[k])), rr.TextLogLevel.WARN) for k in changed]
    return changed, texts, levels


def outcome_markdown(outcome: Outcome) -> str:
    values = _numpy_tree(outcome)
    lines = ["| field | value |", "|---|---|"]
    for field, value in zip(Outcome._fields, values):
        value = value.item()
        if field == "failure":
            value = Failure(int(value)).name
        elif field == "governor_events":
            value = _event_names(int(value))
        lines.append(f"| {field} | {value} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- camera


# MuJoCo 4.0.1 aborts the whole process (a C++ static-initialisation guard) when a GL context is made again
# after a failed `mjr_makeContext`, so a factory that failed once in this process is not called again.
_FAILED_FACTORIES: dict = {}


def gl_unavailable_reason(environ=None, platform: str | None = None) -> str | None:
    """Why MuJoCo's default (GLFW) renderer cannot work here without trying it, or None if it may.

    On Linux GLFW needs an X11 or Wayland display; headless rendering needs `MUJOCO_GL=egl` or `osmesa`,
    which MuJoCo reads at import, so it is the caller's choice and never set here.
    """
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    backend = environ.get("MUJOCO_GL", "glfw").lower()
    if platform.startswith("linux") and backend == "glfw" and not (environ.get("DISPLAY") or
                                                                   environ.get("WAYLAND_DISPLAY")):
        return "no display for GLFW (DISPLAY and WAYLAND_DISPLAY unset) and MUJOCO_GL is not egl or osmesa"
    return None


def open_renderer(model: mujoco.MjModel, width: int, height: int, factory: Callable = mujoco.Renderer):
    """`(renderer, None)`, or `(None, reason)` where no GL context can be made. GLFW's warnings on the way
    to a failure go into the reason; a factory that failed once is not tried again in this process."""
    if factory in _FAILED_FACTORIES:
        return None, _FAILED_FACTORIES[factory]
    if factory is mujoco.Renderer and (reason := gl_unavailable_reason()) is not None:
        return None, reason
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            return factory(model, height=height, width=width), None
        except Exception as error:  # MuJoCo raises FatalError, GLFW/PyOpenGL their own types
            notes = list(dict.fromkeys(str(w.message) for w in caught))
            reason = f"{type(error).__name__}: {error}".strip() + (f" ({'; '.join(notes)})" if notes else "")
            _FAILED_FACTORIES[factory] = reason
            return None, reason


def _camera_frame_indices(num_samples: int, control_dt_s: float, camera_hz: float) -> np.ndarray:
    every = max(1, round(1.0 / (camera_hz * control_dt_s)))
    return np.arange(0, num_samples, every)


def _pinhole_of(model: mujoco.MjModel, camera: int, width: int, height: int) -> rr.Pinhole:
    """MuJoCo's camera looks along its -z with +y up: rerun's RUB convention; fovy is vertical."""
    focal = (height / 2) / np.tan(np.deg2rad(float(model.cam_fovy[camera])) / 2)
    return rr.Pinhole(focal_length=float(focal), width=width, height=height, camera_xyz=rr.ViewCoordinates.RUB)


# -------------------------------------------------------------------------------------------- recording


def _validate_single(params: TaskParams, records: SampleRecord):
    if np.ndim(params.port_pos) != 2:
        raise ValueError(f"params must be one instance (port_pos of shape (P, 3)), got port_pos of shape "
                         f"{np.shape(params.port_pos)}; slice a batch with jax.tree.map(lambda a: a[i], params)")
    if np.ndim(records.pose) != 2 or np.shape(records.pose)[1] != 6:
        raise ValueError(f"records must be one trial (pose of shape (num_samples, 6)), got pose of shape "
                         f"{np.shape(records.pose)}")


def record_trial(path, env: InsertionEnv, params: TaskParams, records: SampleRecord, outcome: Outcome | None = None,
                 *, options: RecordingOptions = RecordingOptions(), recording_id: str | None = None,
                 renderer_factory: Callable = mujoco.Renderer) -> RecordingSummary:
    """Write one trial (`envs.rollout.rollout(env, params, key, source)`'s records and outcome) to the `.rrd` file `path`.

    `renderer_factory(model, height=, width=)` makes the offscreen renderer (`mujoco.Renderer`; a parameter
    so that a caller can bring another one, and a test a failing one). Returns what was written. The wrench
    arrow and the `signals/wrench/*` series at sample k are the wrench the shield read at k.
    """
    _validate_single(params, records)
    path = Path(path)
    if path.suffix != ".rrd" or not path.parent.is_dir():
        raise ValueError(f"path must be a .rrd file in an existing folder, got {str(path)!r}")
    records = _numpy_tree(records)
    n = trial_length(records.done)
    records = jax.tree.map(lambda a: a[:n], records)
    dt = env.config.control_dt_s
    times_s = (np.arange(n) + 1) * dt  # a record is written at the end of its sample's interval

    model = c_model_with_params(env, params)
    time_dtype = np.asarray(params.port_pos).dtype
    # Every port slot, then the collider (invisible) on the port it stood on in each sample
    ports = np.asarray(jax.vmap(lambda t, active: env.mocap_positions(params, t, active))(
        times_s.astype(time_dtype), np.asarray(records.active_port, np.int32)))
    qpos = joint_coordinates(records.pose)
    positions, quaternions = body_poses(model, qpos, ports)

    rec = rr.RecordingStream(options.application_id, recording_id=recording_id or str(uuid.uuid4()))
    entities = []
    try:
        rec.save(path)
        sample_index = rr.TimeColumn(SAMPLE_TIMELINE, sequence=np.arange(n))
        time_index = rr.TimeColumn(TIME_TIMELINE, duration=times_s)
        indexes = [sample_index, time_index]

        def log_static(entity, *archetypes):
            rec.log(entity, *archetypes, static=True, strict=True)
            entities.append(entity)

        log_static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        for box in scene_boxes(model):
            log_static(geom_entity(model, box),
                       rr.Boxes3D(half_sizes=[box.half_size], centers=[box.center],
                                  quaternions=[rr.Quaternion(xyzw=box.quaternion_xyzw)], colors=[box.rgba],
                                  fill_mode=rr.components.FillMode.Solid))
        for body in range(1, model.nbody):
            entity = body_entity(model, body)
            rec.send_columns(entity, indexes=indexes, strict=True,
                             columns=rr.Transform3D.columns(translation=positions[:, body],
                                                            quaternion=quaternions[:, body]))
            entities.append(entity)

        # The arrow starts at the tip: the recorded pose's position (the carrier's origin).
        rec.send_columns(FORCE_ENTITY, indexes=indexes, strict=True,
                         columns=rr.Arrows3D.columns(origins=records.pose[:, :3],
                                                     vectors=records.wrench[:, :3] * FORCE_ARROW_M_PER_N))
        entities.append(FORCE_ENTITY)

        for entity, values in _signal_columns(records).items():
            log_static(entity, rr.SeriesLines(names=entity.removeprefix("signals/")))
            rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values), strict=True)

        changed, texts, levels = governor_changes(records.shield.governor_mode, records.shield.governor_events)
        rec.send_columns(GOVERNOR_EVENTS_ENTITY, strict=True,
                         indexes=[rr.TimeColumn(SAMPLE_TIMELINE, sequence=changed),
                                  rr.TimeColumn(TIME_TIMELINE, duration=times_s[changed])],
                         columns=rr.TextLog.columns(text=texts, level=levels))
        entities.append(GOVERNOR_EVENTS_ENTITY)

        if outcome is not None:
            log_static(OUTCOME_ENTITY, rr.TextDocument(outcome_markdown(outcome), media_type=rr.MediaType.MARKDOWN))

        frames, skipped = 0, None
        if options.camera and options.renderer == "jax":
            frames = _record_jax_cameras(rec, model, params, qpos, ports, times_s, dt, options, entities)
        elif options.camera:
            frames, skipped = _record_camera(rec, model, qpos, ports, times_s, dt, options, renderer_factory,
                                             entities)
        rec.flush()
    finally:
        rec.disconnect()
    return RecordingSummary(path=path, num_samples=n, camera_frames=frames, camera_skipped=skipped,
                            entities=tuple(dict.fromkeys(entities)))


class _Geometry(NamedTuple):  # what envs.camera reads of a model, from a C model
    geom_size: np.ndarray
    geom_rgba: np.ndarray


class _Poses(NamedTuple):  # what envs.camera reads of a data, from C MuJoCo's kinematics
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    cam_xpos: np.ndarray
    cam_xmat: np.ndarray


def _record_jax_cameras(rec, model, params, qpos, ports, times_s, dt, options: RecordingOptions, entities) -> int:
    """Both views from `envs.camera` at `camera_hz` (the part's finish by its material); returns the ticks
    written."""
    cameras = SceneCameras.of(model, width=options.width, height=options.height)
    peg = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "peg")
    specular, shininess = part_finish(cameras, [peg], int(np.asarray(params.material)))
    geometry = _Geometry(model.geom_size.astype(np.float32), model.geom_rgba.astype(np.float32))
    render = jax.jit(lambda poses: render_views(cameras, geometry, poses, geom_specular=specular,
                                                geom_shininess=shininess))
    overview = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "overview")
    data = mujoco.MjData(model)
    ticks = 0
    for k in _camera_frame_indices(len(times_s), dt, options.camera_hz):
        data.qpos[:] = model.qpos0
        data.qpos[:6] = qpos[k]
        data.mocap_pos[:] = ports[k]
        mujoco.mj_forward(model, data)
        poses = _Poses(data.geom_xpos.astype(np.float32), data.geom_xmat.reshape(-1, 3, 3).astype(np.float32),
                       data.cam_xpos.astype(np.float32), data.cam_xmat.reshape(-1, 3, 3).astype(np.float32))
        views = render(poses)
        if ticks == 0:  # the overview camera is fixed in the world: place it once
            base = "world/cameras/overview"
            rec.log(base, rr.Transform3D(translation=data.cam_xpos[overview],
                                         mat3x3=data.cam_xmat[overview].reshape(3, 3)), static=True, strict=True)
            rec.log(base, _pinhole_of(model, overview, options.width, options.height), static=True, strict=True)
            entities.append(base)
        rec.set_time(SAMPLE_TIMELINE, sequence=int(k))
        rec.set_time(TIME_TIMELINE, duration=float(times_s[k]))
        for name, base in (("overview", "world/cameras/overview"), ("wrist", "cameras/wrist")):
            frame = getattr(views, name)
            rec.log(f"{base}/image", rr.Image(np.asarray(frame.rgb)), strict=True)
            rec.log(f"{base}/depth", rr.DepthImage(np.asarray(frame.depth), meter=1.0), strict=True)
        ticks += 1
    for base in ("world/cameras/overview", "cameras/wrist"):
        entities.extend([f"{base}/image", f"{base}/depth"])
    return ticks


def _record_camera(rec, model, qpos, ports, times_s, dt, options: RecordingOptions, renderer_factory, entities):
    """Render frames at `camera_hz`; returns (frames written, reason skipped or None)."""
    camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, options.camera_name)
    if camera < 0:
        raise ValueError(f"RecordingOptions.camera_name must name a camera of the scene, got {options.camera_name!r}")

    limit = (model.vis.global_.offwidth, model.vis.global_.offheight)
    if options.width > limit[0] or options.height > limit[1]:
        raise ValueError(f"RecordingOptions.width x height must be within the scene's offscreen buffer "
                         f"{limit[0]} x {limit[1]}, got {options.width} x {options.height}")
    renderer, reason = open_renderer(model, options.width, options.height, renderer_factory)
    if renderer is None:
        rec.set_time(SAMPLE_TIMELINE, sequence=0)
        rec.set_time(TIME_TIMELINE, duration=float(times_s[0]))
        rec.log(CAMERA_EVENTS_ENTITY, rr.TextLog(f"camera skipped: {reason}", level=rr.TextLogLevel.WARN),
                strict=True)
        entities.append(CAMERA_EVENTS_ENTITY)
        return 0, reason

    base = f"world/cameras/{options.camera_name}"
    data = mujoco.MjData(model)
    frames = 0
    try:
        for k in _camera_frame_indices(len(times_s), dt, options.camera_hz):
            data.qpos[:] = model.qpos0
            data.qpos[:6] = qpos[k]
            data.mocap_pos[:] = ports[k]
            mujoco.mj_forward(model, data)
            if frames == 0:  # the camera is fixed in the world: place it once
                rotation = data.cam_xmat[camera].reshape(3, 3)
                rec.log(base, rr.Transform3D(translation=data.cam_xpos[camera], mat3x3=rotation), static=True,
                        strict=True)
                rec.log(base, _pinhole_of(model, camera, options.width, options.height), static=True, strict=True)
                entities.append(base)
            renderer.update_scene(data, camera=camera)
            rec.set_time(SAMPLE_TIMELINE, sequence=int(k))
            rec.set_time(TIME_TIMELINE, duration=float(times_s[k]))
            rec.log(f"{base}/image", rr.Image(renderer.render()), strict=True)
            frames += 1
    finally:
        renderer.close()
    entities.append(f"{base}/image")
    return frames, None
