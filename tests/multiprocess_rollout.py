"""Run by tests/test_multiprocess.py in each process of a multi-process launch (or alone): a small sharded
insertion batch through `make_batch_rollout`, outcomes saved by process 0."""

import sys

import jax
import numpy as np

from envs.rollout import make_batch_rollout
from envs.sharding import maybe_initialize_distributed


def main(out_path: str) -> None:
    distributed = maybe_initialize_distributed()
    from envs.insertion import EnvConfig, InsertionEnv
    from envs.tasks import sample_tasks
    from proposals import make_source

    env = InsertionEnv(EnvConfig())
    params = sample_tasks(jax.random.key(3), 6, env.config.scene, "medium")
    keys = jax.random.split(jax.random.key(4), 6)
    outcome, _ = make_batch_rollout(env, make_source("oracle", env.config.shield), num_steps=40)(params, keys)
    if jax.process_index() == 0:
        np.savez(out_path, processes=jax.process_count(), devices=len(jax.devices()), distributed=distributed,
                 **{name: np.asarray(value) for name, value in zip(outcome._fields, outcome)})


if __name__ == "__main__":
    main(sys.argv[1])
