"""The direct policies on the engine: what they sense, what they send, their demonstrations, their closed loop.

Owns
* the sensed features a direct policy reads, computed in JAX from the source's `Observation` (never its
  truth): `sensed_images` (both camera views as uint8 (V, H, W, 4): RGB plus depth quantised over
  `DEPTH_RANGE_M`, views in `VIEW_NAMES` order) and `sensed_proprio` (wrench (6), tip pose (6), time in
  trial (1): `PROPRIO_NAMES`); the demonstrations and the closed loop call the same two functions, so the
  policy sees at execution exactly what it was trained on;
* the action: an end-effector delta pose per policy period (m, rad; world-aligned translation, small-angle
  rotation about the tip; no gripper: the connector is held), sent on `envs.interface.Route.POSE`
  (`pose_command`) spread evenly over the period's control samples; the plant's servo tracks the pose
  target with no admittance port in between, the governor runs as a monitor with the shield's thresholds
  (`paco_jax.direct.direct_step`), and the success and safety criteria are every table's;
* `project_pose_delta`: the "+ Proj." projection (see its docstring for exactly what is projected);
* `record_demonstrations`: successful oracle-shielded trials of the three families, recorded at the policy
  rate, as `proposals.direct.data` shards with held-out splits;
* `ClosedLoop`: a batch of trials driven by a torch policy between jitted JAX segments (one policy period
  each), the frames and proprio crossing to torch by DLPack, the actions coming back the same way.

The demonstration's action at period k is c_{k+1} - c_k, where c_k = reference + admittance offset is the
servo's pose target in force when the observation of period k is taken (`Observation.reference +
Observation.port_position`): executed as a pose delta on the POSE route it reproduces the oracle's pose
target at every period boundary (open loop, the oracle's trial is reproduced up to the interpolation inside
a period and the plant's noise). Policy rate = camera rate (10 Hz) for all four policies (OpenVLA's 6 Hz,
DP's 10 Hz, ACT's 50 Hz on their own robots: here the camera's rate, one frame per query).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import torch
from tqdm import tqdm

from envs import language
from envs.camera import RolloutCamera
from envs.families import family_config, instance_rng, sample_instance, stack_instances, with_embeddings
from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.interface import ProposalSource, Route, for_source, make_command, proposal_from
from envs.rollout import make_batch_rollout
from envs.tasks import DIFFICULTY_NAMES
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.constants import TaskReference
from paco_jax.observation import Observation
from proposals.direct.data import Episode, ShardMetadata, save_shard
from proposals.direct.runner import ObservationBatch
from proposals.oracle import oracle_source
from proposals.sentence_embeddings import SentenceEmbeddings

POLICY_RATE_HZ = 10.0
CAMERA = RolloutCamera(width=32, height=32, rate_hz=POLICY_RATE_HZ)
DEPTH_RANGE_M = (0.0, 0.6)  # uint8 depth: 0 at the camera, 255 at 0.6 m or beyond (the background)
VIEW_NAMES = ("wrist", "overview")
PROPRIO_NAMES = ("fx_n", "fy_n", "fz_n", "tx_nm", "ty_nm", "tz_nm", "x_m", "y_m", "z_m", "rx_rad", "ry_rad",
                 "rz_rad", "time_in_trial_s")
DIRECT_SOURCE = ProposalSource("direct-policy", None, None, privileged=False)  # what for_source strips by


def direct_env_config(camera: RolloutCamera = CAMERA, **changes) -> EnvConfig:
    """The families' environment with the cameras in the rollout."""
    return family_config(camera=camera, **changes)


def shard_metadata() -> ShardMetadata:
    return ShardMetadata(policy_rate_hz=POLICY_RATE_HZ, depth_range_m=DEPTH_RANGE_M, view_names=VIEW_NAMES,
                         proprio_names=PROPRIO_NAMES, vocabulary_size=len(language.VOCABULARY))


# --------------------------------------------------------------------------------- sensing and acting


def sensed_images(obs: Observation) -> jax.Array:
    """(V, H, W, 4) uint8: each view's RGB and its depth quantised over `DEPTH_RANGE_M`."""
    near, far = DEPTH_RANGE_M
    views = []
    for name in VIEW_NAMES:
        frame = getattr(obs.frames, name)
        depth = jnp.clip((frame.depth - near) / (far - near), 0.0, 1.0)
        depth = jnp.round(depth * 255.0).astype(jnp.uint8)
        views.append(jnp.concatenate([frame.rgb.astype(jnp.uint8), depth[..., None]], axis=-1))
    return jnp.stack(views)


def sensed_proprio(obs: Observation) -> jax.Array:
    """(13,) float32: the measured contact wrench at the tip, the tip pose, the time in trial."""
    return jnp.concatenate([obs.wrench, obs.pose, obs.time_s[None]]).astype(jnp.float32)


def servo_target(obs: Observation) -> jax.Array:
    """(6,) the pose target the servo tracks (task reference + admittance offset, joint coordinates)."""
    return obs.reference + obs.port_position


def pose_command(obs: Observation, pose_delta):
    """A POSE-route command moving the pose target by `pose_delta` (6,) this sample. Its proposal keeps the
    applied schedule, stage and binding as they are (the port is bypassed; nothing is re-bound)."""
    proposal = proposal_from(obs, obs.theta, obs.stage, -1, -1)
    return make_command(proposal, route=Route.POSE, pose_delta=pose_delta)


# Governor mode -> the velocity scale the shield's governor would apply (SAFE 1, SOFT, IMPACT, RETREAT as
# after an impact but without the retreat motion, HOLD and STOP 0).
def _mode_scale(config: ShieldConfig, mode):
    return jnp.select([mode == GovernorMode.SAFE, mode == GovernorMode.SOFT, mode == GovernorMode.IMPACT,
                       mode == GovernorMode.RETREAT],
                      [1.0, config.soft_velocity_scale, config.impact_velocity_scale,
                       config.retreat_velocity_scale], 0.0)


def project_pose_delta(pose_delta, obs: Observation, config: ShieldConfig = ShieldConfig(),
                       reference: TaskReference = TaskReference()):
    """The "+ Proj." map: one sample's pose increment projected onto the set the shield admits for motion.

    The shield admits schedules, not poses; what it enforces on motion is (a) the task reference's speeds,
    (b) the governor's velocity scaling and (c) its soft force/torque thresholds. The projection is the
    composition of three maps, each a Euclidean projection onto a convex set (in this order):

    1. speed box: the translation onto the ball |dp| <= approach_speed * dt (the fastest the shielded
       reference ever moves), each rotation component onto [-angular_speed * dt, +angular_speed * dt];
    2. governor scaling: the increment times the velocity scale the shield's governor applies in its current
       mode (`Observation.governor_mode`, the monitor's own verdict: 1 SAFE, 0.40 SOFT, 0.30 IMPACT and
       RETREAT, 0 HOLD/STOP);
    3. force half-space: once the measured lateral contact force reaches the soft lateral threshold (15 N),
       the lateral translation loses its component along -F_lat (no further push into what resists it); once
       the measured torque reaches the soft torque threshold, the rotation is removed.

    Only sensed quantities enter (wrench, governor mode, dt); the part's own force limit (its material) is
    truth and does not. A non-finite increment becomes zero.
    """
    dtype = obs.time_s.dtype
    delta = jnp.where(jnp.all(jnp.isfinite(pose_delta)), pose_delta, 0).astype(dtype)
    dt = obs.dt_s
    linear, angular = delta[:3], delta[3:]
    limit = reference.approach_speed * dt
    norm = jnp.linalg.norm(linear)
    linear = linear * jnp.minimum(1.0, limit / jnp.maximum(norm, 1e-12))
    angular = jnp.clip(angular, -reference.angular_speed * dt, reference.angular_speed * dt)
    scale = _mode_scale(config, obs.governor_mode).astype(dtype)
    linear, angular = linear * scale, angular * scale
    wrench = jnp.where(jnp.isfinite(obs.wrench), obs.wrench, 0)
    lateral = wrench[:2]
    lateral_norm = jnp.linalg.norm(lateral)
    direction = lateral / jnp.maximum(lateral_norm, 1e-12)
    into = jnp.minimum(jnp.dot(linear[:2], direction), 0.0)  # the force on the connector points away from the obstacle
    linear = linear.at[:2].add(jnp.where(lateral_norm >= config.soft_lateral_force_n, -into * direction, 0.0))
    angular = jnp.where(jnp.linalg.norm(wrench[3:]) >= config.soft_torque_nm, 0.0, angular)
    return jnp.concatenate([linear, angular]).astype(dtype)


# ------------------------------------------------------------------------------------------- instances


def draw_instance(seed: int, index: int, split: str, purpose: int, difficulties=DIFFICULTY_NAMES):
    """Instance `index` of a set: family `FAMILIES[index % 3]`, difficulty `difficulties[(index // 3) %
    len(difficulties)]`, from `instance_rng(seed, index, purpose)` alone (independent of chunking)."""
    family = language.FAMILIES[index % 3]
    difficulty = difficulties[(index // 3) % len(difficulties)]
    return sample_instance(instance_rng(seed, index, purpose), family, difficulty, split=split)


def instance_batch(instances, embed) -> "TaskParams":  # noqa: F821
    params = stack_instances(instances)
    return with_embeddings(params, [instance.text for instance in instances], embed)


# ------------------------------------------------------------------------------------- demonstrations


# Splits of the demonstrations: (instance split of envs.language, instance-stream purpose). "val" holds out
# instance seeds; "test" also holds out paraphrases and colour/shape combinations.
DEMO_SPLITS = {"train": ("train", 10), "val": ("train", 11), "test": ("test", 12)}


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    trials: dict = dataclasses.field(default_factory=lambda: {"train": 96, "val": 24, "test": 24})
    seed: int = 2027
    chunk: int = 48  # trials per compiled batch (and per shard)
    difficulties: tuple = DIFFICULTY_NAMES

    def __post_init__(self):
        for split, count in self.trials.items():
            if split not in DEMO_SPLITS:
                raise ValueError(f"DemoSettings.trials: unknown split {split!r}; choose from {tuple(DEMO_SPLITS)}")
            if not (isinstance(count, int) and 0 <= count <= 10**6):
                raise ValueError(f"DemoSettings.trials[{split!r}] must be an integer in [0, 10^6], got {count!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"DemoSettings.chunk must be an integer >= 1, got {self.chunk!r}")
        if not set(self.difficulties) <= set(DIFFICULTY_NAMES) or not self.difficulties:
            raise ValueError(f"DemoSettings.difficulties must be names from {DIFFICULTY_NAMES}, got {self.difficulties}")


def _oracle_batch(env_config: EnvConfig):
    env = InsertionEnv(env_config)
    return env, make_batch_rollout(env, oracle_source(), record_frames=True)


def episodes_from_ticks(ticks: Observation, outcomes, period: int) -> tuple[list[Episode], list[int]]:
    """The successful trials of a batch as episodes, and their indices in the batch.

    `ticks`: the full observation at each camera tick (batch, ticks); a trial of `steps` samples spans
    K = ceil(steps / period) periods; its action at period k is the servo target's change to the next tick
    (the frozen final state stands at tick K), so a trial still running at the last tick is dropped."""
    images = np.asarray(jax.vmap(jax.vmap(sensed_images))(ticks))
    proprio = np.asarray(jax.vmap(jax.vmap(sensed_proprio))(ticks))
    targets = np.asarray(jax.vmap(jax.vmap(servo_target))(ticks), np.float64)
    tokens = np.asarray(ticks.instruction_tokens, np.int32)
    embedding = np.asarray(ticks.instruction_embedding, np.float32)
    success = np.asarray(outcomes.success)
    steps = np.asarray(outcomes.steps)
    num_ticks = images.shape[1]
    episodes, kept = [], []
    for b in range(images.shape[0]):
        length = int(math.ceil(steps[b] / period))
        if not success[b] or length >= num_ticks:
            continue
        action = (targets[b, 1:length + 1] - targets[b, :length]).astype(np.float32)
        episodes.append(Episode(images=images[b, :length], instruction_embedding=embedding[b, :length],
                                instruction_tokens=tokens[b, :length], proprio=proprio[b, :length], action=action))
        kept.append(b)
    return episodes, kept


def record_demonstrations(out_dir, settings: DemoSettings = DemoSettings(), *, env_config: EnvConfig | None = None,
                          embed=None, progress: bool = True) -> dict:
    """Oracle-shielded trials of the families with the cameras on, the successful ones written as shards
    `<split>-NNNN.safetensors` under `out_dir`, and `manifest.json` (counts, oracle success, digests)."""
    if embed is None:
        embed = SentenceEmbeddings().embed
    env_config = direct_env_config() if env_config is None else env_config
    if env_config.camera is None:
        raise ValueError("record_demonstrations needs env_config.camera (an envs.camera.RolloutCamera), got None")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env, rollout = _oracle_batch(env_config)
    period = env.camera_period_samples
    metadata = shard_metadata()
    manifest = {"settings": {"trials": settings.trials, "seed": settings.seed, "chunk": settings.chunk,
                             "difficulties": list(settings.difficulties)},
                "camera": dataclasses.asdict(env_config.camera), "splits": {}}
    total = sum(settings.trials.values())
    bar = tqdm(total=total, desc="demonstrations", unit="trial", disable=not progress)
    started = time.perf_counter()
    for split, count in settings.trials.items():
        language_split, purpose = DEMO_SPLITS[split]
        shards, trials, kept_total, failures, steps = [], 0, 0, {}, 0
        for shard_index, start in enumerate(range(0, count, settings.chunk)):
            indices = list(range(start, min(count, start + settings.chunk)))
            instances = [draw_instance(settings.seed, i, language_split, purpose, settings.difficulties)
                         for i in indices]
            # Every chunk runs at the chunk's shape (padded with its first instance): one compile.
            padded = instances + [instances[0]] * (settings.chunk - len(instances))
            params = instance_batch(padded, embed)
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(settings.seed), i))(
                jnp.asarray([purpose * 10**7 + i for i in indices] + [0] * (settings.chunk - len(indices))))
            outcomes, _, ticks = rollout(params, keys)
            outcomes = jax.tree.map(lambda x: x[:len(indices)], outcomes)
            ticks = jax.tree.map(lambda x: x[:len(indices)], ticks)
            episodes, kept = episodes_from_ticks(ticks, outcomes, period)
            for failure in np.asarray(outcomes.failure)[np.logical_not(np.asarray(outcomes.success))]:
                name = Failure(int(failure)).name.lower()
                failures[name] = failures.get(name, 0) + 1
            trials += len(indices)
            kept_total += len(kept)
            steps += sum(e.num_steps for e in episodes)
            if episodes:
                shards.append(save_shard(out / f"{split}-{shard_index:04d}.safetensors", episodes, metadata).name)
            bar.update(len(indices))
        manifest["splits"][split] = {"trials": trials, "episodes": kept_total, "steps": steps,
                                     "oracle_success": kept_total / max(trials, 1), "failures": failures,
                                     "shards": shards, "language_split": language_split}
    bar.close()
    manifest["seconds"] = time.perf_counter() - started
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def demo_shards(directory, split: str) -> list[Path]:
    """The shards of one split of a demonstrations directory (as `manifest.json` lists them)."""
    directory = Path(directory)
    manifest = json.loads((directory / "manifest.json").read_text())
    if split not in manifest["splits"]:
        raise ValueError(f"{directory}: no split {split!r}; it has {sorted(manifest['splits'])}")
    return [directory / name for name in manifest["splits"][split]["shards"]]


# ----------------------------------------------------------------------------------------- closed loop


class SensedBatch(NamedTuple):
    """What crosses to the policy each period (leading axis: batch); never the truth."""
    images: jax.Array  # uint8 (B, V, H, W, 4)
    proprio: jax.Array  # float32 (B, 13)
    instruction_tokens: jax.Array  # int32 (B, L)
    instruction_embedding: jax.Array  # float32 (B, 384)
    done: jax.Array  # bool (B,)


class ClosedLoop:
    """Trials of a direct policy, one jitted JAX segment per policy period (vmapped over the batch).

    `start(params, keys) -> (state, sensed)` resets (the same reset key split as `envs.rollout.rollout`, so a
    trial starts exactly as the oracle's on the same key) and senses; `advance(state, actions, project) ->
    (state, sensed)` runs one period: the action (B, 6) spread evenly over the period's samples on the POSE
    route (with `project`, each sample's increment through `project_pose_delta` first), then renders and
    senses for the next query; `outcome(state)`. Frames are rendered once per period, at its first sample,
    as `envs.rollout` does with the camera on.
    """

    def __init__(self, env: InsertionEnv):
        if env.camera_period_samples is None:
            raise ValueError("ClosedLoop needs EnvConfig.camera (an envs.camera.RolloutCamera), got None")
        self.env = env
        self.period = env.camera_period_samples
        self.periods = int(math.ceil(env.config.max_steps / self.period))
        # Three compiled pieces, each traced once per batch shape: the reset, one period of control samples
        # (`project` is traced: one compile serves both modes, the projection computed either way and
        # selected) and the sensing (render + features), shared by `start` and `advance` so the camera is
        # compiled once. Measured on the shared 2-core CPU (B = 2, float32, load about 10): reset 65 s, period 142 s,
        # sensing 16 s of XLA compile; nothing is re-traced per call.
        self._reset = jax.jit(jax.vmap(self._reset_one))
        self._period = jax.jit(jax.vmap(self._period_one, in_axes=(0, 0, None)))
        self._sense = jax.jit(jax.vmap(self._sense_one))
        self._outcome = jax.jit(jax.vmap(env.outcome))

    def _observe(self, state, frames):
        obs = self.env.observe(state)._replace(frames=frames, frames_time_s=state.time_s)
        return for_source(DIRECT_SOURCE, obs)

    def _sense_one(self, state):
        obs = self._observe(state, self.env.render(state))
        return SensedBatch(sensed_images(obs), sensed_proprio(obs), obs.instruction_tokens,
                           obs.instruction_embedding.astype(jnp.float32), state.metrics.done)

    def _reset_one(self, params, key):
        reset_key, _ = jax.random.split(key)
        return self.env.reset(params, reset_key)

    def _period_one(self, state, action, project):
        increment = action.astype(self.env.dtype) / self.period
        cfg = self.env.config

        def sample(state, _):
            obs = self._observe(state, None)  # the projection reads the wrench and the governor, not frames
            delta = jnp.where(project, project_pose_delta(increment, obs, cfg.shield, cfg.reference), increment)
            return self.env.step(state, pose_command(obs, delta)), None

        state, _ = jax.lax.scan(sample, state, None, length=self.period)
        return state

    def start(self, params, keys):
        state = self._reset(params, keys)
        return state, self._sense(state)

    def advance(self, state, actions, project: bool = False):
        state = self._period(state, actions, jnp.asarray(bool(project)))
        return state, self._sense(state)

    def outcome(self, state):
        return self._outcome(state)


def run_policy(loop: ClosedLoop, runner, params, keys, *, project: bool = False, timing: dict | None = None):
    """Run `runner` (a `proposals.direct.runner.PolicyRunner` of the batch's size) closed loop on the batch;
    returns the outcomes. `timing`, if given, accumulates seconds spent in the policy and in the plant."""
    runner.reset()
    t0 = time.perf_counter()
    state, sensed = loop.start(params, keys)
    jax.block_until_ready(sensed)
    plant, policy = time.perf_counter() - t0, 0.0
    for _ in range(loop.periods):
        t0 = time.perf_counter()
        observation = ObservationBatch(torch.from_dlpack(sensed.images), torch.from_dlpack(sensed.instruction_embedding),
                                       torch.from_dlpack(sensed.instruction_tokens), torch.from_dlpack(sensed.proprio))
        actions = runner.act(observation).to(torch.float32).contiguous()
        actions = jnp.from_dlpack(actions)
        t1 = time.perf_counter()
        state, sensed = loop.advance(state, actions, project)
        jax.block_until_ready(sensed)
        t2 = time.perf_counter()
        policy += t1 - t0
        plant += t2 - t1
        if bool(np.all(np.asarray(sensed.done))):
            break
    outcomes = loop.outcome(state)
    if timing is not None:
        timing["policy_s"] = timing.get("policy_s", 0.0) + policy
        timing["plant_s"] = timing.get("plant_s", 0.0) + plant
    return outcomes
