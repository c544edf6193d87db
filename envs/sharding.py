"""Running a batch of insertion trials: vmapped, jitted once, and sharded over every local device.

Owns `batch_mesh` (a 1-D `jax.sharding.Mesh` over the devices, axis "batch"), `shard_batch` (places a
batched pytree with `NamedSharding(mesh, P("batch"))`), `pad_batch` (repeats the last instance so the
batch divides the device count; padded trials are dropped from the results) and `make_batch_rollout`,
the one entry point sweeps use: `(params, keys[, source_state]) -> Outcome` (and optionally the stacked
records).

The same code runs on one device (a mesh of one) and on many; every instance is independent, so XLA
partitions the vmapped rollout along the batch axis with no communication, and the per-trial outcomes do
not depend on the device count (tests check this on 8 CPU devices with
`XLA_FLAGS=--xla_force_host_platform_device_count=8`). On several hosts, call
`maybe_initialize_distributed()` first; `jax.devices()` then spans every process, each process places the rows
of its own devices and every process gets all the results back (tests run two CPU processes).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from envs.insertion import InsertionEnv, ProposalSource

BATCH_AXIS = "batch"


def maybe_initialize_distributed(environ=None) -> bool:
    """Join a multi-process run when the launcher said so; False (and nothing done) for a single process.

    Either `JAX_COORDINATOR_ADDRESS` (host:port of process 0) with `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`,
    set by hand or by any launcher, or a SLURM / Open MPI launch of more than one task, which JAX detects
    itself. On CPU the processes exchange results through gloo.
    """
    env = os.environ if environ is None else environ
    kwargs = {}
    if env.get("JAX_COORDINATOR_ADDRESS"):
        count, index = env.get("JAX_NUM_PROCESSES"), env.get("JAX_PROCESS_ID")
        if (count is None) != (index is None):
            raise ValueError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be set together with JAX_COORDINATOR_ADDRESS")
        if count is not None:
            try:
                kwargs = dict(coordinator_address=env["JAX_COORDINATOR_ADDRESS"], num_processes=int(count),
                              process_id=int(index))
            except ValueError:
                raise ValueError(f"JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers, got {count!r}, {index!r}") from None
            if not 0 <= kwargs["process_id"] < kwargs["num_processes"]:
                raise ValueError(f"JAX_PROCESS_ID must be in [0, JAX_NUM_PROCESSES = {count}), got {index}")
            if kwargs["num_processes"] == 1:
                return False
    elif not any(int(env.get(k, "1") or "1") > 1 for k in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")):
        return False
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    return True


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: all of them)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("batch_mesh needs at least one device")
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def batch_size(tree) -> int:
    sizes = {leaf.shape[0] for leaf in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"every leaf of a batch must share its leading axis, got sizes {sorted(sizes)}")
    return sizes.pop()


def pad_batch(tree, multiple: int):
    """Pad the leading axis to a multiple of `multiple` by repeating the last entry; returns (tree, size)."""
    size = batch_size(tree)
    padded = -(-size // multiple) * multiple
    if padded == size:
        return tree, size
    extra = padded - size
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]), tree), size


def shard_batch(tree, mesh: Mesh):
    """Place a batched pytree along the mesh's batch axis (its size must divide the device count).

    With one process this is `device_put`. With several (after `jax.distributed.initialize`) every process
    holds the whole batch (sweeps build it from the seed, so it is the same everywhere) and contributes the
    rows of its own devices.
    """
    size, count = batch_size(tree), mesh.devices.size
    if size % count:
        raise ValueError(f"batch size {size} is not a multiple of the device count {count}: use pad_batch")
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(leaf):
        host = np.asarray(leaf) if not jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)


def gather_batch(tree):
    """Every row of a batch on this process: a no-op with one process, an all-gather with several."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


# XLA's CPU runtime deadlocks in jax's batched LAPACK Cholesky (MJX's Newton solver factors one 6x6 Hessian
# per instance): at 4096 instances per call on 2 cores every thread parks in `jax::ParallelBatchMap` /
# `BlockingCounter::Wait` (gdb, jax 0.10.2), while 2048 runs. On CPU a call therefore carries at most this
# many instances per device; larger batches run as equal chunks of one compiled shape.
CPU_INSTANCES_PER_CALL = 1024


def make_batch_rollout(env: InsertionEnv, source: ProposalSource, *, mesh: Mesh | None = None,
                       num_steps: int | None = None, record: bool = False, max_per_device: int | None = None):
    """A jitted `(params, keys[, source_state]) -> (outcomes, records or None)` over a batch, sharded over `mesh`.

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

    def rollout_one(params, key, source_state):
        _, records, outcome = env.rollout(params, key, source, num_steps=num_steps, record=record,
                                          source_state=source_state)
        return outcome, records

    batched = jax.jit(jax.vmap(rollout_one), in_shardings=(sharding,) * 3, out_shardings=sharding)

    def run_padded(params, keys, source_state):
        (params, keys, source_state), size = pad_batch((params, keys, source_state), mesh.devices.size)
        outcome, records = gather_batch(batched(*shard_batch((params, keys, source_state), mesh)))
        return jax.tree.map(lambda x: x[:size], (outcome, records))

    def run(params, keys, source_state=None):
        """`source_state`: a batch of per-instance source states (default `source.init` of each instance)."""
        if source_state is None:
            source_state = jax.vmap(source.init)(params)
        inputs = (params, keys, source_state)
        size = batch_size(inputs)
        limit = size if max_per_device is None else max_per_device * mesh.devices.size
        if size <= limit:
            return run_padded(*inputs)
        inputs, _ = pad_batch(inputs, limit)
        parts = [run_padded(*jax.tree.map(lambda x: x[start:start + limit], inputs))
                 for start in range(0, size, limit)]
        joined = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
        return jax.tree.map(lambda x: x[:size], joined)

    return run
