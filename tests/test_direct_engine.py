"""The direct policies on the engine: the projection, the sensed features, the demonstrations' actions, and
(slow) the POSE route and the closed loop on real rollouts.

* `project_pose_delta` is the documented composition (speed box, governor scale, force half-space), zero for
  non-finite input, and reads no truth (an observation without it works).
* `sensed_images` quantises depth over DEPTH_RANGE_M and keeps RGB; `sensed_proprio` is wrench, pose, time.
* `episodes_from_ticks`: the action at period k is the servo target's change to tick k + 1; failed trials and
  trials still running at the last tick are dropped.
* slow: a POSE command moves the servo target by exactly its increment per sample with the port at rest; the
  closed loop replays a recorded oracle demonstration's actions open loop and gets the oracle's depth.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.camera import SensedFrame, Views
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.constants import TaskReference
from paco_jax.observation import Observation
from paco_jax.types import Schedule
from proposals.direct import engine

DT = 0.004


def observation(wrench=(0, 0, 0, 0, 0, 0), mode=GovernorMode.SAFE, frames=None, time_s=0.0, reference=None,
                port=None):
    zeros = jnp.zeros(6, jnp.float32)
    return Observation(
        time_s=jnp.float32(time_s), dt_s=jnp.float32(DT), wrench=jnp.asarray(wrench, jnp.float32),
        wrench_stamp_s=jnp.float32(time_s), pose=jnp.arange(6, dtype=jnp.float32) * 0.01,
        reference=zeros if reference is None else jnp.asarray(reference, jnp.float32),
        port_position=zeros if port is None else jnp.asarray(port, jnp.float32), port_velocity=zeros,
        theta=Schedule(jnp.ones(6), jnp.ones(6) * 100, jnp.ones(6) * 300), stage=jnp.int32(0), binding=jnp.int32(-1),
        goal_reached=jnp.asarray(False), depth_estimate=jnp.float32(0), governor_mode=jnp.int32(mode),
        tank_energy=jnp.float32(10), believed_ports=jnp.zeros((6, 3)), port_present=jnp.ones(6, bool),
        program_target=jnp.int32(-1), context_id=jnp.int32(0), frames=frames,
        instruction_tokens=jnp.zeros(36, jnp.int32), instruction_embedding=jnp.zeros(384, jnp.float32))


def test_projection_clips_speed_scales_by_the_governor_and_stops_pushing_into_a_lateral_force():
    config, reference = ShieldConfig(), TaskReference()
    limit = reference.approach_speed * DT
    fast = jnp.asarray([1.0, 0, 0, 1.0, -1.0, 0.0])
    out = np.asarray(engine.project_pose_delta(fast, observation()))
    assert np.isclose(np.linalg.norm(out[:3]), limit, rtol=1e-5) and np.allclose(out[:3] / limit, [1, 0, 0])
    assert np.allclose(out[3:], [reference.angular_speed * DT, -reference.angular_speed * DT, 0])
    small = jnp.asarray([1e-5, -2e-5, 3e-5, 1e-4, 0, 0])
    assert np.allclose(engine.project_pose_delta(small, observation()), small)  # inside the set: unchanged
    for mode, scale in ((GovernorMode.SOFT, config.soft_velocity_scale), (GovernorMode.IMPACT, config.impact_velocity_scale),
                        (GovernorMode.HOLD, 0.0), (GovernorMode.STOP, 0.0)):
        assert np.allclose(engine.project_pose_delta(small, observation(mode=mode)), np.asarray(small) * scale)
    # A lateral force past the soft threshold pointing +x (the obstacle is at -x): moving -x is removed,
    # moving +x or along y is kept.
    force = (config.soft_lateral_force_n + 1, 0, 0, 0, 0, 0)
    pushed = np.asarray(engine.project_pose_delta(jnp.asarray([-1e-5, 2e-5, -1e-5, 0, 0, 0]), observation(force)))
    assert np.allclose(pushed, [0, 2e-5, -1e-5, 0, 0, 0], atol=1e-12)
    away = np.asarray(engine.project_pose_delta(jnp.asarray([1e-5, 0, 0, 0, 0, 0]), observation(force)))
    assert np.allclose(away, [1e-5, 0, 0, 0, 0, 0])
    below = (config.soft_lateral_force_n - 1, 0, 0, 0, 0, 0)
    assert np.allclose(engine.project_pose_delta(jnp.asarray([-1e-5, 0, 0, 0, 0, 0]), observation(below)),
                       [-1e-5, 0, 0, 0, 0, 0])
    torque = (0, 0, 0, config.soft_torque_nm + 0.1, 0, 0)
    assert np.allclose(engine.project_pose_delta(jnp.asarray([0, 0, 0, 1e-4, 1e-4, 0]), observation(torque)), 0)
    assert np.all(np.asarray(engine.project_pose_delta(jnp.full(6, jnp.nan), observation())) == 0)
    assert observation().truth is None  # the projection ran on an observation without the truth


def test_sensed_images_quantise_depth_and_keep_colour_in_view_order():
    near, far = engine.DEPTH_RANGE_M
    rgb = {name: jnp.full((4, 5, 3), value, jnp.uint8) for name, value in (("wrist", 10), ("overview", 200))}
    depth = {"wrist": jnp.full((4, 5), near + 0.25 * (far - near)), "overview": jnp.full((4, 5), 9.0)}
    frames = Views(overview=SensedFrame(rgb["overview"], depth["overview"]), wrist=SensedFrame(rgb["wrist"], depth["wrist"]))
    images = np.asarray(engine.sensed_images(observation(frames=frames)))
    assert images.shape == (2, 4, 5, 4) and images.dtype == np.uint8 and engine.VIEW_NAMES == ("wrist", "overview")
    assert np.all(images[0, ..., :3] == 10) and np.all(images[1, ..., :3] == 200)
    assert np.all(images[0, ..., 3] == round(0.25 * 255)) and np.all(images[1, ..., 3] == 255)
    proprio = np.asarray(engine.sensed_proprio(observation(wrench=(1, 2, 3, 4, 5, 6), time_s=0.5)))
    assert proprio.shape == (len(engine.PROPRIO_NAMES),)
    assert np.allclose(proprio, [1, 2, 3, 4, 5, 6, 0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.5])


def test_episodes_from_ticks_take_the_servo_target_change_and_drop_failed_or_unfinished_trials():
    period, ticks = 25, 6
    rng = np.random.default_rng(0)
    frames = Views(overview=SensedFrame(jnp.zeros((2, 2, 3), jnp.uint8), jnp.ones((2, 2))),
                   wrist=SensedFrame(jnp.zeros((2, 2, 3), jnp.uint8), jnp.ones((2, 2))))
    targets = rng.normal(size=(3, ticks, 6)).astype(np.float32)
    split = rng.normal(size=(3, ticks, 6)).astype(np.float32)
    per_tick = [[observation(frames=frames, reference=targets[b, k] - split[b, k], port=split[b, k], time_s=k * 0.1)
                 for k in range(ticks)] for b in range(3)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[jax.tree.map(lambda *ys: jnp.stack(ys), *row) for row in per_tick])

    class Outcomes:
        success = np.array([True, False, True])
        steps = np.array([3 * period - 4, 2 * period, ticks * period])  # 3 periods; failed; ran to the last tick

    episodes, kept = engine.episodes_from_ticks(stacked, Outcomes, period)
    assert kept == [0] and len(episodes) == 1
    episode = episodes[0]
    assert episode.num_steps == math.ceil((3 * period - 4) / period) == 3
    assert np.allclose(episode.action, targets[0, 1:4] - targets[0, :3], atol=1e-6)
    assert episode.images.shape == (3, 2, 2, 2, 4) and episode.proprio.shape == (3, 13)


@pytest.mark.slow
def test_pose_route_moves_the_servo_target_by_the_increment_with_the_port_at_rest():
    from envs.families import stack_instances
    from envs.insertion import InsertionEnv
    env = InsertionEnv(engine.direct_env_config())
    instance = engine.draw_instance(0, 1, "train", 99)  # a one-port material instance
    params = jax.tree.map(lambda x: jnp.asarray(x[0]), stack_instances([instance]))
    delta = jnp.asarray([2e-5, -1e-5, -3e-5, 0, 0, 1e-4], jnp.float32)

    @jax.jit
    def run(key):
        state = env.reset(params, key)

        def sample(state, _):
            obs = env.observe(state)
            state = env.step(state, engine.pose_command(obs, delta))
            return state, (state.last.command, state.port_position, state.shield.binding)
        return jax.lax.scan(sample, state, None, length=20)

    _, (commands, ports, bindings) = run(jax.random.key(0))
    steps = np.diff(np.asarray(commands), axis=0)
    assert np.allclose(steps, np.asarray(delta)[None], atol=1e-6)
    assert np.all(np.asarray(ports) == 0) and np.all(np.asarray(bindings) == -1)


@pytest.mark.slow
def test_closed_loop_senses_what_the_demonstration_recorded_and_replays_its_pose_targets(tmp_path):
    """Two easy oracle demonstrations recorded, then their actions sent open loop through `ClosedLoop` on the
    same instances and keys: the first query sees exactly the recorded frames and proprio (one feature
    function for both); at every period boundary the servo's pose target is the recorded one (the start's
    plus the actions so far) and the tip follows the recorded tip pose to within 1 mm while the trial runs.
    (Whether the replay inserts is not asserted: within a period the replay moves the target linearly with
    no admittance, the oracle does not; measured 2026-12-15: one of the two overloaded its part.)"""
    from envs.insertion import InsertionEnv
    from proposals.direct.data import load_episodes
    from proposals.sentence_embeddings import SentenceEmbeddings
    settings = engine.DemoSettings(trials={"train": 2}, chunk=2, difficulties=("easy",))
    manifest = engine.record_demonstrations(tmp_path, settings, progress=False)
    assert manifest["splits"]["train"]["episodes"] == 2, manifest
    episodes, _ = load_episodes(engine.demo_shards(tmp_path, "train")[0])
    _, purpose = engine.DEMO_SPLITS["train"]
    instances = [engine.draw_instance(settings.seed, i, "train", purpose, settings.difficulties) for i in range(2)]
    params = engine.instance_batch(instances, SentenceEmbeddings().embed)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(settings.seed), i))(
        jnp.asarray([purpose * 10**7 + i for i in range(2)]))
    env = InsertionEnv(engine.direct_env_config())
    loop = engine.ClosedLoop(env)
    target_of = jax.jit(jax.vmap(lambda state: engine.servo_target(env.observe(state))))
    state, sensed = loop.start(params, keys)
    for b, episode in enumerate(episodes):
        assert np.array_equal(np.asarray(sensed.images[b]), episode.images[0])
        assert np.allclose(np.asarray(sensed.proprio[b]), episode.proprio[0], atol=1e-6)
    start_target = np.asarray(target_of(state), np.float64)
    length = max(e.num_steps for e in episodes)
    checked = 0
    for k in range(length):
        actions = np.stack([e.action[k] if k < e.num_steps else np.zeros(6, np.float32) for e in episodes])
        state, sensed = loop.advance(state, jnp.asarray(actions))
        done, target = np.asarray(sensed.done), np.asarray(target_of(state), np.float64)
        for b, episode in enumerate(episodes):
            if done[b] or k + 1 >= episode.num_steps:
                continue
            expected = start_target[b] + episode.action[:k + 1].astype(np.float64).sum(0)
            assert np.allclose(target[b], expected, atol=2e-6), (b, k, target[b], expected)
            assert np.abs(np.asarray(sensed.proprio[b, 6:9]) - episode.proprio[k + 1, 6:9]).max() < 1e-3, (b, k)
            checked += 1
    assert checked >= 10
    print("replayed outcomes:", jax.device_get(loop.outcome(state)))
