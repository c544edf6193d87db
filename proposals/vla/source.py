"""The learned proposal model as a proposal source: sensed observation -> model inputs -> `Proposal`.

Owns `inputs_from_observation(obs, camera_geometry)` (one `paco_jax.observation.Observation` -> the model's
batch-of-one input dict, `data.input_spec`), `proposal_from_outputs` (the model's outputs -> a `Proposal`,
or a missing one where it abstains), `vla_proposal_fn` and `vla_source(checkpoint_path, config, **service)`.
JAX only (the checkpoint is read with safetensors' numpy loader): it is what the batched sweep runs.

Not privileged: the source never reads `obs.truth` (the runner hands it None, `envs.interface.for_source`;
a test runs it so). What it reads of the observation:

* `frames`: an object with `overview` and `wrist` views, each with `rgb` (H, W, 3) uint8 and `depth` (H, W)
  float metres along the optical axis: `envs.camera.Views` of `envs.camera.SensedFrame` (the rollout
  camera's) is one;
  the resolutions must be the checkpoint's;
* `frames_time_s` (the age of the frames is `time_s - frames_time_s`, 0 where unknown), `instruction_tokens`
  (36,) and `instruction_embedding` (384,);
* `wrench`, `pose` (the tip pose, which places the wrist camera), `stage`, `binding`, `believed_ports` (P, 3)
  and `port_present` (P,) with P <= 6 (padded to 6 absent slots), `time_s`, `context_id`.

Slot pixels are the believed mouths projected with the NOMINAL camera poses (`geometry.slot_pixels`: the
overview fixed in the world, the wrist camera on the carrier at the sensed tip pose), as the data were made.

The proposal: binding = argmax of the binding logits (absent slots excluded), stage = argmax, regime =
argmax -> theta = `proposals.oracle.schedule_for(stage, regime)` (APPROACH and ALIGN the oracle's stage
schedules, INSERT the regime's), recovery cue = recovery probability > 0.5, target offset = the predicted
fixture shift (m); where the validity probability is below 0.5 the source abstains: a missing proposal
(`paco_jax.shield.missing_proposal`), so the shield runs on what it latched or holds. Delivered as a
policy-rate service (`proposals.service.at_policy_rate`: 50 Hz, the service latency model).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, proposal_from
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS, Stage
from paco_jax.observation import Observation
from paco_jax.shield import missing_proposal
from paco_jax.types import Proposal
from proposals.fixed_admittance import validate_schedule
from proposals.oracle import schedule_for
from proposals.service import at_policy_rate, per_sample_source
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, load_weights, missing_checkpoint_error
from proposals.vla.config import CAMERAS, EMBEDDING_DIM, NUM_REGIMES, NUM_SLOTS, TOKEN_LENGTH, VLAConfig
from proposals.vla.geometry import CameraGeometry, geometry_from_dict, slot_pixels
from proposals.vla.jax_model import apply, params_from_torch

SOURCE_ID = SOURCE_IDS["paco-vla"]


def _check_geometry(geometry: CameraGeometry, config: VLAConfig) -> None:
    for camera in CAMERAS:
        pinhole = getattr(geometry, camera)
        if (pinhole.height, pinhole.width) != config.image_size(camera):
            raise ValueError(f"camera geometry: the {camera} camera is {pinhole.height} x {pinhole.width}, the model "
                             f"was built for {config.image_size(camera)[0]} x {config.image_size(camera)[1]}")


def inputs_from_observation(obs: Observation, camera_geometry: CameraGeometry) -> dict:
    """The model inputs (a batch of one, float32) of one sensed observation (see the module docstring)."""
    if obs.frames is None:
        raise ValueError("the vla source needs camera frames: Observation.frames is None (a runtime without "
                         "cameras, or a task without the semantic fields)")
    if obs.instruction_tokens is None or obs.instruction_embedding is None:
        raise ValueError("the vla source needs the instruction: Observation.instruction_tokens / "
                         "instruction_embedding is None")
    f32 = jnp.float32
    believed = jnp.asarray(obs.believed_ports, f32)
    present = jnp.asarray(obs.port_present, bool)
    ports = believed.shape[0]
    if believed.shape != (ports, 3) or present.shape != (ports,) or not 1 <= ports <= NUM_SLOTS:
        raise ValueError(f"believed_ports must be (P, 3) and port_present (P,) with 1 <= P <= {NUM_SLOTS}, got "
                         f"{believed.shape} and {present.shape}")
    believed = jnp.concatenate([believed, jnp.zeros((NUM_SLOTS - ports, 3), f32)])
    present = jnp.concatenate([present, jnp.zeros(NUM_SLOTS - ports, bool)])
    pose = jnp.asarray(obs.pose, f32)
    overview_px, wrist_px = slot_pixels(camera_geometry, believed, pose)
    views = {}
    for camera in CAMERAS:
        frame = getattr(obs.frames, camera)
        rgb, depth = jnp.asarray(frame.rgb), jnp.asarray(frame.depth, f32)
        pinhole = getattr(camera_geometry, camera)
        expected = (pinhole.height, pinhole.width)
        if rgb.shape != expected + (3,) or rgb.dtype != jnp.uint8 or depth.shape != expected:
            raise ValueError(f"frames.{camera}: rgb must be uint8 {expected + (3,)} and depth {expected}, got "
                             f"{rgb.dtype} {rgb.shape} and {depth.shape}")
        views[f"{camera}_rgb"], views[f"{camera}_depth"] = rgb, depth
    tokens = jnp.asarray(obs.instruction_tokens, jnp.int32)
    embedding = jnp.asarray(obs.instruction_embedding, f32)
    if tokens.shape != (TOKEN_LENGTH,) or embedding.shape != (EMBEDDING_DIM,):
        raise ValueError(f"instruction_tokens must be ({TOKEN_LENGTH},) and instruction_embedding "
                         f"({EMBEDDING_DIM},), got {tokens.shape} and {embedding.shape}")
    age = jnp.asarray(obs.time_s, f32) - jnp.asarray(obs.frames_time_s, f32)
    age = jnp.where(jnp.isfinite(age), jnp.maximum(age, 0), 0)
    single = {
        **views, "overview_slot_pixels": overview_px, "wrist_slot_pixels": wrist_px, "port_present": present,
        "believed_ports": believed - pose[None, :3], "instruction_tokens": tokens, "instruction_embedding": embedding,
        "wrench": jnp.asarray(obs.wrench, f32), "pose": pose, "stage": jnp.asarray(obs.stage, jnp.int32),
        "binding": jnp.asarray(obs.binding, jnp.int32), "goal_reached": jnp.asarray(obs.goal_reached, bool),
        "frames_age_s": age.astype(f32),
    }
    return {name: value[None] for name, value in single.items()}


def proposal_from_outputs(obs: Observation, outputs: dict) -> Proposal:
    """The `Proposal` of one observation's model outputs (batch of one), or a missing one where the model
    abstains (validity probability < 0.5)."""
    dtype = obs.time_s.dtype
    binding = jnp.argmax(outputs["binding_logits"][0]).astype(jnp.int32)
    stage = jnp.argmax(outputs["stage_logits"][0]).astype(jnp.int32)
    regime = jnp.argmax(outputs["regime_logits"][0]).astype(jnp.int32)
    theta = schedule_for(stage, regime, dtype)
    proposal = proposal_from(obs, theta, stage, binding, SOURCE_ID, recovery_cue=outputs["recovery_logit"][0] > 0,
                             target_offset=outputs["shift"][0].astype(dtype))
    acts = outputs["valid_logit"][0] > 0
    return jax.tree.map(lambda live, missing: jnp.where(acts, live, missing), proposal, missing_proposal(dtype))


def vla_proposal_fn(params: dict, config: VLAConfig, camera_geometry: CameraGeometry):
    """`observation -> Proposal` of the model with `params` (jit/vmap-able; the params are constants)."""
    _check_geometry(camera_geometry, config)

    def propose(obs: Observation) -> Proposal:
        return proposal_from_outputs(obs, apply(params, inputs_from_observation(obs, camera_geometry), config))
    return propose


def vla_source(checkpoint_path=None, config: ShieldConfig | None = None, *, camera_geometry=None,
               **service) -> ProposalSource:
    """The proposal model of `checkpoint_path` (default `checkpoint.DEFAULT_CHECKPOINT`, the committed one)
    as a policy-rate service (`service`: `at_policy_rate`'s options). `camera_geometry` (a
    `geometry.CameraGeometry`) defaults to the one the checkpoint's training data were projected with.
    `config` is the environment's shield config: every schedule the source can propose is checked against
    its boxes here."""
    if not isinstance(config, ShieldConfig):
        raise TypeError(f"vla_source: config must be a ShieldConfig, got {type(config).__name__}")
    path = Path(DEFAULT_CHECKPOINT if checkpoint_path is None else checkpoint_path)
    if not path.is_file():
        raise missing_checkpoint_error(path)
    model_config, weights, metadata = load_weights(path)
    if camera_geometry is None:
        if "camera_geometry" not in metadata:
            raise ValueError(f"{path}: the checkpoint records no camera geometry; pass camera_geometry="
                             "proposals.vla.geometry.camera_geometry_from_mounts(...)")
        camera_geometry = geometry_from_dict(json.loads(metadata["camera_geometry"]))
    if not isinstance(camera_geometry, CameraGeometry):
        raise TypeError(f"vla_source: camera_geometry must be a CameraGeometry, got {type(camera_geometry).__name__}")
    for stage in Stage:
        for regime in range(NUM_REGIMES):
            theta = schedule_for(jnp.int32(stage), jnp.int32(regime), jnp.float32)
            validate_schedule(theta,
                              f"vla schedule (stage {stage.name}, regime {regime})", config)
    propose = vla_proposal_fn(params_from_torch(weights), model_config, camera_geometry)
    return at_policy_rate(per_sample_source("paco-vla", propose), **service)
