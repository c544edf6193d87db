"""Running a proposal source on the environment: one scanned trial, and a batch sharded over devices.

Owns `rollout` (reset, then `lax.scan` of observe -> propose -> step for one instance, as brax's
`acting.generate_unroll` runs any policy on any env; the environment only resets, steps and observes) and
`make_batch_rollout`, the one entry point every sweep uses: a jitted, vmapped `(params, keys[, settings]) ->
(outcomes, records or None)`, sharded over a 1-D device mesh (`envs.sharding`).

The runner enforces the sensed/privileged split: every observation goes through `envs.interface.for_source`,
so a source not declared `privileged` sees `Observation.truth = None`. `settings` is a per-instance pytree
handed to `source.init(observation, settings)` (e.g. which controller a switch source runs, or a scripted
source's schedule); None gives each source its defaults.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from envs.insertion import InsertionEnv
from envs.interface import ProposalSource, for_source
from envs.sharding import batch_mesh, batch_sharding, batch_size, gather_batch, pad_batch, shard_batch
from envs.tasks import TaskParams


def rollout(env: InsertionEnv, params: TaskParams, key, source: ProposalSource, *, num_steps: int | None = None,
            record: bool = True, settings=None, record_frames: bool = False, probe=None):
    """One trial, scanned: `(final state, per-sample SampleRecord or None, Outcome)`; with `record_frames`,
    a fourth value: the full `Observation` (the truth attached: the harness's record, never a source's) at
    the first sample of each camera tick, stacked. vmap for a batch. `probe(sent)`, where given, is applied to
    what the source sent each sample, and the per-sample value is `(record, probe(sent))` (the figures read
    the proposals before the shield this way, on the very scan the sweep ran).

    With a camera (`EnvConfig.camera`) the scan is nested: the outer one renders both views once per camera
    tick, the inner one runs that tick's control samples with those frames in every observation (under
    `vmap` a per-sample `cond` would become a select and render every sample). Samples past the last whole
    tick run with the last frames.
    """
    num_steps = env.config.max_steps if num_steps is None else num_steps
    reset_key, source_key = jax.random.split(key)
    state = env.reset(params, reset_key)
    period = env.camera_period_samples
    if period is None:
        if record_frames:
            raise ValueError("record_frames needs EnvConfig.camera (an envs.camera.RolloutCamera), got None")
        frames, frames_time = None, jnp.asarray(jnp.nan, env.dtype)
    else:
        frames, frames_time = env.render(state), state.time_s

    def observed(state, frames, frames_time):
        observation = env.observe(state)
        return observation if frames is None else observation._replace(frames=frames, frames_time_s=frames_time)

    source_state = source.init(for_source(source, observed(state, frames, frames_time)), settings)

    def sample(carry, sample_key):
        state, source_state, frames, frames_time = carry
        observation = for_source(source, observed(state, frames, frames_time))
        out, source_state = source.propose(observation, sample_key, source_state)
        state = env.step(state, out)
        per_sample = state.last if record else None
        return (state, source_state, frames, frames_time), (per_sample if probe is None else (per_sample, probe(out)))

    keys = jax.random.split(source_key, num_steps)
    carry = (state, source_state, frames, frames_time)
    if period is None:
        (state, _, _, _), records = jax.lax.scan(sample, carry, keys)
        return state, records, env.outcome(state)

    ticks, rest = divmod(num_steps, period)

    def tick(carry, tick_keys):
        state = carry[0]
        frames, frames_time = env.render(state), state.time_s
        seen = observed(state, frames, frames_time) if record_frames else None
        carry, records = jax.lax.scan(sample, (state, carry[1], frames, frames_time), tick_keys)
        return carry, (records, seen)

    carry, (records, seen) = jax.lax.scan(tick, carry, keys[:ticks * period].reshape(ticks, period, *keys.shape[1:]))
    records = jax.tree.map(lambda x: x.reshape(ticks * period, *x.shape[2:]), records)
    if rest:
        carry, tail = jax.lax.scan(sample, carry, keys[ticks * period:])
        records = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), records, tail)
    state = carry[0]
    if record_frames:
        return state, records, env.outcome(state), seen
    return state, records, env.outcome(state)


# XLA's CPU runtime deadlocks in jax's batched LAPACK Cholesky (MJX's Newton solver factors one 6x6 Hessian
# per instance): at 4096 instances per call on 2 cores every thread parks in `jax::ParallelBatchMap` /
# `BlockingCounter::Wait` (gdb, jax 0.10.2), while 2048 runs. On CPU a call therefore carries at most this
# many instances per device; larger batches run as equal chunks of one compiled shape.
CPU_INSTANCES_PER_CALL = 1024


def make_batch_rollout(env: InsertionEnv, source: ProposalSource, *, mesh: Mesh | None = None,
                       num_steps: int | None = None, record: bool = False, max_per_device: int | None = None,
                       record_frames: bool = False):
    """A jitted `(params, keys[, settings]) -> (outcomes, records or None)` over a batch, sharded over `mesh`;
    with `record_frames` (a camera in `env.config`), `(outcomes, records or None, ticks)`: `ticks` the full
    observation at each camera tick, axes (batch, tick), as `rollout` returns it.

    Inputs are padded to the device count and placed on the mesh; outputs come back for the real
    instances only. A batch larger than `max_per_device` x devices (default: unlimited on accelerators,
    `CPU_INSTANCES_PER_CALL` on CPU) runs in equal chunks; jit caches by shape, so that compiles once.
    """
    mesh = batch_mesh() if mesh is None else mesh
    sharding = batch_sharding(mesh)
    if max_per_device is None and mesh.devices.flat[0].platform == "cpu":
        max_per_device = CPU_INSTANCES_PER_CALL
    if max_per_device is not None and max_per_device < 1:
        raise ValueError(f"max_per_device must be >= 1, got {max_per_device}")

    if record_frames and env.camera_period_samples is None:
        raise ValueError("record_frames needs EnvConfig.camera (an envs.camera.RolloutCamera), got None")

    def rollout_one(params, key, settings):
        result = rollout(env, params, key, source, num_steps=num_steps, record=record, settings=settings,
                         record_frames=record_frames)
        return (result[2], result[1], result[3]) if record_frames else (result[2], result[1])

    with_settings = jax.jit(jax.vmap(rollout_one), in_shardings=(sharding,) * 3, out_shardings=sharding)
    without_settings = jax.jit(jax.vmap(lambda params, key: rollout_one(params, key, None)),
                               in_shardings=(sharding,) * 2, out_shardings=sharding)

    def run_padded(inputs):
        inputs, size = pad_batch(inputs, mesh.devices.size)
        batched = with_settings if len(inputs) == 3 else without_settings
        outputs = gather_batch(batched(*shard_batch(inputs, mesh)))
        return jax.tree.map(lambda x: x[:size], outputs)

    def run(params, keys, settings=None):
        """`settings`: a batch of per-instance source settings (None: every source's defaults)."""
        inputs = (params, keys) if settings is None else (params, keys, settings)
        size = batch_size(inputs)
        limit = size if max_per_device is None else max_per_device * mesh.devices.size
        if size <= limit:
            return run_padded(inputs)
        inputs, _ = pad_batch(inputs, limit)
        parts = [run_padded(jax.tree.map(lambda x: x[start:start + limit], inputs))
                 for start in range(0, size, limit)]
        joined = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
        return jax.tree.map(lambda x: x[:size], joined)

    return run
