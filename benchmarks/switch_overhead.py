"""Benchmark: what running all of Table 1's controllers inside one compiled batch costs.

Table 1 (bottom) runs its seven controllers through `proposals.switch_source`, which evaluates every source
at every sample and keeps the chosen one's command, so one compile serves the whole matched sweep. This
measures the price of that against the baseline of the same batch driven by one source (PaCo alone), on
the same instances and machine, in the same run: rollouts/s of each, compile time of each, and the ratio.

    python benchmarks/switch_overhead.py --batch 84 --steps 750 --json switch.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp


def timed(run, *args):
    start = time.perf_counter()
    jax.block_until_ready(run(*args)[0])
    first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(run(*args)[0])
    second = time.perf_counter() - start
    return first - second, second


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=84)
    parser.add_argument("--steps", type=int, default=750, help="control samples per trial (750 = a full 3 s trial)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.batch < 1 or args.steps < 1:
        parser.error(f"--batch and --steps must be >= 1, got {args.batch}, {args.steps}")

    from envs.insertion import EnvConfig, InsertionEnv
    from envs.rollout import make_batch_rollout
    from envs.tasks import sample_tasks
    from proposals import TABLE1_CONTROLLERS, make_source, switch_source

    env = InsertionEnv(EnvConfig())
    params = sample_tasks(jax.random.key(0), args.batch, env.config.scene, "medium", random_material=True)
    keys = jax.random.split(jax.random.key(1), args.batch)
    switch = switch_source(TABLE1_CONTROLLERS, env.config.shield)
    index = jnp.full(args.batch, TABLE1_CONTROLLERS.index("oracle"), jnp.int32)  # the switch drives the oracle too
    state = index  # the switch's per-instance settings: which controller
    single_compile, single_run = timed(make_batch_rollout(env, make_source("oracle", env.config.shield), num_steps=args.steps), params, keys)
    switch_compile, switch_run = timed(make_batch_rollout(env, switch, num_steps=args.steps), params, keys, state)
    result = dict(machine=platform.node(), device=f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}",
                  batch=args.batch, steps=args.steps, single_source_run_s=single_run, switch_run_s=switch_run,
                  single_source_compile_s=single_compile, switch_compile_s=switch_compile,
                  run_ratio=switch_run / single_run, compile_ratio=switch_compile / single_compile,
                  single_rollouts_per_s=args.batch / single_run, switch_rollouts_per_s=args.batch / switch_run)
    for name, value in result.items():
        print(f"{name:26s} {value:.4g}" if isinstance(value, float) else f"{name:26s} {value}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
