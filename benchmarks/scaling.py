"""Benchmark: how the sharded insertion sweep scales with the number of devices.

The same sweep (PaCo proposals through the full shield, easy/medium/hard instances cycling) runs on the first
k devices for every k in `--counts` (default: 1, 2, 4, ... up to all of them), with the code sweeps use
(`envs.rollout.make_batch_rollout` over a 1-D mesh of those k devices):

* weak scaling: `--per-device` instances on each device (k x per-device in all); efficiency t_1 / t_k;
* strong scaling: a fixed total of `--total` instances; efficiency t_1 / (k t_k);
* identity: instance i is built from (seed, i) alone, so the first rows of every run are the same trials;
  their verdicts (every integer and bool field: success, failure reason, violations, events, steps) must be
  identical whatever the device count, and the float fields are compared bitwise and by relative difference.

Physics steps/s = instances x samples x substeps / run time, compilation timed apart (first call minus a
second one). Multi-host: launched once per host with the standard variables set (see README), the script
calls `jax.distributed.initialize` first and `jax.devices()` spans every host.

    python benchmarks/scaling.py --per-device 16384 --total 65536 --steps 100 --json scaling.json
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python benchmarks/scaling.py --per-device 8 --total 32 --steps 20
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

DIFFICULTY_CYCLE = ("easy", "medium", "hard")


def instances(env, seed: int, count: int):
    """`count` instances; instance i depends only on (seed, i), its difficulty cycles easy/medium/hard."""
    from envs.tasks import sample_task

    base = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(count))
    per_difficulty = [jax.vmap(lambda k, d=d: sample_task(k, env.config.scene, d))(keys) for d in DIFFICULTY_CYCLE]
    which = jnp.arange(count) % len(DIFFICULTY_CYCLE)
    params = jax.tree.map(lambda *xs: jnp.select([which.reshape((-1,) + (1,) * (xs[0].ndim - 1)) == j
                                                  for j in range(len(xs))], xs), *per_difficulty)
    rollout_keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed + 1), i))(jnp.arange(count))
    return params, rollout_keys


def timed_run(rollout, params, keys):
    start = time.perf_counter()
    outcome, _ = rollout(params, keys)
    jax.block_until_ready(outcome)
    first = time.perf_counter() - start
    start = time.perf_counter()
    outcome, _ = rollout(params, keys)
    jax.block_until_ready(outcome)
    run = time.perf_counter() - start
    return jax.device_get(outcome), first - run, run


def compare_outcomes(a, b, rows: int) -> dict:
    """Bitwise identity, identity of every integer/bool field (the trial's verdict), and the largest relative
    difference of the float fields. XLA vectorises a different per-device batch differently, so strong
    scaling (fewer rows per device) can move a float by an ulp; weak scaling keeps the shape per device."""
    bitwise, discrete, worst = True, True, 0.0
    for x, y in zip(a, b):
        x, y = np.asarray(x)[:rows], np.asarray(y)[:rows]
        same = np.array_equal(x, y, equal_nan=True)
        bitwise &= same
        if np.issubdtype(x.dtype, np.floating):
            finite = np.isfinite(x) & np.isfinite(y)
            same_inf = np.array_equal(np.isfinite(x), np.isfinite(y)) and np.array_equal(x[~finite], y[~finite])
            discrete &= bool(same_inf)
            if finite.any():
                worst = max(worst, float(np.max(np.abs(x[finite] - y[finite]) / np.maximum(np.abs(x[finite]), 1e-12))))
        else:
            discrete &= same
    return dict(bitwise=bool(bitwise), verdicts=bool(discrete), max_relative_float_difference=worst)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-device", type=int, default=16384)
    parser.add_argument("--total", type=int, default=65536)
    parser.add_argument("--steps", type=int, default=100, help="control samples per trial (4 physics steps each)")
    parser.add_argument("--counts", type=int, nargs="+", default=None)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    from envs.insertion import EnvConfig, InsertionEnv
    from envs.rollout import make_batch_rollout
    from envs.sharding import batch_mesh, maybe_initialize_distributed
    from proposals import make_source

    distributed = maybe_initialize_distributed()
    devices = jax.devices()
    counts = args.counts or [2**i for i in range(len(devices).bit_length()) if 2**i <= len(devices)]
    for name, value in (("--per-device", args.per_device), ("--total", args.total), ("--steps", args.steps)):
        if value < 1:
            parser.error(f"{name} must be >= 1, got {value}")
    if any(not 1 <= k <= len(devices) for k in counts):
        parser.error(f"--counts must lie in [1, {len(devices)}] (the devices JAX sees), got {counts}")
    env = InsertionEnv(EnvConfig())
    source = make_source("oracle", env.config.shield)
    largest = max(max(counts) * args.per_device, args.total)
    params, keys = instances(env, args.seed, largest)
    substeps = env.config.substeps
    rows, reference = [], None
    for k in counts:
        rollout = make_batch_rollout(env, source, mesh=batch_mesh(devices[:k]), num_steps=args.steps)
        for mode, size in (("weak", k * args.per_device), ("strong", args.total)):
            batch = jax.tree.map(lambda x, n=size: x[:n], (params, keys))
            outcome, compile_s, run_s = timed_run(rollout, *batch)
            common = min(args.per_device, args.total)
            if reference is None:
                reference = outcome
            same = compare_outcomes(outcome, reference, common)
            rows.append(dict(devices=k, mode=mode, instances=size, compile_s=compile_s, run_s=run_s,
                             physics_steps_per_s=size * args.steps * substeps / run_s,
                             control_samples_per_s=size * args.steps / run_s, **same,
                             success_rate=float(np.mean(outcome.success))))
            print(f"{k:3d} devices {mode:6s} {size:8d} instances: {rows[-1]['physics_steps_per_s']:.3e} physics steps/s, "
                  f"run {run_s:.2f} s, compile {compile_s:.1f} s; first {common} trials: bitwise {same['bitwise']}, "
                  f"verdicts {same['verdicts']}, max rel. float diff {same['max_relative_float_difference']:.1e}",
                  flush=True)
    for row in rows:
        one = next(r for r in rows if r["devices"] == 1 and r["mode"] == row["mode"])
        k = row["devices"]
        row["efficiency"] = (one["run_s"] / row["run_s"] if row["mode"] == "weak"
                             else one["run_s"] / (k * row["run_s"]))
    for mode in ("weak", "strong"):
        print(f"{mode} scaling efficiency: " + ", ".join(f"{r['devices']}: {r['efficiency']:.2f}"
                                                        for r in rows if r["mode"] == mode))
    result = dict(machine=platform.node(), device_kind=devices[0].device_kind, platform=devices[0].platform,
                  device_count=len(devices), process_count=jax.process_count(), distributed=distributed,
                  jax=jax.__version__, steps=args.steps, per_device=args.per_device, total=args.total, rows=rows,
                  verdicts_identical=all(r["verdicts"] for r in rows),
                  weak_bitwise_identical=all(r["bitwise"] for r in rows if r["mode"] == "weak"))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(result, handle, indent=2)
    return 0 if result["verdicts_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
