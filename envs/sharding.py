"""Spreading a batch of instances over devices: meshes, padding, placement and gathering.

Owns `batch_mesh` (a 1-D `jax.sharding.Mesh` over the devices, axis "batch"), `shard_batch` (places a
batched pytree with `NamedSharding(mesh, P("batch"))`), `pad_batch` (repeats the last instance so the
batch divides the device count; padded trials are dropped from the results), `gather_batch` and
`maybe_initialize_distributed`. `envs.rollout.make_batch_rollout` is the entry point sweeps use.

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
