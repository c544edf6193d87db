"""The learned proposal model on what a robot senses: camera frames, instruction text, wrench, pose, layout.

Owns the adapter from a robot `paco_jax.observation.Observation` (numpy values, as `hardware.loop` builds
them and `hardware.wire` decodes them on a proposal server) to exactly the model inputs the simulator's rows
held (`data.input_spec`, batch of one; `source.inputs_from_observation` is the simulator's side), the refusal
of bad input (`InputRefused`), and `RobotVLA`, the committed checkpoint run with torch on the CPU over a
batch of such observations, answering each with a proposal reply (`hardware.sources.proposal_from_reply`'s
keys) or an abstention. Torch and numpy; it imports nothing of `hardware/` (the package order), so the
frames are read by their fields: `color` (H, W, 3) uint8, `depth` (H, W) uint16 raw, `depth_scale_m`,
`stamp_s` (the robot's loop clock), `intrinsics` (`fx`, `fy`, `ppx`, `ppy`, `width`, `height`, `distorted`),
which is what `hardware.wire.CameraFrame` carries. `experiments.vla_serve` registers it as the served source
"paco-vla".

What the model was trained on, and how a camera frame becomes it (per view; `VIEW_ROLES`: the model's
`overview` is the robot's `external` D415, its `wrist` the D435i):

* The simulator rendered each view with one ray through each pixel centre of a 32 x 32 pinhole with the
  view's vertical field of view (square pixels, principal point at the centre), at the camera mount the
  checkpoint records (`geometry.CameraGeometry`), depth along the optical axis in m with the far plane (2 m,
  `envs.camera.CameraConfig().far_m`) where nothing was hit. A RealSense frame is a finer pinhole (the twin's
  D400 nominal: 42.6 deg vertical at 615 px / 640). For a camera mounted where the model's was (same optical
  centre, same axes: `experiments.vla_serve mounts` writes those poses for the twin; on the arm it is where
  the camera must be bolted), each model pixel's ray meets the frame's image plane at a known point, so the
  view is resampled by taking, for every model pixel, the frame's pixel nearest to where that ray lands
  (point sampling, as the ray caster samples; no filtering, which would blur what the model never saw
  blurred). Colour is taken as it is; depth is raw x scale, with "no depth" (0) and anything beyond the far
  plane put at the far plane. A frame whose field of view does not cover the model's view, or whose
  intrinsics are distorted, is refused (resampling it would need an undistortion this adapter does not do).
* The nominal layout: the model has 6 slots. The robot's believed ports (P <= 6, all present) are slots
  0..P-1; the empty slots stand where the families' scene puts its empty slots (`envs.scene.SceneConfig(
  num_ports=6).default_port_positions()`, as every training row had them), not at the origin: zeros would put
  an absent slot on the robot's port, a slot token the model never saw.
* The pose: the model reads the tip pose as the simulator's carrier joints (position, then the hinge angles
  of R = Rx Ry Rz); the robot's observation carries a rotation vector, converted exactly.
* The instruction: its text (sent with the request) is tokenised with `envs.language.tokenize` and embedded
  with the frozen all-MiniLM-L6-v2 (`proposals.sentence_embeddings`), as the data were; the observation's own
  `instruction_tokens` / `instruction_embedding`, if any, are not trusted.
* The wrench, stage, binding and `goal_reached` go in as they are; `frames_age_s` is the loop time of the
  request minus the oldest frame's stamp (this checkpoint does not read it: `use_frames_age` is off).

Refusals (`InputRefused.code`), each an abstention: the reply is a proposal with `binding_valid` False and
binding -1, which the shield's gate rejects (BINDING), so the shield holds and recovers as for any rejected
proposal; never a command from bad input. No frames or not both views (`missing_frames`), a view that is
not a camera frame with depth and intrinsics (`not_camera_frame`), a colour or depth image not of its
intrinsics' size (`malformed_frame`), a distorted pinhole (`distorted`), a field of view that does not cover
the model's (`field_of_view`), a non-finite stamp or a stamp that disagrees with `frames_time_s`
(`bad_stamp`), frames older than `MAX_FRAME_AGE_S` at the request's loop time (`stale`) or from its future
(`future`), views captured more than `MAX_VIEW_SKEW_S` apart (`skew`), a non-finite wrench, pose, believed
port, time or depth scale (`nonfinite`), more ports than slots or a malformed layout (`layout`), no
instruction text (`no_instruction`). The limits are `hardware.cameras.FrameLimits`' (the vision client
already refused such frames on the robot; the server checks again, it trusts no request).

Not privileged: `RobotVLA` never reads `Observation.truth` (it replaces it by None before anything else; a
test hands it a truth that raises on any access), and the registry marks it as not an oracle, so the wire
refuses any request that carries the truth.
"""

from __future__ import annotations

import collections
import json
import math
import threading
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
import torch

from envs import language
from envs.camera import CameraConfig
from envs.scene import SceneConfig
from paco_jax.config import ShieldConfig
from paco_jax.constants import ORACLE_SCHEDULES, REGIME_SCHEDULES, TASK_REGIMES, Stage
from paco_jax.observation import Observation
from paco_jax.types import Schedule
from proposals.fixed_admittance import validate_schedule
from proposals.sentence_embeddings import SentenceEmbeddings
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, load_weights, missing_checkpoint_error
from proposals.vla.config import CAMERAS, NUM_REGIMES, NUM_SLOTS, TOKEN_LENGTH, VLAConfig
from proposals.vla.geometry import CameraGeometry, PinholeCamera, geometry_from_dict, pixel_offsets, slot_pixels
from proposals.vla.model import ProposalModel

VIEW_ROLES = {"overview": "external", "wrist": "wrist"}  # model view -> robot camera role
MAX_FRAME_AGE_S = 0.10  # hardware.cameras.FrameLimits().max_age_s
MAX_FUTURE_S = 0.005  # FrameLimits().future_tolerance_s
MAX_VIEW_SKEW_S = 0.05  # FrameLimits().max_view_skew_s
FAR_M = CameraConfig().far_m  # the simulator's far plane: depth where nothing was hit
EMPTY_SLOTS = SceneConfig(num_ports=NUM_SLOTS).default_port_positions()  # envs.families.FAMILY_SCENE's slots
STAMP_TOLERANCE_S = 1e-6
REFUSAL_CODES = ("missing_frames", "not_camera_frame", "malformed_frame", "distorted", "field_of_view", "bad_stamp",
                 "stale", "future", "skew", "nonfinite", "layout", "no_instruction")


class InputRefused(ValueError):
    """An observation the model must not propose from: `code` (one of `REFUSAL_CODES`) and why."""

    def __init__(self, code: str, message: str):
        assert code in REFUSAL_CODES, code
        super().__init__(f"{code}: {message}")
        self.code = code


# ------------------------------------------------------------------------------------------ views

def sample_points(intrinsics, camera: PinholeCamera) -> tuple:
    """(rows, cols) int arrays (h, w): the frame pixel nearest to where each model pixel's ray (through its
    centre) meets the frame's image plane, for a frame of pinhole `intrinsics` whose optical frame is the
    model camera's (x right, y down, z forward = MuJoCo's x, -y, -z). Raises InputRefused (`field_of_view`)
    if a model pixel falls outside the frame."""
    offsets = pixel_offsets(camera)  # (h, w, 2): ray (u, v, -1) in the MuJoCo camera frame
    cols = np.rint(intrinsics.fx * offsets[..., 0] + intrinsics.ppx).astype(np.int64)
    rows = np.rint(-intrinsics.fy * offsets[..., 1] + intrinsics.ppy).astype(np.int64)
    inside = (cols >= 0) & (cols < intrinsics.width) & (rows >= 0) & (rows < intrinsics.height)
    if not inside.all():
        raise InputRefused("field_of_view", f"a {intrinsics.width} x {intrinsics.height} frame (fx {intrinsics.fx:.1f}, "
                           f"fy {intrinsics.fy:.1f} px) does not cover the model's {camera.fovy_deg:g} deg "
                           f"{camera.height} x {camera.width} view ({int((~inside).sum())} model pixels outside)")
    return rows, cols


def _frame_key(intrinsics) -> tuple:
    return (intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy)


class ViewResampler:
    """The model view of a camera frame (see the module docstring), its sample points cached per intrinsics."""

    def __init__(self, camera: PinholeCamera, far_m: float = FAR_M):
        self.camera, self.far_m = camera, float(far_m)
        self._points: dict = {}
        self._lock = threading.Lock()

    def points(self, intrinsics) -> tuple:
        key = _frame_key(intrinsics)
        with self._lock:
            if key not in self._points:
                self._points[key] = sample_points(intrinsics, self.camera)
            return self._points[key]

    def __call__(self, frame, view: str) -> tuple:
        """(rgb (h, w, 3) uint8, depth (h, w) float32 m) of `frame`; raises InputRefused naming the view."""
        for field in ("color", "depth", "depth_scale_m", "intrinsics"):
            if not hasattr(frame, field):
                raise InputRefused("not_camera_frame", f"the {view} view ({VIEW_ROLES[view]} camera) is a "
                                   f"{type(frame).__name__} without {field!r}: the model needs the colour image, "
                                   "its aligned depth and the camera's intrinsics")
        intrinsics, color, depth = frame.intrinsics, frame.color, frame.depth
        if depth is None:
            raise InputRefused("not_camera_frame", f"the {view} view has no depth image (the model reads RGB-D)")
        size = (intrinsics.height, intrinsics.width)
        if not (isinstance(color, np.ndarray) and color.dtype == np.uint8 and color.shape == size + (3,)):
            raise InputRefused("malformed_frame", f"the {view} view's colour image must be uint8 {size + (3,)}, got "
                               f"{getattr(color, 'dtype', type(color).__name__)} {getattr(color, 'shape', '')}")
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.uint16 and depth.shape == size):
            raise InputRefused("malformed_frame", f"the {view} view's depth must be uint16 {size} (aligned to the "
                               f"colour image), got {getattr(depth, 'dtype', '?')} {getattr(depth, 'shape', '')}")
        scale = frame.depth_scale_m
        if not (isinstance(scale, (int, float, np.floating)) and math.isfinite(scale) and scale > 0):
            raise InputRefused("nonfinite", f"the {view} view's depth scale must be a finite number > 0, got {scale!r}")
        if intrinsics.distorted:
            raise InputRefused("distorted", f"the {view} view's intrinsics are distorted ({intrinsics.model}); this "
                               "adapter resamples an undistorted pinhole only")
        rows, cols = self.points(intrinsics)
        rgb = np.ascontiguousarray(color[rows, cols])
        metres = depth[rows, cols].astype(np.float32) * np.float32(scale)
        metres = np.where((metres <= 0) | (metres > self.far_m), np.float32(self.far_m), metres).astype(np.float32)
        return rgb, metres


# ------------------------------------------------------------------------------------------ observation -> inputs

def xyz_euler(rotation_vector) -> np.ndarray:
    """(a, b, c) with R = Rx(a) Ry(b) Rz(c) of a rotation vector (b in [-pi/2, pi/2]): the carrier's hinges."""
    vector = np.asarray(rotation_vector, np.float64)
    angle = float(np.linalg.norm(vector))
    if angle < 1e-12:
        r = np.eye(3)
    else:
        k = vector / angle
        cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        r = np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross
    b = math.asin(float(np.clip(r[0, 2], -1.0, 1.0)))
    if math.hypot(r[0, 0], r[0, 1]) < 1e-9:
        return np.array([math.atan2(r[2, 1], r[1, 1]), b, 0.0])
    return np.array([math.atan2(-r[1, 2], r[2, 2]), b, math.atan2(-r[0, 1], r[0, 0])])


def _finite(name: str, value, shape=None) -> np.ndarray:
    try:
        array = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InputRefused("nonfinite", f"{name} must be numbers, got {value!r}") from None
    if shape is not None and array.shape != shape:
        raise InputRefused("layout" if name.startswith("believed") else "nonfinite",
                           f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputRefused("nonfinite", f"{name} must be finite, got {np.round(array, 6).tolist()}")
    return array


def _integer(name: str, value) -> int:
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in "iu":
        raise InputRefused("nonfinite", f"{name} must be an integer, got {value!r}")
    return int(array)


def check_frames(obs: Observation) -> dict:
    """view -> frame of an observation, its stamps judged (see the module docstring); also the frames' age at
    the request's loop time, under the key "age_s"."""
    frames = obs.frames
    if not isinstance(frames, Mapping) or any(role not in frames for role in VIEW_ROLES.values()):
        have = sorted(frames) if isinstance(frames, Mapping) else type(frames).__name__
        raise InputRefused("missing_frames", f"needs the {' and '.join(VIEW_ROLES.values())} camera frames, got {have}")
    views = {view: frames[role] for view, role in VIEW_ROLES.items()}
    stamps = {}
    for view, frame in views.items():
        stamp = getattr(frame, "stamp_s", None)
        if not (isinstance(stamp, (int, float, np.floating)) and math.isfinite(stamp)):
            raise InputRefused("bad_stamp" if hasattr(frame, "stamp_s") else "not_camera_frame",
                               f"the {view} view ({VIEW_ROLES[view]} camera) has no finite capture stamp: {stamp!r}")
        stamps[view] = float(stamp)
    oldest = min(stamps.values())
    skew = max(stamps.values()) - oldest
    if skew > MAX_VIEW_SKEW_S:
        raise InputRefused("skew", f"the views were captured {skew:.3f} s apart, over {MAX_VIEW_SKEW_S} s")
    frames_time = float(obs.frames_time_s)
    if math.isfinite(frames_time) and abs(frames_time - oldest) > STAMP_TOLERANCE_S:
        raise InputRefused("bad_stamp", f"frames_time_s {frames_time:.6f} is not the oldest view's stamp {oldest:.6f}")
    loop_time = float(obs.loop_time_s) if math.isfinite(float(obs.loop_time_s)) else float(obs.time_s)
    if not math.isfinite(loop_time):
        raise InputRefused("nonfinite", f"the request's time must be finite, got {loop_time}")
    age = loop_time - oldest
    if age > MAX_FRAME_AGE_S:
        raise InputRefused("stale", f"the frames are {age:.3f} s old at the request's loop time, over "
                           f"{MAX_FRAME_AGE_S} s")
    if age < -MAX_FUTURE_S:
        raise InputRefused("future", f"the frames are stamped {-age:.3f} s after the request's loop time")
    return {**views, "age_s": max(age, 0.0)}


def robot_inputs(obs: Observation, geometry: CameraGeometry, resamplers: Mapping, instruction_tokens,
                 instruction_embedding) -> dict:
    """The model inputs (numpy, a batch of one, `data.input_spec`'s dtypes) of one robot observation, or
    InputRefused (see the module docstring). `resamplers`: view -> `ViewResampler` of `geometry`'s camera."""
    checked = check_frames(obs)
    views = {}
    for view in CAMERAS:
        views[f"{view}_rgb"], views[f"{view}_depth"] = resamplers[view](checked[view], view)
    wrench = _finite("wrench", obs.wrench, (6,))
    pose = _finite("pose", obs.pose, (6,))
    try:
        believed = np.asarray(obs.believed_ports, np.float64)
        present = np.asarray(obs.port_present, bool)
    except (TypeError, ValueError):
        raise InputRefused("layout", "believed_ports must be (P, 3) numbers and port_present (P,) booleans") from None
    ports = believed.shape[0] if believed.ndim == 2 else 0
    if believed.shape != (ports, 3) or present.shape != (ports,) or not 1 <= ports <= NUM_SLOTS:
        raise InputRefused("layout", f"believed_ports must be (P, 3) and port_present (P,) with 1 <= P <= {NUM_SLOTS}, "
                           f"got {believed.shape} and {present.shape}")
    _finite("believed_ports", believed)
    believed = np.concatenate([believed, EMPTY_SLOTS[ports:]]).astype(np.float32)
    present = np.concatenate([present, np.zeros(NUM_SLOTS - ports, bool)])
    model_pose = np.concatenate([pose[:3], xyz_euler(pose[3:])]).astype(np.float32)
    overview_px, wrist_px = slot_pixels(geometry, believed, model_pose)
    single = {
        **views, "overview_slot_pixels": np.asarray(overview_px, np.float32),
        "wrist_slot_pixels": np.asarray(wrist_px, np.float32), "port_present": present,
        "believed_ports": (believed - model_pose[None, :3]).astype(np.float32),
        "instruction_tokens": np.asarray(instruction_tokens, np.int32),
        "instruction_embedding": np.asarray(instruction_embedding, np.float32),
        "wrench": wrench.astype(np.float32), "pose": model_pose, "stage": np.int32(_integer("stage", obs.stage)),
        "binding": np.int32(_integer("binding", obs.binding)), "goal_reached": np.bool_(bool(obs.goal_reached)),
        "frames_age_s": np.float32(checked["age_s"]),
    }
    return {name: np.asarray(value)[None] for name, value in single.items()}


# ------------------------------------------------------------------------------------------ outputs -> replies

def _schedule_rows() -> list:
    """The schedules a reply can hold, as `proposals.oracle.stage_table` orders them: APPROACH, ALIGN, INSERT
    (oracle), then one per regime."""
    return [ORACLE_SCHEDULES[Stage.APPROACH], ORACLE_SCHEDULES[Stage.ALIGN], ORACLE_SCHEDULES[Stage.INSERT],
            *(REGIME_SCHEDULES[name] for name in TASK_REGIMES)]


def schedule_for(stage: int, regime: int) -> Schedule:
    """`proposals.oracle.schedule_for` in numpy: APPROACH and ALIGN the oracle's, INSERT (and DONE) the regime's."""
    rows = _schedule_rows()
    row = 3 + int(regime) if stage >= Stage.INSERT else min(max(int(stage), Stage.APPROACH), Stage.ALIGN)
    return Schedule(*(tuple(float(v) for v in part) for part in rows[row]))


def _reply(binding: int, stage: int, cue: bool, offset, theta: Schedule, valid: bool, context_id) -> dict:
    reply = {"binding": int(binding), "stage": int(stage), "recovery_cue": bool(cue), "binding_valid": bool(valid),
             "target_offset": tuple(float(v) for v in offset), "mass": theta.mass, "damping": theta.damping,
             "stiffness": theta.stiffness}
    try:
        reply["context_id"] = _integer("context_id", context_id)
    except InputRefused:
        pass  # the client stamps its own context
    return reply


def abstention(obs: Observation) -> dict:
    """The reply of a refused observation: binding -1, `binding_valid` False (the gate rejects it), a schedule
    inside every box (APPROACH's), no cue, no correction."""
    return _reply(-1, Stage.APPROACH, False, (0.0, 0.0, 0.0), schedule_for(Stage.APPROACH, 0), False,
                  getattr(obs, "context_id", None))


def reply_from_outputs(obs: Observation, outputs: Mapping, row: int = 0) -> dict:
    """The reply of one observation's outputs (`row` of a batch): argmax binding / stage / regime, the
    regime's schedule for the stage, cue where the recovery logit > 0, the predicted shift as the target
    correction, `binding_valid` where the validity logit > 0 (else the gate rejects it: the model abstains)."""
    binding = int(np.argmax(outputs["binding_logits"][row]))
    stage = int(np.argmax(outputs["stage_logits"][row]))
    regime = int(np.argmax(outputs["regime_logits"][row]))
    return _reply(binding, stage, outputs["recovery_logit"][row] > 0, outputs["shift"][row],
                  schedule_for(stage, regime), outputs["valid_logit"][row] > 0, obs.context_id)


# ------------------------------------------------------------------------------------------ the served model

def checkpoint_geometry(metadata: Mapping, path) -> CameraGeometry:
    if "camera_geometry" not in metadata:
        raise ValueError(f"{path}: the checkpoint records no camera geometry (where its cameras were)")
    return geometry_from_dict(json.loads(metadata["camera_geometry"]))


class RobotVLA:
    """The checkpoint's model (torch, CPU, eval mode) answering robot observations (see the module docstring).

    `propose_batch(observations, instructions)` -> one reply dict per observation, in order: refused ones
    abstain, the rest go through the network in one forward pass. `embed`: texts -> (N, 384) vectors (default:
    `proposals.sentence_embeddings.SentenceEmbeddings()`, the frozen MiniLM, loaded here, once); tokens and
    vectors are cached per instruction text. `stats` counts requests, proposals, model abstentions and
    refusals by code; `last_refusal` is the newest refusal's message."""

    def __init__(self, checkpoint=None, config: ShieldConfig = ShieldConfig(), *, embed=None,
                 threads: Optional[int] = 1, geometry: Optional[CameraGeometry] = None):
        if not isinstance(config, ShieldConfig):
            raise TypeError(f"RobotVLA: config must be a ShieldConfig, got {type(config).__name__}")
        path = Path(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)
        if not path.is_file():
            raise missing_checkpoint_error(path)
        model_config, weights, metadata = load_weights(path)
        self.path, self.model_config, self.metadata = path, model_config, metadata
        self.geometry = checkpoint_geometry(metadata, path) if geometry is None else geometry
        for view in CAMERAS:
            pinhole = getattr(self.geometry, view)
            if (pinhole.height, pinhole.width) != model_config.image_size(view):
                raise ValueError(f"RobotVLA: the {view} camera geometry is {pinhole.height} x {pinhole.width}, the "
                                 f"model's inputs are {model_config.image_size(view)}")
        for stage in Stage:
            for regime in range(NUM_REGIMES):
                validate_schedule(schedule_for(stage, regime), f"paco-vla schedule (stage {stage.name}, regime "
                                  f"{regime})", config)
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.model = _model(model_config, weights)
        self.resamplers = {view: ViewResampler(getattr(self.geometry, view)) for view in CAMERAS}
        if embed is None:
            embed = SentenceEmbeddings().embed
            embed(["insert the connector into the port."])  # loads the frozen encoder now, not on a request
        self._embed = embed
        self._instructions: dict = {}
        self._lock = threading.Lock()
        self.stats: collections.Counter = collections.Counter()
        self.last_refusal: Optional[str] = None

    def instruction(self, text: Optional[str]) -> tuple:
        """(tokens (36,) int32, embedding (384,) float32) of an instruction text, cached."""
        if not isinstance(text, str) or not text.strip():
            raise InputRefused("no_instruction", "the request carries no instruction text (paco robot run "
                               "--instruction TEXT)")
        with self._lock:
            cached = self._instructions.get(text)
        if cached is None:
            tokens = language.tokenize(text, TOKEN_LENGTH).astype(np.int32)
            vector = np.asarray(self._embed([text]), np.float32).reshape(-1)
            cached = (tokens, vector)
            with self._lock:
                self._instructions[text] = cached
        return cached

    def inputs(self, obs: Observation, text: Optional[str]) -> dict:
        """The model inputs of one observation (its truth dropped first), or InputRefused."""
        obs = obs._replace(truth=None)
        tokens, vector = self.instruction(text)
        return robot_inputs(obs, self.geometry, self.resamplers, tokens, vector)

    def forward(self, batch: Sequence[dict]) -> dict:
        """The network's outputs (numpy) of a list of batch-of-one input dicts, in one pass."""
        stacked = {name: torch.from_numpy(np.concatenate([item[name] for item in batch])) for name in batch[0]}
        with torch.inference_mode():
            outputs = self.model(stacked)
        return {name: value.numpy() for name, value in outputs.items()}

    def propose_batch(self, observations: Sequence[Observation], instructions: Sequence[Optional[str]]) -> list:
        replies: list = [None] * len(observations)
        ready, rows = [], []
        for index, (obs, text) in enumerate(zip(observations, instructions, strict=True)):
            self.stats["requests"] += 1
            try:
                rows.append(self.inputs(obs, text))
                ready.append(index)
            except InputRefused as refusal:
                self.stats[f"refused_{refusal.code}"] += 1
                self.last_refusal = str(refusal)
                replies[index] = abstention(obs)
        if rows:
            outputs = self.forward(rows)
            for row, index in enumerate(ready):
                reply = reply_from_outputs(observations[index], outputs, row)
                self.stats["proposals" if reply["binding_valid"] else "abstained_model"] += 1
                replies[index] = reply
        return replies


def _model(config: VLAConfig, weights: Mapping) -> ProposalModel:
    model = ProposalModel(config)
    model.load_state_dict({name: torch.from_numpy(array) for name, array in weights.items()}, strict=True)
    return model.eval()
