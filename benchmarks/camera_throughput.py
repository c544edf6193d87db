"""Benchmark: the JAX camera (`envs.camera`) against batch size, with one environment control sample as the
baseline measured in the same run.

For each port count, image size, camera (overview, wrist) and batch size: one `jit(vmap(render_camera))`
call over a batch of reset instances (easy tasks, shuffled layouts), compilation timed separately, the
median of `--repeats` runs reported as frames/s, with the process CPU time per frame beside it (on a
shared machine the wall time includes waiting for a core; the CPU time does not) and XLA's temporary
buffer per instance (`compiled.memory_analysis()`).

Baseline, same run and scene: the environment under the nominal source, `--period` control samples
scanned in one jitted, vmapped call (`source.propose` then `InsertionEnv.step`), per sample per instance.
A camera at 10 Hz renders once per 25 samples of the 250 Hz loop, so

    camera share = (overview + wrist time per instance) / (25 x one sample's time per instance)

is what both views add to a rollout. `--rollout` measures that directly: the sweep's own
`envs.rollout.make_batch_rollout` (nominal source, `--rollout-steps` samples) with `EnvConfig(camera=...)`
and without it, same batch and keys, in the same run: trials/s of each and their ratio. `--all-at-once` also times `cast(..., all_at_once=True)` (every ray
against every geom in one block) against the scanned `cast`, and `--geoms-per-pass` sweeps that knob.

    python benchmarks/camera_throughput.py --json camera.json
    python benchmarks/camera_throughput.py --ports 6 --sizes 64 --batches 256 --geoms-per-pass 1 2 4 8 --all-at-once
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np


def _timed(compiled, *args, repeats: int):
    """(median wall s, median process CPU s) of `repeats` calls after one warm-up call."""
    jax.block_until_ready(compiled(*args))
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return float(np.median(walls)), float(np.median(cpus))


def _compile(fn, *args):
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    memory = compiled.memory_analysis()
    temp = getattr(memory, "temp_size_in_bytes", float("nan")) if memory is not None else float("nan")
    return compiled, time.perf_counter() - start, temp


def batch_of(env, batch: int, seed: int = 0):
    """(params, per-instance mjx.Model, reset states) for `batch` easy instances."""
    from envs.tasks import sample_tasks

    params = sample_tasks(jax.random.key(seed), batch, env.config.scene, "easy")
    states = jax.jit(jax.vmap(env.reset))(params, jax.random.split(jax.random.key(seed + 1), batch))
    models = jax.jit(jax.vmap(env.model))(params)
    return params, models, states


def camera_rows(env, sizes, batches, repeats, geoms_per_pass=None):
    from envs.camera import SceneCameras, render_camera

    rows = []
    for size in sizes:
        options = {} if geoms_per_pass is None else dict(geoms_per_pass=geoms_per_pass)
        cameras = SceneCameras.of(env.mj_model, width=size, height=size, **options)
        for batch in batches:
            _, models, states = batch_of(env, batch)
            for name in ("overview", "wrist"):
                render = jax.vmap(lambda m, d, name=name: render_camera(cameras, name, m, d))
                compiled, compile_s, temp = _compile(render, models, states.data)
                wall, cpu = _timed(compiled, models, states.data, repeats=repeats)
                rows.append(dict(ports=env.config.scene.num_ports, geoms=env.mj_model.ngeom, size=size,
                                 camera=name, batch=batch, geoms_per_pass=cameras.overview.geoms_per_pass,
                                 compile_s=compile_s, run_s=wall, cpu_s=cpu, frames_per_s=batch / wall,
                                 cpu_ms_per_frame=1e3 * cpu / batch, temp_bytes_per_instance=temp / batch))
                print(f"  ports {rows[-1]['ports']} {size:3d}x{size:<3d} {name:8s} batch {batch:5d}: "
                      f"{rows[-1]['frames_per_s']:9.0f} frames/s  {rows[-1]['cpu_ms_per_frame']:.3f} CPU ms/frame  "
                      f"compile {compile_s:.1f} s  temp {temp / batch / 1024:.0f} KiB/instance", flush=True)
    return rows


def all_at_once_rows(env, size, batch, repeats):
    """The scanned `cast` against the all-at-once (geoms, rays) block, same inputs."""
    from envs.camera import SceneCameras, cast

    cameras = SceneCameras.of(env.mj_model, width=size, height=size)
    _, models, states = batch_of(env, batch)
    rows = []
    for all_at_once in (False, True):
        def one(model, data, all_at_once=all_at_once):
            camera = cameras.overview_id
            return cast(cameras.overview, camera_pos=data.cam_xpos[camera], camera_xmat=data.cam_xmat[camera],
                        geom_types=cameras.geom_types, geom_size=model.geom_size, geom_xpos=data.geom_xpos,
                        geom_xmat=data.geom_xmat, geom_visible=model.geom_rgba[:, 3] > 0,
                        skip_geoms=cameras.skip_geoms, all_at_once=all_at_once)

        compiled, compile_s, temp = _compile(jax.vmap(one), models, states.data)
        wall, cpu = _timed(compiled, models, states.data, repeats=repeats)
        rows.append(dict(all_at_once=all_at_once, ports=env.config.scene.num_ports, size=size, batch=batch,
                         compile_s=compile_s, run_s=wall, cpu_ms_per_frame=1e3 * cpu / batch,
                         temp_bytes_per_instance=temp / batch))
        print(f"  cast {'all at once' if all_at_once else 'scanned   '} {size}x{size} batch {batch}: "
              f"{batch / wall:.0f} frames/s, {rows[-1]['cpu_ms_per_frame']:.3f} CPU ms/frame, "
              f"temp {temp / batch / 1024:.0f} KiB/instance", flush=True)
    return rows


def env_sample_rows(env, batches, period, repeats):
    """One control sample of the environment under the nominal source, per instance."""
    from envs.nominal import nominal_source

    source = nominal_source()
    rows = []
    for batch in batches:
        params, _, states = batch_of(env, batch)
        source_states = jax.vmap(source.init)(params)
        keys = jax.random.split(jax.random.key(3), batch)

        def samples(state, source_state, key):
            def body(carry, sample_key):
                state, source_state = carry
                proposal, source_state = source.propose(env.observe(state), sample_key, source_state)
                return (env.step(state, proposal), source_state), None

            (state, _), _ = jax.lax.scan(body, (state, source_state), jax.random.split(key, period))
            return state.metrics.depth

        compiled, compile_s, _ = _compile(jax.vmap(samples), states, source_states, keys)
        wall, cpu = _timed(compiled, states, source_states, keys, repeats=repeats)
        rows.append(dict(ports=env.config.scene.num_ports, batch=batch, period=period, compile_s=compile_s,
                         run_s=wall, samples_per_s=batch * period / wall,
                         cpu_ms_per_sample=1e3 * cpu / (batch * period)))
        print(f"  ports {rows[-1]['ports']} env.step batch {batch:5d}: {rows[-1]['samples_per_s']:9.0f} samples/s  "
              f"{rows[-1]['cpu_ms_per_sample']:.3f} CPU ms/sample  compile {compile_s:.1f} s", flush=True)
    return rows


def rollout_rows(ports, sizes, batches, steps, repeats):
    """Trials/s of the batched rollout without a camera (the baseline) and with one per image size."""
    from envs.camera import RolloutCamera
    from envs.insertion import EnvConfig, InsertionEnv
    from envs.nominal import nominal_source
    from envs.rollout import make_batch_rollout
    from envs.scene import SceneConfig
    from envs.tasks import sample_tasks

    rows = []
    for batch in batches:
        scene = SceneConfig(num_ports=ports)
        params = sample_tasks(jax.random.key(0), batch, scene, "easy")
        keys = jax.random.split(jax.random.key(1), batch)
        for size in [None, *sizes]:
            camera = None if size is None else RolloutCamera(width=size, height=size)
            env = InsertionEnv(EnvConfig(scene=scene, camera=camera))
            run = make_batch_rollout(env, nominal_source(), num_steps=steps)
            start = time.perf_counter()
            jax.block_until_ready(run(params, keys))
            first_s = time.perf_counter() - start
            wall, cpu = _timed(run, params, keys, repeats=repeats)
            rows.append(dict(ports=ports, batch=batch, size=size, steps=steps, first_call_s=first_s, run_s=wall,
                             cpu_s=cpu, trials_per_s=batch / wall))
        base = rows[-1 - len(sizes)]
        for row in rows[-len(sizes) - 1:]:
            row["ratio_to_no_camera"] = row["run_s"] / base["run_s"]
            print(f"  rollout ports {ports} batch {batch:5d} camera {row['size'] or '-':>4}: "
                  f"{row['trials_per_s']:8.2f} trials/s ({steps} samples)  x{row['ratio_to_no_camera']:.2f} "
                  f"the no-camera time  first call {row['first_call_s']:.0f} s", flush=True)
    return rows


def share_table(camera, env_rows, period) -> list:
    """Markdown rows: frames/s per camera and the camera's share of a rollout at one frame per `period`."""
    env_by = {(r["ports"], r["batch"]): r for r in env_rows}
    by = {(r["ports"], r["size"], r["batch"], r["camera"]): r for r in camera}
    lines = ["| ports (geoms) | image | batch | overview frames/s | wrist frames/s | env samples/s | "
             "both views / one sample (wall) | camera share at 1 frame per "
             f"{period} samples (wall; CPU) |", "|---|---|---|---|---|---|---|---|"]
    for (ports, size, batch, name), row in sorted(by.items()):
        if name != "overview" or (ports, batch) not in env_by:
            continue
        wrist, env = by[(ports, size, batch, "wrist")], env_by[(ports, batch)]
        views_s = (row["run_s"] + wrist["run_s"]) / batch
        views_cpu = (row["cpu_ms_per_frame"] + wrist["cpu_ms_per_frame"]) * 1e-3
        sample_s = env["run_s"] / (batch * env["period"])
        sample_cpu = env["cpu_ms_per_sample"] * 1e-3
        lines.append(f"| {ports} ({row['geoms']}) | {size}x{size} | {batch} | {row['frames_per_s']:.3g} | "
                     f"{wrist['frames_per_s']:.3g} | {env['samples_per_s']:.3g} | {views_s / sample_s:.2f} | "
                     f"{views_s / (period * sample_s):.3f}; {views_cpu / (period * sample_cpu):.3f} |")
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ports", type=int, nargs="+", default=[1, 6], help="ports in the scene (13 boxes each)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64], help="square image sizes, pixels")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--period", type=int, default=25, help="control samples per camera frame (250 Hz / 10 Hz)")
    parser.add_argument("--geoms-per-pass", type=int, nargs="*", default=[],
                        help="also sweep CameraConfig.geoms_per_pass (largest batch, largest size)")
    parser.add_argument("--all-at-once", action="store_true", help="also time the all-at-once cast")
    parser.add_argument("--skip-env", action="store_true", help="no environment baseline")
    parser.add_argument("--rollout", action="store_true",
                        help="also time make_batch_rollout with and without the camera (largest port count)")
    parser.add_argument("--rollout-steps", type=int, default=250, help="samples per trial for --rollout")
    parser.add_argument("--only-rollout", action="store_true", help="only the --rollout measurement")
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    for name in ("repeats", "period"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    if min(args.batches) < 1 or min(args.sizes) < 4 or min(args.ports) < 1:
        parser.error("--batches must be >= 1, --sizes >= 4 and --ports >= 1")

    import mujoco

    from envs.insertion import EnvConfig, InsertionEnv
    from envs.scene import SceneConfig

    info = dict(backend=jax.default_backend(), device=jax.devices()[0].device_kind, cpu=platform.processor()
                or platform.machine(), cpu_count=os.cpu_count(), jax=jax.__version__, mujoco=mujoco.__version__,
                date=time.strftime("%Y-%m-%d"), load_average_start=os.getloadavg())
    print(json.dumps(info))
    results = dict(info=info, camera=[], env=[], geoms_per_pass=[], all_at_once=[], rollout=[])
    if args.rollout or args.only_rollout:
        results["rollout"] = rollout_rows(max(args.ports), args.sizes, args.batches, args.rollout_steps, args.repeats)
    for ports in ([] if args.only_rollout else args.ports):
        env = InsertionEnv(EnvConfig(scene=SceneConfig(num_ports=ports)))
        print(f"scene: {ports} port(s), {env.mj_model.ngeom} geoms")
        results["camera"] += camera_rows(env, args.sizes, args.batches, args.repeats)
        for per_pass in args.geoms_per_pass:
            results["geoms_per_pass"] += camera_rows(env, [max(args.sizes)], [max(args.batches)], args.repeats,
                                                     geoms_per_pass=per_pass)
        if args.all_at_once:
            results["all_at_once"] += all_at_once_rows(env, max(args.sizes), max(args.batches), args.repeats)
        if not args.skip_env:
            results["env"] += env_sample_rows(env, args.batches, args.period, args.repeats)
    info["load_average_end"] = os.getloadavg()
    print()
    print("\n".join(share_table(results["camera"], results["env"], args.period)))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
