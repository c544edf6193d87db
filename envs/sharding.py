"""Running a batch of insertion trials: vmapped, jitted once, and sharded over every local device.

Owns `batch_mesh` (a 1-D `jax.sharding.Mesh` over the devices, axis "batch"), `shard_batch` (places a
batched pytree with `NamedSharding(mesh, P("batch"))`), `pad_batch` (repeats the last instance so the
batch divides the device count; padded trials are dropped from the results) and `make_batch_rollout`,
the one entry point sweeps use: `(params, keys) -> Outcome` (and optionally the stacked records).

The same code runs on one device (a mesh of one) and on many; every instance is independent, so XLA
partitions the vmapped rollout along the batch axis with no communication, and the per-trial outcomes do
not depend on the device count (tests check this on 8 CPU devices with
`XLA_FLAGS=--xla_force_host_platform_device_count=8`). On several hosts, call
`maybe_initialize_distributed()` first; `jax.devices()` then spans every process.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from envs.insertion import InsertionEnv, ProposalSource

BATCH_AXIS = "batch"


def maybe_initialize_distributed() -> bool:
    """Call `jax.distributed.initialize()` when a multi-process launch set the standard variables."""
    keys = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")
    if not any(os.environ.get(k) for k in keys):
        return False
    if os.environ.get("SLURM_NTASKS") == "1" or os.environ.get("OMPI_COMM_WORLD_SIZE") == "1":
        return False
    jax.distributed.initialize()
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
    """Place a batched pytree along the mesh's batch axis (its size must divide the device count)."""
    size, count = batch_size(tree), mesh.devices.size
    if size % count:
        raise ValueError(f"batch size {size} is not a multiple of the device count {count}: use pad_batch")
    return jax.device_put(tree, batch_sharding(mesh))


def make_batch_rollout(env: InsertionEnv, source: ProposalSource, *, mesh: Mesh | None = None,
                       num_steps: int | None = None, record: bool = False):
    """A jitted `(params, keys) -> (outcomes, records or None)` over a batch, sharded over `mesh`.

    Inputs are padded to the device count and placed on the mesh; outputs come back for the real
    instances only. Jit caches by shape, so a sweep of equal chunks compiles once.
    """
    mesh = batch_mesh() if mesh is None else mesh
    sharding = batch_sharding(mesh)

    def rollout_one(params, key):
        _, records, outcome = env.rollout(params, key, source, num_steps=num_steps, record=record)
        return outcome, records

    batched = jax.jit(jax.vmap(rollout_one), in_shardings=(sharding, sharding), out_shardings=sharding)

    def run(params, keys):
        (params, keys), size = pad_batch((params, keys), mesh.devices.size)
        outcome, records = batched(jax.device_put(params, sharding), jax.device_put(keys, sharding))
        outcome = jax.tree.map(lambda x: x[:size], outcome)
        records = None if records is None else jax.tree.map(lambda x: x[:size], records)
        return outcome, records

    return run
