"""The camera inside the rollout: frames at the camera rate in every observation, rendered only at the camera
rate, the physics untouched by them, no segmentation and no truth for a sensed source, and the per-tick record.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.camera import RolloutCamera, SensedFrame, Views
from envs.insertion import EnvConfig, InsertionEnv
from envs.interface import ProposalSource
from envs.rollout import make_batch_rollout, rollout
from envs.tasks import nominal_task
from proposals.nonsemantic import nonsemantic_source

CAMERA = RolloutCamera(width=16, height=16, rate_hz=10.0)  # 25 control samples per frame at 250 Hz
NUM_STEPS = 60  # two whole ticks and a remainder of 10 samples


def probe(inner: ProposalSource, seen: list) -> ProposalSource:
    """`inner`, recording what each sample's observation carried (time, frame time, a checksum of the
    overview's colour, whether it had the truth) through a host callback, in order."""

    def note(time_s, frames_time_s, checksum, has_truth):
        seen.append((float(time_s), float(frames_time_s), int(checksum), bool(has_truth)))

    def propose(obs, key, state):
        assert isinstance(obs.frames, Views) and all(isinstance(f, SensedFrame) for f in obs.frames)
        checksum = jnp.sum(obs.frames.overview.rgb.astype(jnp.int32) * jnp.arange(3))
        jax.debug.callback(note, obs.time_s, obs.frames_time_s, checksum, obs.truth is not None, ordered=True)
        return inner.propose(obs, key, state)

    return inner._replace(propose=propose)


@pytest.fixture(scope="module")
def env():
    return InsertionEnv(EnvConfig(camera=CAMERA))


def test_every_observation_carries_the_frames_of_its_camera_tick_and_no_truth(env):
    seen = []
    source = probe(nonsemantic_source(), seen)
    params, key = nominal_task(env.config.scene), jax.random.key(3)
    run = jax.jit(lambda p, k: rollout(env, p, k, source, num_steps=NUM_STEPS, record=True, record_frames=True))
    state, records, outcome, ticks = run(params, key)
    jax.block_until_ready(outcome)
    assert len(seen) == NUM_STEPS
    dt, period = env.config.control_dt_s, env.camera_period_samples
    assert period == 25
    for step, (time_s, frames_time_s, _, has_truth) in enumerate(seen):
        assert time_s == pytest.approx(step * dt, abs=1e-6)
        # the frames of the tick the sample is in (the remainder keeps the last whole tick's)
        assert frames_time_s == pytest.approx(min(step // period, NUM_STEPS // period - 1) * period * dt, abs=1e-6)
        assert not has_truth  # the nonsemantic source is not an oracle
    checksums = [c for _, _, c, _ in seen]
    assert len(set(checksums[:period])) == 1 and len(set(checksums[period:])) == 1
    # the per-tick record: the full observation (truth attached) at each tick's first sample
    assert ticks.time_s.shape == (NUM_STEPS // period,)
    np.testing.assert_allclose(ticks.frames_time_s, ticks.time_s)
    assert ticks.truth is not None and ticks.frames.overview.rgb.shape == (2, 16, 16, 3)
    assert ticks.frames.wrist.depth.dtype == jnp.float32 and not hasattr(ticks.frames.wrist, "segmentation")
    np.testing.assert_array_equal(
        np.asarray(jnp.sum(ticks.frames.overview.rgb.astype(jnp.int32) * jnp.arange(3), axis=(1, 2, 3))),
        [checksums[0], checksums[period]])
    # the frames show the scene: the ports and the connector, not an empty image
    assert np.ptp(np.asarray(ticks.frames.overview.rgb)) > 50
    assert np.ptp(np.asarray(ticks.frames.wrist.depth)) > 0.005


def test_the_camera_leaves_the_physics_and_outcome_unchanged(env):
    plain = InsertionEnv(EnvConfig())
    source = nonsemantic_source()
    params, keys = nominal_task(env.config.scene), jax.random.split(jax.random.key(11), 2)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    with_camera = make_batch_rollout(env, source, num_steps=NUM_STEPS, record=True)(batch, keys)
    without = make_batch_rollout(plain, source, num_steps=NUM_STEPS, record=True)(batch, keys)
    for got, want in zip(jax.tree.leaves(with_camera), jax.tree.leaves(without)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_camera_settings_are_checked_naming_the_field():
    with pytest.raises(ValueError, match="RolloutCamera.width must be an integer in \\[4, 1024\\]"):
        RolloutCamera(width=2)
    with pytest.raises(ValueError, match="RolloutCamera.rate_hz must be a number"):
        RolloutCamera(rate_hz=float("nan"))
    with pytest.raises(ValueError, match="must divide the control rate 250 Hz"):
        EnvConfig(camera=RolloutCamera(rate_hz=11.0))
    with pytest.raises(ValueError, match="record_frames needs EnvConfig.camera"):
        make_batch_rollout(InsertionEnv(EnvConfig()), nonsemantic_source(), record_frames=True)
