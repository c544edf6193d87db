"""Benchmark: the learned proposal model (PaCo-VLA) inside the batched sweep, against the oracle script on the
same sweep (the baseline, same run).

Both run `envs.rollout.make_batch_rollout` on the same family instances and keys with the checkpoint's
rollout camera (so the camera costs the same in both); the model's JAX forward pass runs inside the scan
at every control sample (`proposals.service.at_policy_rate` selects one in five under `vmap`). Reported:
trials/s and proposals/s (policy-rate proposals: 50 per simulated second per instance), the first call's
compile + run, and the ratio of the model's run time to the oracle's.

    python benchmarks/vla_throughput.py --batches 16 64 --steps 250 --json vla.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--steps", type=int, default=250, help="control samples per trial (250 Hz)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1:
        parser.error("--batches, --steps and --repeats must be >= 1")

    from envs.families import family_config
    from envs.insertion import InsertionEnv
    from envs.rollout import make_batch_rollout
    from experiments.controllers import trial_keys, trial_tasks
    from proposals import make_source
    from proposals.vla.generate import checkpoint_camera

    env = InsertionEnv(family_config(camera=checkpoint_camera()))
    info = dict(backend=jax.default_backend(), device=jax.devices()[0].device_kind,
                cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d"), load_average_start=os.getloadavg(), steps=args.steps,
                camera=[env.config.camera.width, env.config.camera.height, env.config.camera.rate_hz])
    print(json.dumps(info), flush=True)
    policy_hz = 50.0
    rows = []
    for batch in args.batches:
        params = jax.tree.map(jax.numpy.asarray, trial_tasks(2026, batch, env.config.scene))
        keys = trial_keys(2026, range(batch))
        for name in ("oracle", "paco-vla"):
            run = make_batch_rollout(env, make_source(name, env.config.shield), num_steps=args.steps)
            start = time.perf_counter()
            jax.block_until_ready(run(params, keys))
            first = time.perf_counter() - start
            walls = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                jax.block_until_ready(run(params, keys))
                walls.append(time.perf_counter() - start)
            wall = float(np.median(walls))
            proposals = batch * args.steps * env.config.control_dt_s * policy_hz
            rows.append(dict(source=name, batch=batch, run_s=wall, first_call_s=first, trials_per_s=batch / wall,
                             proposals_per_s=proposals / wall))
        oracle, model = rows[-2], rows[-1]
        model["ratio_to_oracle"] = model["run_s"] / oracle["run_s"]
        for row in (oracle, model):
            print(f"batch {batch:5d} {row['source']:9s}: {row['trials_per_s']:8.2f} trials/s "
                  f"{row['proposals_per_s']:9.0f} proposals/s  first call {row['first_call_s']:.0f} s"
                  + (f"  x{row['ratio_to_oracle']:.2f} the oracle's time" if "ratio_to_oracle" in row else ""),
                  flush=True)
    info["load_average_end"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(dict(info=info, rows=rows), handle, indent=2)


if __name__ == "__main__":
    main()
