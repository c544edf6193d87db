"""The batch shards over devices and the per-trial outcomes do not depend on how many there are.

Runs in a fresh interpreter with 8 fake CPU devices (`--xla_force_host_platform_device_count=8`, which
must be set before JAX starts): the same 12 instances (padded to 16 on 8 devices) rolled out on a mesh of
8 devices and on a mesh of 1 give the same outcomes, and the sharded inputs really are spread; run in
chunks (as CPU batches beyond `envs.rollout.CPU_INSTANCES_PER_CALL` are), they give the same again.

"The same": every integer and boolean outcome (success, failure, steps, events) identical, every float
within 1% relative. Not bit for bit: XLA compiles each per-device batch shape into its own program and
rounds it in its own way, and once the connector touches the chamfer (the trials run into contact, where
the plastic part's press fit loads the walls) ulp-level differences grow in the contact transients
(measured on 12 medium trials: peak forces by up to 0.1%, peak torques by up to 0.7%). Bit-identical replays come from the same shape
(`paco view` reruns a trial in its sweep chunk's shape).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = r"""
import json, jax, numpy as np
from envs.insertion import EnvConfig, InsertionEnv
from envs.nominal import nominal_source
from envs.rollout import make_batch_rollout
from envs.sharding import batch_mesh, shard_batch, pad_batch
from envs.tasks import sample_tasks
env = InsertionEnv(EnvConfig())
params = sample_tasks(jax.random.key(5), 12, env.config.scene, "medium")
keys = jax.random.split(jax.random.key(6), 12)
mesh8, mesh1 = batch_mesh(), batch_mesh(jax.devices()[:1])
padded, size = pad_batch(params, 8)
placed = shard_batch(padded, mesh8)
spread = len({s.device for s in placed.start_offset.addressable_shards})
out8, _ = make_batch_rollout(env, nominal_source(), mesh=mesh8, num_steps=120)(params, keys)
out1, _ = make_batch_rollout(env, nominal_source(), mesh=mesh1, num_steps=120)(params, keys)
chunked, _ = make_batch_rollout(env, nominal_source(), mesh=mesh1, num_steps=120, max_per_device=5)(params, keys)
def equal(x, y):
    # integer and boolean outcomes identical; floats within 1% (see the module docstring)
    for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y)):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            if not np.allclose(a, b, rtol=1e-2, atol=1e-6, equal_nan=True):
                return False
        elif not np.array_equal(a, b):
            return False
    return True
same = equal(out8, out1)
same_chunked = equal(chunked, out1) and np.asarray(chunked.steps).shape == (12,)
print(json.dumps({"devices": len(jax.devices()), "spread": spread, "size": int(size), "same": bool(same),
                  "same_chunked": bool(same_chunked),
                  "rows": int(np.asarray(out8.steps).shape[0]), "steps": np.asarray(out8.steps).tolist()}))
"""


def test_outcomes_are_identical_on_eight_devices_and_on_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["devices"] == 8
    assert report["spread"] == 8  # the padded batch of 16 sits on all 8 devices
    assert report["rows"] == 12  # padding is dropped from the results
    # 120 samples (0.48 s) end no medium trial (an insertion takes about 1 s): every trial ran all of them.
    assert report["steps"] == [120] * 12
    assert report["same"]
    assert report["same_chunked"]  # 12 instances in chunks of 5 (the CPU path for large batches)
