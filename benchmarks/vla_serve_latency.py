"""The learned proposal model as the robot's proposal service: per-request latency, against the oracle's.

    python benchmarks/vla_serve_latency.py [--calls 500] [--rate-hz 30] [--size 160x120] [--out FILE.json]

Two servers in child processes, as `paco serve proposal` runs them: the learned source (`--plugin
experiments.vla_serve --source paco-vla --checkpoint CKPT`: torch on the CPU, one thread) and the oracle
script (`--source oracle`, the baseline: the same server, wire and client, a service of a few microseconds).
This process is the robot PC: it renders the twin's two cameras (160 x 120 D400 frames at the model's
mounts, as `paco robot run --cameras --camera-mounts` does) at several poses of the twin, and sends the same
observations with both frames (colour + aligned depth: 192 KB a request at 160 x 120) to both servers,
alternating call by call at `--rate-hz` (the vision client asks once per new 30 Hz frame), so both see the
same load. Timed with perf_counter around `RemoteService.__call__` (encode, send, server decode, the source
in its worker thread, encode, receive, decode, check). Also, without a socket: the learned source's own call
(`RobotVLA.propose_batch` of one request: resampling, inputs, the forward pass) and its forward pass alone.

Printed, and written as JSON (`--out`, default benchmarks/results/vla_serve_latency.json, with the load
average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.vla_serve import camera_mounts  # noqa: E402
from hardware import wire  # noqa: E402
from hardware.cameras import RGBDFrame  # noqa: E402
from hardware.remote_service import RemoteService, RemoteSettings  # noqa: E402
from hardware.serve_cli import READY_PREFIX  # noqa: E402
from hardware.twin import Twin, TwinTask  # noqa: E402
from hardware.twin_cameras import DEPTH_SCALE_M, open_rig  # noqa: E402
from paco_jax.constants import ORACLE_SCHEDULES  # noqa: E402
from paco_jax.observation import Observation, TaskTruth  # noqa: E402
from paco_jax.reporting import git_revision  # noqa: E402
from paco_jax.types import Schedule  # noqa: E402
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, read_metadata  # noqa: E402
from proposals.vla.robot_inputs import RobotVLA, checkpoint_geometry  # noqa: E402

INSTRUCTION = "careful, the part is hard plastic: put it into the red socket."


def stats(values_s) -> dict:
    ms = np.asarray(values_s, np.float64) * 1e3
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "n": int(ms.size)}


def start_server(*arguments: str):
    argv = [sys.executable, "-m", "hardware.serve_cli", "proposal", *arguments, "--port", "0", "--quiet",
            "--max-rate", "1000", "--burst", "100"]
    process = subprocess.Popen(argv, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                               text=True)
    ready, _, _ = select.select([process.stdout], [], [], 180.0)
    line = process.stdout.readline() if ready else ""
    if not line.startswith(READY_PREFIX):
        process.kill()
        raise RuntimeError(f"the server did not start: {line!r}")
    return process, line[len(READY_PREFIX):].split()[0]


def observations(size: tuple, count: int) -> list:
    """`count` observations of the twin at different poses, each with both cameras' frames at the model's mounts."""
    geometry = checkpoint_geometry(read_metadata(DEFAULT_CHECKPOINT), DEFAULT_CHECKPOINT)
    out = []
    rng = np.random.default_rng(7)
    for index in range(count):
        offset = (*rng.uniform(-0.002, 0.002, 2), float(rng.uniform(-0.002, 0.004)), *rng.uniform(-0.02, 0.02, 3))
        twin = Twin(TwinTask(start_offset=offset))
        rig = open_rig(twin, width=size[0], height=size[1], mounts=camera_mounts(geometry))
        stamp, poses, cameras = rig.snapshot()
        images = rig.render_snapshot(poses, cameras)
        frames = {role: RGBDFrame(role=role, sequence=index, device_frame_number=index, stamp_s=float(stamp),
                                  arrival_s=float(stamp), color=color, depth=depth, depth_scale_m=DEPTH_SCALE_M,
                                  intrinsics=rig.specs[role].intrinsics) for role, (color, depth) in images.items()}
        pose = twin.tcp_pose()
        out.append(Observation(
            time_s=np.float64(stamp), dt_s=np.float64(0.004), wrench=np.zeros(6), wrench_stamp_s=np.float64(stamp),
            pose=pose, reference=pose, port_position=np.zeros(6), port_velocity=np.zeros(6),
            theta=Schedule(*(np.asarray(p, float) for p in ORACLE_SCHEDULES[0])), stage=np.int32(index % 3),
            binding=np.int32(0 if index % 3 else -1), goal_reached=False, depth_estimate=0.01,
            governor_mode=np.int32(0), tank_energy=np.float64(1.0), believed_ports=twin.task.believed_port_m[None],
            port_present=np.ones(1, bool), program_target=np.int32(0), context_id=np.int32(0),
            truth=TaskTruth(np.int32(0), np.int32(1), np.float64(6.5), twin.task.believed_port_m[None]),
            frames=frames, frames_time_s=float(stamp), loop_time_s=float(stamp) + 0.02))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=500, help="requests per source (default 500)")
    parser.add_argument("--rate-hz", type=float, default=30.0, help="requests per second, both sources together")
    parser.add_argument("--size", default="160x120", help="the twin cameras' WIDTHxHEIGHT (default 160x120)")
    parser.add_argument("--poses", type=int, default=8, help="distinct twin poses rendered (default 8)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "vla_serve_latency.json")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    load_before = os.getloadavg()
    sent = observations(size, args.poses)
    servers = {"paco-vla": start_server("--plugin", "experiments.vla_serve", "--source", "paco-vla",
                                        "--checkpoint", str(DEFAULT_CHECKPOINT)),
               "oracle": start_server("--source", "oracle")}
    times = {name: [] for name in servers}
    valid = 0
    links = {}
    try:
        for name, (_, url) in servers.items():
            links[name] = RemoteService(url, name, settings=RemoteSettings(reply_timeout_s=5.0),
                                        instruction=INSTRUCTION).start()
            if not links[name].wait_connected(10.0):
                raise RuntimeError(f"no link to {name}: {links[name].state()}")
        for name, link in links.items():  # warm-up: first calls (the model's first forward, allocations)
            for obs in sent[:5]:
                link(obs)
        period = 1.0 / args.rate_hz
        next_call = time.perf_counter()
        for call in range(args.calls):
            for name, link in links.items():
                obs = sent[call % len(sent)]
                now = time.perf_counter()
                if now < next_call:
                    time.sleep(next_call - now)
                next_call = max(next_call + period, time.perf_counter())
                start = time.perf_counter()
                reply = link(obs)
                times[name].append(time.perf_counter() - start)
                if name == "paco-vla":
                    valid += bool(reply["binding_valid"])
        counters = {name: link.counters() for name, link in links.items()}
    finally:
        for link in links.values():
            link.close()
        for process, _ in servers.values():
            process.terminate()
            process.wait(10)
    # the learned source without a socket, in this process
    model = RobotVLA(DEFAULT_CHECKPOINT)
    local, forward = [], []
    for call in range(min(args.calls, 200)):
        obs = sent[call % len(sent)]._replace(truth=None)
        start = time.perf_counter()
        model.propose_batch([obs], [INSTRUCTION])
        local.append(time.perf_counter() - start)
        rows = [model.inputs(obs, INSTRUCTION)]
        start = time.perf_counter()
        model.forward(rows)
        forward.append(time.perf_counter() - start)
    result = {"round_trip": {name: stats(values) for name, values in times.items()},
              "paco_vla_in_process": {"propose_batch_of_one": stats(local), "forward_only": stats(forward)},
              "paco_vla_valid_replies": valid, "calls": args.calls, "rate_hz": args.rate_hz, "camera_size": size,
              "request_bytes": None, "counters": counters, "load_average_before": load_before,
              "load_average_after": os.getloadavg(), "git": git_revision(), "machine": platform.platform(),
              "cpus": os.cpu_count(), "torch_threads": 1, "instruction": INSTRUCTION}
    result["request_bytes"] = len(wire.encode_observation(1, sent[0], oracle=False, instruction=INSTRUCTION))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for name, row in result["round_trip"].items():
        print(f"round trip {name:9s}: median {row['median_ms']:.2f} ms, p95 {row['p95_ms']:.2f} ms, "
              f"p99 {row['p99_ms']:.2f} ms, max {row['max_ms']:.1f} ms ({row['n']} calls)")
    for name, row in result["paco_vla_in_process"].items():
        print(f"paco-vla in process, {name}: median {row['median_ms']:.2f} ms, p95 {row['p95_ms']:.2f} ms")
    print(f"request {result['request_bytes']} bytes; paco-vla valid (binding_valid) in {valid}/{args.calls}; load "
          f"{load_before[0]:.1f} -> {result['load_average_after'][0]:.1f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
