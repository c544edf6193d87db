"""Loop timing at 250 Hz against the digital twin in real time, and the numpy shield's latency in the same run.

    python benchmarks/loop_timing.py [--seconds 60] [--drivers] [--out FILE.json]

Runs PaCo insertion trials back to back on the real-time twin for `--seconds` (a new trial starts when one
ends; the first sample of each trial has no period and is left out) through `hardware.loop.run_trial` with
its recorder writing to a temporary folder, so the figures include everything the deployed loop does. By
default the twin is in-process (`TwinRobot`, `TwinSensor`, its physics thread); `--drivers` goes through
`pyaubo_sdk` -> `AuboRobot` and `KWR75B` against the emulators backed by the twin in a child process.

Reported: loop period p50/p99/max and its error against 4 ms (p50/p99/max of |period - 4 ms|), overruns
(samples whose compute exceeded the period, plus late wake-ups), and `shield_step` latency p50/p99/max
timed around each call. Printed, and written as JSON (`--out`, default benchmarks/results/loop_timing.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hardware.loop import LoopContext, LoopSettings, ShieldSupervisor, pose_metrics, run_trial  # noqa: E402
from hardware.recorder import TrialRecorder, read_trial  # noqa: E402
from hardware.robot_runs import (DirectTwinSession, EmulatedTwinSession, prefer_the_loop_thread,  # noqa: E402
                                run_calibration, twin_task_for, twin_trial_task)
from hardware.sources import METHODS, AsyncClient  # noqa: E402


class TimedShieldSupervisor(ShieldSupervisor):
    """`ShieldSupervisor` that records the wall time of every `shield_step` call."""

    def __init__(self, config, latencies: list):
        super().__init__(config)
        self.latencies = latencies

    def step(self, state, inputs):
        start = time.perf_counter()
        output = super().step(state, inputs)
        self.latencies.append(time.perf_counter() - start)
        return output


def percentiles(values, scale=1e3) -> dict:
    values = np.asarray(values, dtype=np.float64) * scale
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max()), "n": int(values.size)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="how long to run (default 60)")
    parser.add_argument("--drivers", action="store_true", help="through pyaubo_sdk and the KWR75B driver")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "loop_timing.json")
    args = parser.parse_args(argv)
    if not 0 < args.seconds <= 3600:
        parser.error(f"--seconds must be in (0, 3600], got {args.seconds}")

    spec = METHODS["oracle"]
    first = twin_task_for(2026, 0)
    session = EmulatedTwinSession(first) if args.drivers else DirectTwinSession("realtime", first)
    prefer_the_loop_thread()
    settings = LoopSettings(sensor_offset_in_tcp_m=session.sensor_offset_in_tcp_m, max_consecutive_overruns=10**6)
    latencies, periods, overruns, stops, trials = [], [], 0, {}, 0
    try:
        calibration = run_calibration(session, settings)
        deadline = time.monotonic() + args.seconds
        with tempfile.TemporaryDirectory() as folder:
            while time.monotonic() < deadline:
                twin_task = twin_task_for(2026, trials)
                session.reset(twin_task)
                task = twin_trial_task(twin_task)
                remaining = max(0.1, deadline - time.monotonic())
                trial_settings = dataclasses.replace(settings, max_time_s=min(4.0, remaining))
                context = LoopContext(trial_settings, task, calibration,
                                      TimedShieldSupervisor(settings.shield, latencies), pose_metrics(task))
                client = AsyncClient(spec.make_service(settings.shield), source_id=spec.source_id, context_id=task.context_id)
                path = Path(folder) / f"trial-{trials:04d}.trial"
                with TrialRecorder(path, {"trial_id": path.stem, "method": spec.record_name}) as recorder:
                    result = run_trial(session.robot, session.sensor, client, context, session.pacer(settings),
                                       recorder=recorder)
                samples = read_trial(path).samples
                periods.extend(samples["loop_period_s"][1:].tolist())
                overruns += result.overruns
                stops[result.stop_reason] = stops.get(result.stop_reason, 0) + 1
                trials += 1
    finally:
        session.close()
    period_error = np.abs(np.asarray(periods) - settings.dt_s)
    report = {
        "benchmark": "loop_timing", "path": session.description, "seconds": args.seconds, "trials": trials,
        "samples": len(periods) + trials, "stop_reasons": stops,
        "loop_period_ms": percentiles(periods), "loop_period_error_ms": percentiles(period_error),
        "overruns": overruns, "shield_step_us": percentiles(latencies, 1e6),
        "goal": {"p99_period_error_ms": 0.5, "shield_step_us": 100.0},
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine(),
                    "cpus": __import__("os").cpu_count()},
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    text = json.dumps(report, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
