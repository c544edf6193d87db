"""The remote proposal service over loopback: round-trip latency, and what it does to the 250 Hz loop.

    python benchmarks/remote_latency.py [--calls 1000] [--rate-hz 50] [--seconds 20] [--drivers] [--out FILE.json]

The server runs in a child process (`python -m hardware.serve_cli proposal --source oracle`), as it would on
the GPU box; this process is the robot PC.

1. Round trip of one proposal: `RemoteService.__call__` (encode, send, server decode, source call in its
   worker thread, encode, receive, decode, check) timed with perf_counter, `--calls` calls paced at
   `--rate-hz` (the loop asks at 50 Hz), without frames and with the camera payload of two 64x64x4 uint8
   views (32 KiB, in the observation's `frames`); the in-process call of the same service, and the codec
   plus the service without a socket, for reference.
2. The loop's period error: oracle-script trials back to back on the real-time twin (in-process physics thread, or
   `--drivers`: pyaubo_sdk and the KWR75B driver against the emulators in a child process) through
   `hardware.loop.run_trial` with the recorder writing, alternating trial by trial between the in-process
   `AsyncClient` and `RemoteAsyncClient` (same run, same tasks), `--seconds` of each. Reported per client:
   |period - 4 ms| p50/p99/max, overruns, accepted proposals per second; and the ratio remote / in-process.

Printed, and written as JSON (`--out`, default benchmarks/results/remote_latency.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hardware import wire  # noqa: E402
from hardware.loop import LoopContext, LoopSettings, ShieldSupervisor, pose_metrics, run_trial  # noqa: E402
from hardware.recorder import TrialRecorder, read_trial  # noqa: E402
from hardware.remote_service import RemoteAsyncClient, RemoteService  # noqa: E402
from hardware.robot_runs import (DirectTwinSession, EmulatedTwinSession, prefer_the_loop_thread,  # noqa: E402
                                 run_calibration, twin_task_for, twin_trial_task)
from hardware.serve_cli import READY_PREFIX, SERVED_CONFIG  # noqa: E402
from hardware.sources import METHODS, AsyncClient  # noqa: E402
from paco_jax.observation import Observation, TaskTruth  # noqa: E402
from paco_jax.types import Schedule  # noqa: E402

SPEC = METHODS["oracle"]  # the served source of the same name is its service (hardware.served_sources)


def percentiles(values, scale=1e3) -> dict:
    values = np.asarray(values, dtype=np.float64) * scale
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max()), "n": int(values.size)}


def start_server(max_rate: float):
    argv = [sys.executable, "-m", "hardware.serve_cli", "proposal", "--source", "oracle", "--port", "0", "--quiet",
            "--max-rate", str(max_rate), "--burst", "100"]
    process = subprocess.Popen(argv, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                               text=True)
    ready, _, _ = select.select([process.stdout], [], [], 30.0)
    line = process.stdout.readline() if ready else ""
    if not line.startswith(READY_PREFIX):
        process.kill()
        raise SystemExit(f"the proposal server did not start: {line!r}")
    return process, line[len(READY_PREFIX):].split()[0]


def observation(time_s: float, frames=None) -> Observation:
    """An oracle's observation as the loop builds it (`hardware.loop.source_observation`), with `frames`."""
    return Observation(
        time_s=np.float64(time_s), dt_s=np.float64(0.004), wrench=np.array([0.5, -0.2, 1.0, 0, 0, 0]),
        wrench_stamp_s=np.float64(time_s), pose=np.array([0.001, 0.0, 0.004, 0.0, 0.0, 0.0]),
        reference=np.array([0.0, 0.0, 0.004, 0.0, 0.0, 0.0]), port_position=np.zeros(6), port_velocity=np.zeros(6),
        theta=Schedule(np.ones(6), np.full(6, 120.0), np.full(6, 300.0)), stage=np.int32(1), binding=np.int32(0),
        goal_reached=False, depth_estimate=-0.004, governor_mode=np.int32(0), tank_energy=np.float64(10.0),
        believed_ports=np.zeros((1, 3)), port_present=np.ones(1, bool), program_target=np.int32(0), context_id=np.int32(0),
        truth=TaskTruth(np.int32(0), np.int32(1), np.float64(8.0), np.zeros((1, 3))), frames=frames)


def round_trips(url: str, calls: int, rate_hz: float, frames) -> dict:
    remote = RemoteService(url, "oracle", instruction="insert the connector into the port" if frames else None).start()
    if not remote.wait_connected(10.0):
        raise SystemExit(f"no connection: {remote.state()}")
    period = 1.0 / rate_hz
    times = []
    try:
        for _ in range(20):  # warm-up
            remote(observation(time.monotonic(), frames))
        next_call = time.perf_counter()
        for _ in range(calls):
            next_call += period
            pause = next_call - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            start = time.perf_counter()
            remote(observation(time.monotonic(), frames))
            times.append(time.perf_counter() - start)
        counters = remote.counters()
    finally:
        remote.close()
    return {**percentiles(times), "replies": counters["replies"], "timeouts": counters["timeouts"]}


def in_process_calls(calls: int) -> dict:
    service = SPEC.make_service(SERVED_CONFIG)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        service(observation(time.monotonic()))
        times.append(time.perf_counter() - start)
    return percentiles(times)


def codec_costs(calls: int, frames) -> dict:
    """The message format alone (no socket): observation encode + decode, reply encode + decode, in us."""
    service = SPEC.make_service(SERVED_CONFIG)
    out = {}
    for name, images in (("no_frames", None), ("two_64x64x4_frames", frames)):
        times, size = [], 0
        for index in range(calls):
            start = time.perf_counter()
            data = wire.encode_observation(index, observation(1.0, images), oracle=True)
            request = wire.decode_observation(data, oracle=True)
            reply = wire.decode_reply(wire.encode_proposal(index, service(request.observation)))
            times.append(time.perf_counter() - start)
            size = len(data)
        out[name] = {**percentiles(times, 1e6), "observation_bytes": size, "reply_bytes": len(
            wire.encode_proposal(0, reply.proposal))}
    return out


def loop_comparison(url: str, seconds: float, drivers: bool) -> dict:
    spec = SPEC
    first = twin_task_for(2026, 0)
    session = EmulatedTwinSession(first) if drivers else DirectTwinSession("realtime", first)
    prefer_the_loop_thread()  # as `paco robot run` does
    settings = LoopSettings(sensor_offset_in_tcp_m=session.sensor_offset_in_tcp_m, max_consecutive_overruns=10**6)
    remote = RemoteService(url, "oracle").start()
    if not remote.wait_connected(10.0):
        raise SystemExit(f"no connection: {remote.state()}")
    figures = {kind: {"periods": [], "overruns": 0, "accepted": 0, "seconds": 0.0, "trials": 0, "stops": {}}
               for kind in ("in-process", "remote")}
    try:
        calibration = run_calibration(session, settings)
        with tempfile.TemporaryDirectory() as folder:
            index = 0
            while min(f["seconds"] for f in figures.values()) < seconds:
                twin_task = twin_task_for(2026, index // 2)
                kind = "in-process" if index % 2 == 0 else "remote"
                session.reset(twin_task)
                task = twin_trial_task(twin_task)
                context = LoopContext(dataclasses.replace(settings, max_time_s=4.0), task, calibration,
                                      ShieldSupervisor(settings.shield), pose_metrics(task), privileged=True)
                client = (AsyncClient(spec.make_service(settings.shield), source_id=spec.source_id,
                                      context_id=task.context_id)
                          if kind == "in-process" else
                          RemoteAsyncClient(remote, source_id=spec.source_id, context_id=task.context_id))
                path = Path(folder) / f"trial-{index:04d}.trial"
                with TrialRecorder(path, {"trial_id": path.stem, "method": spec.record_name}) as recorder:
                    result = run_trial(session.robot, session.sensor, client, context, session.pacer(settings),
                                       recorder=recorder)
                samples = read_trial(path).samples
                f = figures[kind]
                f["periods"].extend(samples["loop_period_s"][1:].tolist())
                f["overruns"] += result.overruns
                f["accepted"] += int(samples["accepted"].sum())
                f["seconds"] += float(samples["time_s"][-1] - samples["time_s"][0])
                f["trials"] += 1
                f["stops"][result.stop_reason] = f["stops"].get(result.stop_reason, 0) + 1
                index += 1
    finally:
        remote.close()
        session.close()
    report = {}
    for kind, f in figures.items():
        error = np.abs(np.asarray(f["periods"]) - settings.dt_s)
        report[kind] = {"trials": f["trials"], "samples": len(f["periods"]) + f["trials"],
                        "period_error_ms": percentiles(error), "overruns": f["overruns"],
                        "accepted_per_s": f["accepted"] / f["seconds"], "stops": f["stops"]}
    local, far = report["in-process"]["period_error_ms"], report["remote"]["period_error_ms"]
    report["ratio_remote_over_in_process"] = {q: far[q] / local[q] if local[q] else float("nan")
                                              for q in ("p50", "p99", "max")}
    report["path"] = session.description
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1000, help="round trips per payload (default 1000)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="round trips per second (default 50)")
    parser.add_argument("--seconds", type=float, default=20.0, help="loop seconds per client (default 20)")
    parser.add_argument("--drivers", action="store_true", help="the loop through pyaubo_sdk and the KWR75B driver")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "remote_latency.json")
    args = parser.parse_args(argv)
    if not (1 <= args.calls <= 10**6 and 0 < args.rate_hz <= 10_000 and 0 < args.seconds <= 3600):
        parser.error("--calls in [1, 1e6], --rate-hz in (0, 1e4], --seconds in (0, 3600]")
    load_before = os.getloadavg()  # the VM may be shared: say how busy it was
    process, url = start_server(max_rate=max(100.0, 2 * args.rate_hz))
    try:
        rng = np.random.default_rng(0)
        frames = {"wrist": rng.integers(0, 256, (64, 64, 4), dtype=np.uint8),
                  "scene": rng.integers(0, 256, (64, 64, 4), dtype=np.uint8)}
        report = {
            "benchmark": "remote_latency", "url": url, "source": "oracle", "rate_hz": args.rate_hz,
            "round_trip_ms": {"no_frames": round_trips(url, args.calls, args.rate_hz, None),
                              "two_64x64x4_frames": round_trips(url, args.calls, args.rate_hz, frames)},
            "in_process_call_ms": in_process_calls(args.calls),
            "codec_and_service_us": codec_costs(args.calls, frames),
            "loop": loop_comparison(url, args.seconds, args.drivers),
            "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                        "cpus": os.cpu_count(), "load_average_before": load_before, "load_average_after": os.getloadavg()},
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
    finally:
        process.terminate()
        process.wait(10)
    text = json.dumps(report, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
