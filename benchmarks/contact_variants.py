"""Benchmark: contact and solver settings of the insertion scene, each against the current scene in one run.

For each variant (a set of `envs.scene.SceneConfig` changes; "current" is the scene as the code builds it):

* speed: one jitted, vmapped batch of whole nominal-source trials (`--trials` per difficulty, easy, medium and
  hard, under the full shield, through `envs.sharding.make_batch_rollout`), timed on its second call (the
  first compiles); every sample steps the physics whether the trial is done or not, so physics steps/s is
  batch x samples x substeps / time;
* what the physics decides: the same trials' outcomes (success, the failure, depth, peak force), and the oracle
  script's on seeded semantic-family instances (`--oracle-trials` each of binding, material and recovery, in the
  families' six-slot scene), trial by trial against "current": how many successes change, and by how much
  depth and peak force move.

"current" runs first and again last, so the drift of a loaded machine between the two bounds what a ratio
means. Variants are `name` (a built-in below) or `name:field=value,...` (SceneConfig fields).

`--interleave R` measures speed only, for a machine whose load drifts: every variant's rollout of `--batch`
easy instances x `--steps` samples (as `env_throughput.py` runs it) is compiled first, then timed once per
round, variant after variant, for R rounds; each round's ratio to the first variant is taken within the
round (seconds apart), and the median over rounds is reported with its range.

    python benchmarks/contact_variants.py --variants all_pairs current ls3 iter2 mcp16 elliptic all_pairs
    python benchmarks/contact_variants.py --interleave 5 --batch 256 --steps 100 --variants all_pairs current
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

BUILT_IN = {
    "current": {},
    "ls3": dict(line_search_iterations=3),
    "ls2": dict(line_search_iterations=2),
    "iter3": dict(solver_iterations=3),
    "iter2": dict(solver_iterations=2),
    "mcp16": dict(max_contact_points=16),
    "mcp24": dict(max_contact_points=24),
    "elliptic": dict(cone="elliptic"),
    "all_pairs": dict(collide_pairs=0),
    "pairs8": dict(collide_pairs=8),
    "pairs6": dict(collide_pairs=6),
    "pairs4": dict(collide_pairs=4),
}


def parse_variant(text: str):
    name, _, rest = text.partition(":")
    if not rest:
        if name not in BUILT_IN:
            raise ValueError(f"variant {name!r}: not one of {sorted(BUILT_IN)} and no field=value list")
        return name, dict(BUILT_IN[name])
    changes = {}
    from envs.scene import SceneConfig
    fields = {f.name: f.type for f in dataclasses.fields(SceneConfig)}
    for item in rest.split(","):
        key, _, value = item.partition("=")
        if key not in fields:
            raise ValueError(f"variant {name!r}: {key!r} is not a SceneConfig field")
        default = getattr(SceneConfig(), key)
        changes[key] = type(default)(value) if not isinstance(default, bool) else value in ("1", "true", "True")
    return name, changes


def nominal_params(scene, trials: int, seed: int):
    from envs.tasks import sample_tasks

    parts = [sample_tasks(jax.random.fold_in(jax.random.key(seed), i), trials, scene, difficulty)
             for i, difficulty in enumerate(("easy", "medium", "hard"))]
    params = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    return params, jax.random.split(jax.random.key(seed + 1), 3 * trials)


def oracle_params(trials: int, seed: int):
    from envs.families import instance_rng, sample_instance, stack_instances

    instances = [sample_instance(instance_rng(seed, index), family, "medium")
                 for family_index, family in enumerate(("binding", "material", "recovery"))
                 for index in range(family_index * trials, (family_index + 1) * trials)]
    params = jax.tree.map(jnp.asarray, stack_instances(instances))
    return params, jax.random.split(jax.random.key(seed + 2), len(instances))


def summary(outcome) -> dict:
    o = jax.device_get(outcome)
    return dict(success=np.asarray(o.success).astype(bool), failure=np.asarray(o.failure),
                depth=np.asarray(o.depth), peak_force=np.asarray(o.peak_force),
                violations=np.asarray(o.passivity_violations), overflow=np.asarray(o.contact_overflow))


def against(result: dict, base: dict) -> dict:
    changed = int(np.sum(result["success"] != base["success"]))
    return dict(success=int(result["success"].sum()), trials=int(result["success"].size), success_changed=changed,
                failure_changed=int(np.sum(result["failure"] != base["failure"])),
                max_depth_change_mm=float(np.max(np.abs(result["depth"] - base["depth"])) * 1e3),
                median_peak_force_change=float(np.median(np.abs(result["peak_force"] - base["peak_force"])
                                                         / np.maximum(base["peak_force"], 1e-3))),
                violations=int(result["violations"].sum()),
                overflow_trials=int(np.sum(result["overflow"] > 0)), overflow_substeps=int(result["overflow"].sum()))


def run_variant(changes: dict, args) -> dict:
    from envs.families import family_config
    from envs.insertion import EnvConfig, InsertionEnv
    from envs.nominal import nominal_source
    from envs.rollout import make_batch_rollout
    from envs.scene import SceneConfig
    from mujoco import mjx
    from proposals.oracle import oracle_source

    env = InsertionEnv(EnvConfig(scene=dataclasses.replace(SceneConfig(), **changes)))
    params, keys = nominal_params(env.config.scene, args.trials, args.seed)
    rollout = make_batch_rollout(env, nominal_source())
    start = time.perf_counter()
    jax.block_until_ready(rollout(params, keys))
    first = time.perf_counter() - start
    start = time.perf_counter()
    nominal, _ = rollout(params, keys)
    jax.block_until_ready(nominal)
    run_s = time.perf_counter() - start
    batch = keys.shape[0]
    steps = batch * env.config.max_steps * env.config.substeps
    result = dict(changes=changes, batch=batch, samples=env.config.max_steps, run_s=run_s, compile_s=first - run_s,
                  physics_steps_per_s=steps / run_s, nominal=summary(nominal))
    data = mjx.make_data(env.mj_model)
    result.update(ncon=int(data._impl.contact.dist.shape[0]), nefc=int(data._impl.efc_J.shape[0]))
    if args.oracle_trials:
        base_family = family_config()
        family_env = InsertionEnv(dataclasses.replace(
            base_family, scene=dataclasses.replace(base_family.scene, **changes)))
        o_params, o_keys = oracle_params(args.oracle_trials, args.seed)
        oracle, _ = make_batch_rollout(family_env, oracle_source())(o_params, o_keys)
        result["oracle"] = summary(oracle)
    return result


def interleaved(variants, args) -> list:
    from envs.insertion import EnvConfig, InsertionEnv
    from envs.nominal import nominal_source
    from envs.rollout import make_batch_rollout
    from envs.scene import SceneConfig
    from envs.tasks import sample_tasks

    runs = []
    for name, changes in variants:
        env = InsertionEnv(EnvConfig(scene=dataclasses.replace(SceneConfig(), **changes)))
        params = sample_tasks(jax.random.key(1), args.batch, env.config.scene, "easy")
        keys = jax.random.split(jax.random.key(2), args.batch)
        rollout = make_batch_rollout(env, nominal_source(), num_steps=args.steps)
        start = time.perf_counter()
        jax.block_until_ready(rollout(params, keys))
        print(f"{name}: compiled and ran once in {time.perf_counter() - start:.0f} s "
              f"(pairs collided {env.config.scene.pairs_collided or 'all'})", flush=True)
        runs.append((name, changes, lambda r=rollout, p=params, k=keys: jax.block_until_ready(r(p, k)),
                     args.batch * args.steps * env.config.substeps))
    seconds = np.zeros((args.interleave, len(runs)))
    for round_ in range(args.interleave):
        for i, (_, _, run, _) in enumerate(runs):
            start = time.perf_counter()
            run()
            seconds[round_, i] = time.perf_counter() - start
        print(f"round {round_}: " + ", ".join(f"{runs[i][0]} {seconds[round_, i]:.1f} s" for i in range(len(runs))),
              flush=True)
    rows = []
    for i, (name, changes, _, steps) in enumerate(runs):
        ratio = seconds[:, 0] / seconds[:, i]  # > 1: faster than the first variant in the same round
        rows.append(dict(name=name, changes=changes, physics_steps_per_s=float(steps / np.median(seconds[:, i])),
                         ratio=float(np.median(ratio)), ratio_min=float(ratio.min()), ratio_max=float(ratio.max()),
                         seconds=seconds[:, i].tolist()))
        print(f"{name:12s} {json.dumps(changes):48s} {rows[-1]['physics_steps_per_s']:.3g} steps/s (median), "
              f"x{rows[-1]['ratio']:.2f} [{rows[-1]['ratio_min']:.2f}, {rows[-1]['ratio_max']:.2f}] over "
              f"{args.interleave} rounds", flush=True)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["current", "ls3", "iter2", "mcp16", "elliptic", "current"])
    parser.add_argument("--trials", type=int, default=16, help="nominal-source trials per difficulty")
    parser.add_argument("--oracle-trials", type=int, default=8, help="oracle trials per family (0: none)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--interleave", type=int, default=0, help="speed only: rounds of interleaved timings")
    parser.add_argument("--batch", type=int, default=256, help="--interleave: easy instances per rollout")
    parser.add_argument("--steps", type=int, default=100, help="--interleave: control samples per rollout")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    if args.trials < 1 or args.oracle_trials < 0:
        parser.error("--trials must be >= 1 and --oracle-trials >= 0")
    variants = [parse_variant(v) for v in args.variants]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    info = dict(backend=jax.default_backend(), device=jax.devices()[0].device_kind,
                cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d %H:%M"), commit=commit, trials_per_difficulty=args.trials,
                oracle_trials_per_family=args.oracle_trials, load_average=os.getloadavg())
    print(json.dumps(info), flush=True)
    if args.interleave:
        rows = interleaved(variants, args)
        if args.json:
            with open(args.json, "w") as handle:
                json.dump(dict(info=info, interleave=args.interleave, batch=args.batch, steps=args.steps, rows=rows),
                          handle, indent=2)
        return
    results, base = [], None
    for name, changes in variants:
        result = run_variant(changes, args)
        base = base or result
        row = dict(name=name, changes=changes, ncon=result["ncon"], nefc=result["nefc"],
                   physics_steps_per_s=result["physics_steps_per_s"],
                   ratio=result["physics_steps_per_s"] / base["physics_steps_per_s"], run_s=result["run_s"],
                   compile_s=result["compile_s"], nominal=against(result["nominal"], base["nominal"]),
                   load_average=os.getloadavg()[0])
        if "oracle" in result:
            row["oracle"] = against(result["oracle"], base["oracle"])
        results.append(row)
        line = (f"{name:10s} {json.dumps(changes):45s} {row['physics_steps_per_s']:.3g} steps/s, x{row['ratio']:.2f}"
                f" (ncon {row['ncon']}, nefc {row['nefc']}, compile {row['compile_s']:.0f} s, load {row['load_average']:.1f}); nominal "
                f"{row['nominal']['success']}/{row['nominal']['trials']} ({row['nominal']['success_changed']} changed,"
                f" depth {row['nominal']['max_depth_change_mm']:.3f} mm, peak force "
                f"{100 * row['nominal']['median_peak_force_change']:.1f}%, overflow in {row['nominal']['overflow_trials']})")
        if "oracle" in row:
            line += (f"; oracle {row['oracle']['success']}/{row['oracle']['trials']} "
                     f"({row['oracle']['success_changed']} changed, violations {row['oracle']['violations']}, "
                     f"overflow in {row['oracle']['overflow_trials']})")
        print(line, flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(dict(info=info, rows=results), handle, indent=2)


if __name__ == "__main__":
    main()
