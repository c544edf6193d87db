"""Benchmark: `shield_step` samples/s against batch size, with the numpy port as the same-run baseline.

    python benchmarks/shield_throughput.py                       # CPU sizes
    python benchmarks/shield_throughput.py --max-log2 24 --json out.json   # on a GPU

Three figures, all on the adversarial inputs of Table 1 (top), float32:

* step: `jit(vmap(shield_step))` called once per batch (state donated), so Python dispatch is included;
* scan: `steps` samples inside one `lax.scan` per call, the clock and every timestamp advancing each
  sample, the state carried on the device and the trace reduced (its margin minimum), the way a rollout
  runs the shield;
* numpy: the port in `hardware/shield_np.py`, one sample per call (p50/p99 latency) on the adversarial
  stream and on a steady robot-like stream (valid data, a fresh proposal every 5th sample, latched in
  between), and broadcast over a batch (its best throughput). Pin it to one core with `taskset -c 1`.

The ratio reported is JAX scan samples/s over numpy batched samples/s, both measured in this run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.adversarial import sample_batch
from paco_jax.config import ShieldConfig
from paco_jax.shield import shield_step

CONFIG = ShieldConfig()


def _tiled_batch(n: int, base_log2: int = 18):
    """`n` adversarial (state, input) pairs: a 2^18 sample tiled (generation at 2^24 costs more than the bench)."""
    base = min(n, 1 << base_log2)
    states, inputs = jax.jit(lambda k: sample_batch(CONFIG, k, base))(jax.random.key(2026))
    reps = n // base
    tile = lambda x: jnp.tile(x, (reps,) + (1,) * (x.ndim - 1))  # noqa: E731
    return jax.tree.map(tile, states), jax.tree.map(tile, inputs)


def _timed(fn, *args, repeats):
    out = fn(*args)
    jax.block_until_ready(out)
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


def bench_step(n: int, repeats: int) -> dict:
    states, inputs = _tiled_batch(n)
    step = jax.jit(jax.vmap(lambda s, i: shield_step(CONFIG, s, i)))
    start = time.perf_counter()
    jax.block_until_ready(step(states, inputs))
    compile_s = time.perf_counter() - start
    seconds = _timed(lambda s, i: step(s, i)[0], states, inputs, repeats=repeats)
    return {"mode": "step", "batch": n, "samples_per_s": n / seconds, "seconds_per_call": seconds,
            "compile_s": compile_s}


def bench_scan(n: int, steps: int, repeats: int) -> dict:
    states, inputs = _tiled_batch(n)
    dt = jnp.asarray(CONFIG.dt_s, inputs.time_s.dtype)

    def advance(inputs, k):
        shift = k.astype(dt.dtype) * dt
        p = inputs.proposal
        return inputs._replace(time_s=inputs.time_s + shift, wrench_stamp_s=inputs.wrench_stamp_s + shift,
                               state_stamp_s=inputs.state_stamp_s + shift,
                               proposal=p._replace(issued_s=p.issued_s + shift, received_s=p.received_s + shift))

    @jax.jit
    def rollout(states, inputs):
        def body(carry, k):
            state, worst = carry
            state, trace = jax.vmap(lambda s, i: shield_step(CONFIG, s, i))(state, advance(inputs, k))
            return (state, jnp.minimum(worst, jnp.min(trace.margin_min))), None
        (state, worst), _ = jax.lax.scan(body, (states, jnp.asarray(jnp.inf, dt.dtype)), jnp.arange(steps))
        return state.tank_energy, worst

    start = time.perf_counter()
    jax.block_until_ready(rollout(states, inputs))
    compile_s = time.perf_counter() - start
    seconds = _timed(rollout, states, inputs, repeats=repeats)
    return {"mode": "scan", "batch": n, "steps": steps, "samples_per_s": n * steps / seconds,
            "seconds_per_call": seconds, "compile_s": compile_s}


def bench_numpy(batch: int, single_calls: int) -> list[dict]:
    from hardware import shield_np

    states, inputs = jax.device_get(jax.jit(lambda k: sample_batch(CONFIG, k, batch))(jax.random.key(2026)))
    one = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    samples = [(one(states, i), one(inputs, i)) for i in range(min(batch, 4096))]
    for state, inp in samples[:200]:
        shield_np.shield_step(CONFIG, state, inp)
    latencies = np.empty(single_calls)
    for call in range(single_calls):
        state, inp = samples[call % len(samples)]
        start = time.perf_counter_ns()
        shield_np.shield_step(CONFIG, state, inp)
        latencies[call] = time.perf_counter_ns() - start
    shield_np.shield_step(CONFIG, states, inputs)
    start = time.perf_counter()
    repeats = 5
    for _ in range(repeats):
        shield_np.shield_step(CONFIG, states, inputs)
    batched_s = (time.perf_counter() - start) / repeats
    return [{"mode": "numpy-single", "batch": 1, "p50_us": float(np.percentile(latencies, 50)) / 1e3,
             "p99_us": float(np.percentile(latencies, 99)) / 1e3, "max_us": float(latencies.max()) / 1e3,
             "samples_per_s": 1e9 / float(np.mean(latencies))},
            {"mode": "numpy-batch", "batch": batch, "samples_per_s": batch / batched_s}]


def bench_numpy_steady(calls: int) -> dict:
    """The robot's case: 250 Hz, a fresh proposal every 5th sample (50 Hz), latched in between, valid data."""
    from hardware import shield_np
    from paco_jax.types import Proposal, Schedule, ShieldInput

    rng = np.random.default_rng(2026)
    state = shield_np.shield_init(CONFIG, np.float64)
    missing = shield_np.missing_proposal(np.float64)
    dt = CONFIG.dt_s
    latencies = np.empty(calls)
    for call in range(calls + 500):
        now = 1.0 + call * dt
        if call % 5 == 0:
            theta = Schedule(rng.uniform(0.5, 3.0, 6), rng.uniform(20, 300, 6), rng.uniform(50, 1500, 6))
            proposal = Proposal(np.True_, np.int32(0), np.zeros(3), np.int32(min(call // 2000, 3)), np.False_, theta,
                                np.float64(now - 0.02), np.float64(now - 0.005), np.int32(7), np.True_,
                                np.int32(1))
        else:
            proposal = missing
        inputs = ShieldInput(proposal, rng.normal(0, 2, 6), np.float64(now - 0.002), rng.uniform(-1e-3, 1e-3, 6),
                             rng.uniform(-1e-2, 1e-2, 6), np.float64(now - 0.002), np.float64(now), np.float64(dt),
                             np.int32(7), np.int32(3))
        start = time.perf_counter_ns()
        state, _ = shield_np.shield_step(CONFIG, state, inputs)
        if call >= 500:
            latencies[call - 500] = time.perf_counter_ns() - start
    return {"mode": "numpy-steady", "batch": 1, "p50_us": float(np.percentile(latencies, 50)) / 1e3,
            "p99_us": float(np.percentile(latencies, 99)) / 1e3, "max_us": float(latencies.max()) / 1e3,
            "samples_per_s": 1e9 / float(np.mean(latencies))}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--min-log2", type=int, default=10)
    parser.add_argument("--max-log2", type=int, default=18)
    parser.add_argument("--scan-steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--numpy-batch", type=int, default=1 << 16)
    parser.add_argument("--numpy-calls", type=int, default=20000)
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    device = jax.devices()[0]
    header = {"backend": jax.default_backend(), "device": getattr(device, "device_kind", str(device)),
              "jax": jax.__version__, "host": platform.node(), "cpus": os.cpu_count(),
              "date": time.strftime("%Y-%m-%d")}
    print(json.dumps(header))
    results = bench_numpy(args.numpy_batch, args.numpy_calls) + [bench_numpy_steady(args.numpy_calls)]
    for row in results:
        print(json.dumps(row), flush=True)
    numpy_batch_rate = results[1]["samples_per_s"]
    for log2 in range(args.min_log2, args.max_log2 + 1, 2):
        for row in (bench_step(1 << log2, args.repeats), bench_scan(1 << log2, args.scan_steps, args.repeats)):
            row["x_numpy_batch"] = row["samples_per_s"] / numpy_batch_rate
            results.append(row)
            print(json.dumps(row), flush=True)
    print()
    print(f"| mode | batch | samples/s | x numpy batch | compile s | device: {header['device']} |")
    print("|---|---|---|---|---|---|")
    for row in results:
        extra = f"p50 {row['p50_us']:.1f} us, p99 {row['p99_us']:.1f} us" if "p50_us" in row else ""
        print(f"| {row['mode']} | {row['batch']} | {row['samples_per_s']:.3g} | {row.get('x_numpy_batch', 1):.3g} | "
              f"{row.get('compile_s', 0):.1f} | {extra} |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"header": header, "results": results}, handle, indent=1)


if __name__ == "__main__":
    main()
