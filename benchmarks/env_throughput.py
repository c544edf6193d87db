"""Benchmark: the MJX insertion environment under the full shield, against C MuJoCo on the same machine.

For each batch size, one jitted, vmapped rollout of `--steps` control samples (4 physics substeps each) of
easy instances under the nominal source, with the whole shield in the loop; reported as physics steps/s
and control samples/s (compilation timed separately). In the same run:

* the shield alone: `shield_step` vmapped over the same batch and scanned over the same samples, so
  `shield share` = shield time / environment time says what the shield costs of a step;
* the baseline: C MuJoCo's multi-threaded `mujoco.rollout` (one MjData per core) of the same scene and
  instance, open loop (a descent into the port, so the contacts are there), physics steps/s;
* memory: the environment state's bytes per instance, and on an accelerator the peak device memory of the
  largest batch divided by its size.

    python benchmarks/env_throughput.py --batches 256 1024 4096 --steps 250 --json out.json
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


def _timed(fn, *args, repeats: int):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_and_first = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - start)
    return compile_and_first, float(np.median(runs))


def environment_rate(env, batch: int, steps: int, repeats: int):
    from envs.nominal import nominal_source
    from envs.tasks import sample_tasks

    from envs.rollout import make_batch_rollout

    params = sample_tasks(jax.random.key(1), batch, env.config.scene, "easy")
    keys = jax.random.split(jax.random.key(2), batch)
    batch_rollout = make_batch_rollout(env, nominal_source(), num_steps=steps)  # what sweeps run (CPU: chunked)
    rollout = lambda p, k: batch_rollout(p, k)[0]  # noqa: E731
    first, run = _timed(rollout, params, keys, repeats=repeats)
    outcome = jax.device_get(rollout(params, keys))
    state = jax.eval_shape(jax.vmap(env.reset), params, keys)
    state_bytes = sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(state)
                      if hasattr(x, "dtype") and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)) / batch
    return dict(compile_s=first - run, run_s=run, state_bytes_per_instance=float(state_bytes),
                inserted=float(np.mean(outcome.depth >= 0.0045)), violations=int(outcome.passivity_violations.sum()))


def shield_rate(env, batch: int, steps: int, repeats: int):
    """The shield alone over the same batch and samples, with inputs like the environment's."""
    from paco_jax.constants import COMPLIANT
    from paco_jax.shield import shield_init, shield_step
    from paco_jax.types import Proposal, Schedule, ShieldInput

    config, dtype = env.config.shield, env.dtype
    theta = Schedule(*(jnp.asarray(v, dtype) for v in COMPLIANT))

    def one(key):
        def body(state, k):
            t = state.governor.hold_elapsed_s * 0 + k.astype(dtype) * config.dt_s
            noise = jax.random.normal(jax.random.key(0), (6,), dtype) * 0.1
            proposal = Proposal(present=jnp.asarray(True), binding=jnp.int32(0), target_offset=jnp.zeros(3, dtype),
                                stage=jnp.int32(1),
                                recovery_cue=jnp.asarray(False), theta=theta, issued_s=t, received_s=t,
                                context_id=jnp.int32(0), binding_valid=jnp.asarray(True), source_id=jnp.int32(1))
            inputs = ShieldInput(proposal=proposal, wrench=noise + key, wrench_stamp_s=t, position=noise * 1e-3,
                                 velocity=noise * 1e-2, state_stamp_s=t, time_s=t, dt_s=jnp.asarray(config.dt_s, dtype),
                                 context_id=jnp.int32(0), num_bindings=jnp.int32(1))
            state, trace = shield_step(config, state, inputs)
            # Everything the environment consumes from the trace, so none of the shield is optimised away.
            used = (trace.margin_min + trace.velocity_scale + trace.tank_energy + trace.stage + trace.binding
                    + jnp.sum(trace.theta.mass + trace.theta.damping + trace.theta.stiffness))
            return state, used
        _, used = jax.lax.scan(body, shield_init(config, dtype), jnp.arange(steps))
        return used.sum()

    run = jax.jit(jax.vmap(one))
    first, seconds = _timed(run, jnp.linspace(0, 1, batch, dtype=dtype), repeats=repeats)
    return dict(compile_s=first - seconds, run_s=seconds)


def c_mujoco_rate(env, steps: int, batch: int, threads: int):
    """C MuJoCo `rollout` of the same instance, open loop, one MjData per thread."""
    import mujoco
    from mujoco import rollout

    from envs.insertion import c_model_with_params
    from envs.tasks import nominal_task

    params = nominal_task(env.config.scene)
    model = c_model_with_params(env, params)
    data = mujoco.MjData(model)
    start = np.zeros(6)
    start[2] = env.config.reference.hover_height_m - 0.03
    data.qpos[:6] = start
    data.mocap_pos[:] = np.asarray(env.mocap_positions(params, 0.0, params.target_port))
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    nstep = steps * env.config.substeps
    descent = np.linspace(start[2], start[2] - 0.012, nstep)  # into the port and onto its floor
    control = np.zeros((batch, nstep, model.nu))
    control[:, :, 2] = descent
    control[:, :, 0] = np.linspace(-2e-4, 2e-4, batch)[:, None]  # each trajectory slightly off axis
    datas = [mujoco.MjData(model) for _ in range(threads)]
    initial = np.tile(state, (batch, 1))
    rollout.rollout(model, datas, initial, control[:, :10])  # warm the thread pool
    begin = time.perf_counter()
    rollout.rollout(model, datas, initial, control)
    seconds = time.perf_counter() - begin
    return dict(run_s=seconds, physics_steps_per_s=batch * nstep / seconds, batch=batch, threads=threads)


def main(argv=None):
    from envs.scene import SceneConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 1024, 4096])
    parser.add_argument("--steps", type=int, default=250, help="control samples per rollout (4 physics steps each)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-chamfer", action="store_true", help="5 boxes per port instead of 13")
    parser.add_argument("--max-contact-points", type=int, default=-1)
    parser.add_argument("--collide-pairs", type=int, default=SceneConfig.collide_pairs,
                        help="collide only the k collider boxes nearest the connector (envs.contact; 0: every pair)")
    parser.add_argument("--solver-iterations", type=int, default=SceneConfig.solver_iterations)
    parser.add_argument("--ls-iterations", type=int, default=SceneConfig.line_search_iterations)
    parser.add_argument("--cone", choices=("pyramidal", "elliptic"), default=SceneConfig.cone)
    parser.add_argument("--c-batch", type=int, default=1024)
    parser.add_argument("--c-threads", type=int, default=os.cpu_count())
    parser.add_argument("--skip-shield", action="store_true")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    for name in ("steps", "repeats", "c_batch", "c_threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if min(args.batches) < 1:
        parser.error("--batches must be >= 1")

    from envs.insertion import EnvConfig, InsertionEnv

    scene = SceneConfig(chamfered=not args.no_chamfer, max_contact_points=args.max_contact_points,
                        collide_pairs=args.collide_pairs, solver_iterations=args.solver_iterations,
                        line_search_iterations=args.ls_iterations, cone=args.cone)
    env = InsertionEnv(EnvConfig(scene=scene))
    device = jax.devices()[0]
    info = dict(backend=jax.default_backend(), device=device.device_kind, devices=len(jax.devices()),
                cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), jax=jax.__version__,
                chamfered=not args.no_chamfer, max_contact_points=args.max_contact_points,
                collide_pairs=args.collide_pairs, solver_iterations=args.solver_iterations,
                line_search_iterations=args.ls_iterations, cone=args.cone, steps=args.steps,
                date=time.strftime("%Y-%m-%d"), ncon_pairs=int(env.mj_model.ngeom))
    print(json.dumps(info))
    baseline = c_mujoco_rate(env, args.steps, args.c_batch, args.c_threads)
    print(f"C MuJoCo rollout ({baseline['threads']} threads, batch {baseline['batch']}): "
          f"{baseline['physics_steps_per_s']:.3g} physics steps/s")
    rows = []
    for batch in args.batches:
        result = environment_rate(env, batch, args.steps, args.repeats)
        physics = batch * args.steps * env.config.substeps / result["run_s"]
        row = dict(batch=batch, **result, physics_steps_per_s=physics,
                   control_samples_per_s=batch * args.steps / result["run_s"],
                   vs_c_mujoco=physics / baseline["physics_steps_per_s"])
        if not args.skip_shield:
            shield = shield_rate(env, batch, args.steps, args.repeats)
            row["shield_run_s"] = shield["run_s"]
            row["shield_share"] = shield["run_s"] / result["run_s"]
        if device.platform != "cpu":
            stats = device.memory_stats() or {}
            row["peak_device_bytes_per_instance"] = stats.get("peak_bytes_in_use", 0) / batch
        rows.append(row)
        print(f"batch {batch:6d}: {physics:.3g} physics steps/s, {row['control_samples_per_s']:.3g} samples/s, "
              f"{row['vs_c_mujoco']:.2f}x C MuJoCo, shield share {row.get('shield_share', float('nan')):.3f}, "
              f"compile {result['compile_s']:.1f} s, inserted {result['inserted']:.2f}, "
              f"state {result['state_bytes_per_instance'] / 1024:.1f} KiB/instance", flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(dict(info=info, c_mujoco=baseline, rows=rows), handle, indent=2)


if __name__ == "__main__":
    main()
