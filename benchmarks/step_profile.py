"""Benchmark: where one control sample of the insertion environment spends its time, phase by phase.

From a batch of states in contact (each instance's connector pushed into its port by the nominal source),
each phase of MJX's step is jitted and vmapped alone on the same data and timed:

* `kinematics`: kinematics, com, crb and the mass-matrix factor (smooth dynamics before collision);
* `collision`: the collision driver (box-box narrow phase over every candidate pair);
* `constraint`: constraint assembly (`make_constraint`: Jacobians, pyramidal rows);
* `velocity+actuation`: `fwd_velocity`, `fwd_actuation`, `fwd_acceleration`, sensors;
* `solve`: the constraint solver (Newton, its line search);
* `mjx.step`: the whole physics step as the environment takes it (`InsertionEnv.physics_step`: `mjx.step`, or
  the culled step with `--collide-pairs`), the baseline the phases are a share of;
* `shield`: `shield_step` alone on the same batch;
* `env.step`: one control sample as the rollout runs it (shield, admittance, 4 physics substeps).

Every figure is a share of `mjx.step` (or of `env.step`) measured in the same run on the same device.

    python benchmarks/step_profile.py --batches 1024 16384 --collide-pairs 0 -1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np


def _time(fn, *args, repeats=5):
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - start)
    return float(np.median(runs))


def contact_states(env, batch: int, settle_steps: int):
    """A batch of env states whose connectors are in their ports (contacts active)."""
    from envs.nominal import nominal_source
    from envs.tasks import sample_tasks

    params = sample_tasks(jax.random.key(1), batch, env.config.scene, "easy")
    keys = jax.random.split(jax.random.key(2), batch)
    source = nominal_source()

    from envs.rollout import rollout

    def run(p, k):
        state, _, _ = rollout(env, p, k, source, num_steps=settle_steps, record=False)
        return state

    return jax.jit(jax.vmap(run))(params, keys)


def phases(env, states, repeats):
    from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver, sensor

    from envs import contact

    models = jax.vmap(env.model)(states.params)
    data = states.data

    def kinematics(m, d):
        for fn in (smooth.kinematics, smooth.com_pos, smooth.camlight, smooth.tendon, smooth.crb,
                   smooth.tendon_armature, smooth.factor_m):
            d = fn(m, d)
        return d

    def rest(m, d):
        d = smooth.transmission(m, d)
        d = sensor.sensor_pos(m, d)
        d = forward.fwd_velocity(m, d)
        d = sensor.sensor_vel(m, d)
        d = forward.fwd_actuation(m, d)
        return forward.fwd_acceleration(m, d)

    vm = lambda fn: jax.jit(jax.vmap(fn))  # noqa: E731
    pairs = env.config.scene.pairs_collided
    collide = (collision_driver.collision if pairs == 0 else
               lambda m, d: contact._collision(m, d, env.index.peg_geom, pairs))  # what the environment's step runs
    d1 = vm(kinematics)(models, data)
    d2 = vm(collide)(models, d1)
    d3 = vm(constraint.make_constraint)(models, d2)
    d4 = vm(rest)(models, d3)
    result = {
        "kinematics": _time(vm(kinematics), models, data, repeats=repeats),
        "collision": _time(vm(collide), models, d1, repeats=repeats),
        "constraint": _time(vm(constraint.make_constraint), models, d2, repeats=repeats),
        "velocity+actuation": _time(vm(rest), models, d3, repeats=repeats),
        "solve": _time(vm(solver.solve), models, d4, repeats=repeats),
        "mjx.step": _time(vm(env.physics_step), models, data, repeats=repeats),
        "ncon": int(np.asarray(d2._impl.contact.dist).shape[-1]),
        "nefc": int(np.asarray(d3._impl.efc_J).shape[-2]),
        "active_contacts_mean": float(np.mean(np.sum(np.asarray(d2._impl.contact.dist) < 0, axis=-1))),
    }
    return result


def env_and_shield(env, states, repeats):
    from envs.interface import for_source
    from envs.nominal import nominal_source
    from paco_jax.shield import shield_step

    source = nominal_source()
    source_state = jax.vmap(lambda state: source.init(for_source(source, env.observe(state)), None))(states)

    def one(state, ss, key):
        out, _ = source.propose(env.observe(state), key, ss)
        return env.step(state, out)

    keys = jax.random.split(jax.random.key(3), states.time_s.shape[0])
    env_s = _time(jax.jit(jax.vmap(one)), states, source_state, keys, repeats=repeats)

    def shield_only(state, key):
        out, _ = source.propose(env.observe(state), key, scripted)
        inputs = env._shield_input(state.shield, out, state.wrench, state.wrench_stamp_s, state.port_position,
                                   state.port_velocity,
                                   state.time_s, state.params.context_id, env.config.scene.num_ports)
        return shield_step(env.config.shield, state.shield, inputs)

    scripted = jax.tree.map(lambda x: x[0], source_state)
    shield_s = _time(jax.jit(jax.vmap(shield_only)), states, keys, repeats=repeats)
    return {"env.step": env_s, "shield": shield_s}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--settle-steps", type=int, default=300, help="control samples before timing (in the port by then)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--collide-pairs", type=int, nargs="+", default=[-1],
                        help="SceneConfig.collide_pairs, each profiled in turn (0: every pair; -1: the scene's default)")
    parser.add_argument("--json")
    args = parser.parse_args(argv)

    import dataclasses

    from envs.insertion import EnvConfig, InsertionEnv
    from envs.scene import SceneConfig

    info = dict(backend=jax.default_backend(), device=jax.devices()[0].device_kind, jax=jax.__version__,
                date=time.strftime("%Y-%m-%d"))
    print(json.dumps(info), flush=True)
    rows = []
    for pairs, batch in [(p, b) for p in args.collide_pairs for b in args.batches]:
        env = InsertionEnv(EnvConfig(scene=dataclasses.replace(SceneConfig(), collide_pairs=pairs)))
        states = contact_states(env, batch, args.settle_steps)
        row = dict(batch=batch, pairs_collided=env.config.scene.pairs_collided, **phases(env, states, args.repeats),
                   **env_and_shield(env, states, args.repeats))
        step = row["mjx.step"]
        shares = {k: row[k] / step for k in ("kinematics", "collision", "constraint", "velocity+actuation", "solve")}
        row["shares_of_mjx_step"] = shares
        row["physics_share_of_env_step"] = env.config.substeps * step / row["env.step"]
        row["shield_share_of_env_step"] = row["shield"] / row["env.step"]
        rows.append(row)
        print(f"pairs collided {row['pairs_collided'] or 'all'}, batch {batch}: mjx.step {step * 1e3:.3f} ms "
              f"({batch / step:.3g} physics steps/s), env.step "
              f"{row['env.step'] * 1e3:.3f} ms; shares of mjx.step: "
              + ", ".join(f"{k} {v:.2f}" for k, v in shares.items())
              + f"; 4 substeps = {row['physics_share_of_env_step']:.2f} of env.step, shield "
              f"{row['shield_share_of_env_step']:.3f}; ncon {row['ncon']}, nefc {row['nefc']}, active contacts "
              f"{row['active_contacts_mean']:.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(dict(info=info, rows=rows), handle, indent=2)


if __name__ == "__main__":
    main()
