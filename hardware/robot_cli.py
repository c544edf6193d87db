"""`paco robot calibrate|run|report`: the deployment paths, on the real arm or on the digital twin.

Owns the option checking (every bad option is named with its accepted forms before any work starts), the
device sessions (`EmulatedTwinSession`: the real AUBO and KWR75B drivers against emulators backed by the
twin; `DirectTwinSession`: the twin in-process; `AuboSession`: the arm), the trial plan (seeded tasks,
paired over methods) and the three commands. No JAX.

    paco robot calibrate --robot twin --out DIR            fit bias and tool load from 7 static poses
    paco robot run --robot twin --method all --trials 10   paired trials, one record per trial
    paco robot report --out DIR                            Table 4 from DIR/trials

How `--robot twin` reaches the real driver code (the default; `--direct` skips it). An
`hardware.aubo_emulator.EmulatorProcess` is spawned with `hardware.twin.TwinBackend` as its backend: in
that child process the twin steps in real time on its own clock (1 kHz against time.monotonic), the AUBO
controller emulator answers the vendor SDK from it, and an `FTEmulator` streams its flange reading as KWR75B
frames over TCP. This process runs `hardware.aubo.AuboRobot` (pyaubo_sdk's RpcClient, port-30004 JSON-RPC)
and `hardware.kwr75b.KWR75B` (the frame parser) against them, and the loop paces itself in real time: a
trial takes its real duration (about 1-4 s). Trials reset the twin through the emulator's control pipe.
Lock-step cannot cross the process boundary without changing what the drivers see, so `--fast` needs
`--direct`, where the loop advances the twin 4 physics steps per sample and the clock is simulated time.

Layout of `--out DIR`: `calibration.json`, `trials/<method>-<index>.trial`, `report/table4_real_robot.*`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
import urllib.parse
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from hardware.calibration import Calibration, calibrate
from hardware.loop import (LockstepPacer, LoopContext, LoopSettings, RealtimePacer, TrialTask, collect_static_poses,
                           make_supervisor, pose_metrics, run_trial, static_pose_set)
from hardware.recorder import TrialRecorder
from hardware.sources import METHODS, AsyncClient, LockstepClient, method, method_names

ROBOT_FORMS = "twin or aubo://HOST[:PORT]"
FT_FORMS = "twin, serial:///dev/ttyUSB0[?baud=N] or tcp://HOST[:PORT]"
DEFAULT_OUT = Path("robot_runs")
CALIBRATION_FILE = "calibration.json"
TRIALS_DIR = "trials"
REPORT_DIR = "report"
MAX_TRIALS = 10_000


class UsageError(Exception):
    """A bad option: the message names it and what it accepts."""


# ---------------------------------------------------------------------------------------------- options

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paco robot", description="Real-robot deployment: calibrate, run trials, "
                                     "report Table 4 (on the AUBO-i5 + KWR75B or on the digital twin).")
    commands = parser.add_subparsers(dest="action", required=True)
    for name, text in (("calibrate", "fit the F/T bias and tool load from static poses and save it"),
                       ("run", "run insertion trials and write one record per trial"),
                       ("report", "print Table 4 from the trial records")):
        sub = commands.add_parser(name, help=text)
        sub.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"run folder (default {DEFAULT_OUT})")
        if name == "report":
            continue
        sub.add_argument("--robot", default="twin", help=f"the arm: {ROBOT_FORMS} (default twin)")
        sub.add_argument("--ft", default=None, help=f"the F/T sensor: {FT_FORMS} (default twin with --robot twin)")
        sub.add_argument("--direct", action="store_true",
                         help="twin only: in-process robot and sensor instead of the real drivers over emulators")
        pace = sub.add_mutually_exclusive_group()
        pace.add_argument("--realtime", dest="pace", action="store_const", const="realtime",
                          help="twin: run on the wall clock (the default through the drivers)")
        pace.add_argument("--fast", dest="pace", action="store_const", const="fast",
                          help="twin with --direct: lock-step, simulated time (the default with --direct)")
        sub.add_argument("--site", type=Path, default=None, help="aubo only: JSON site file (workspace box, port "
                         "position, task rotation, calibration home pose)")
        sub.add_argument("--seed", default="2026", help="seed of the trial plan (integer >= 0, default 2026)")
        if name == "run":
            sub.add_argument("--method", action="append", default=None,
                             help=f"{' | '.join(METHODS)} | all (repeatable; default all)")
            sub.add_argument("--trials", default="10", help="trials per method (integer >= 1, default 10)")
            sub.add_argument("--max-time", default="4.0", help="seconds per trial before a timeout (default 4.0)")
            sub.add_argument("--max-overruns", default="5",
                             help="deadline overruns in a row that stop a trial (integer >= 1, default 5)")
    return parser


@dataclasses.dataclass(frozen=True)
class Options:
    action: str
    out: Path
    robot: str = "twin"
    aubo_host: Optional[str] = None
    aubo_port: Optional[int] = None
    ft: str = "twin"
    direct: bool = False
    pace: str = "realtime"
    site: Optional[Path] = None
    seed: int = 2026
    methods: tuple = ()
    trials: int = 10
    max_time_s: float = 4.0
    max_overruns: int = 5


def _integer(option: str, text: str, low: int, high: int) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"{option} must be an integer in [{low}, {high}], got {text!r}") from None
    if not low <= value <= high:
        raise UsageError(f"{option} must be an integer in [{low}, {high}], got {value}")
    return value


def check_options(args: argparse.Namespace) -> Options:
    """Every option checked before any work; a bad one raises UsageError naming it and the accepted forms."""
    if args.action == "report":
        return Options(action="report", out=args.out)
    robot, host, port = args.robot, None, None
    if robot != "twin":
        parts = urllib.parse.urlsplit(robot)
        try:
            port = parts.port
        except ValueError:
            raise UsageError(f"--robot {robot!r}: the port must be an integer in [1, 65535]; accepted: {ROBOT_FORMS}") from None
        if parts.scheme != "aubo" or not parts.hostname or parts.path not in ("", "/") or parts.query:
            raise UsageError(f"--robot {robot!r} is not understood; accepted: {ROBOT_FORMS}")
        host, robot = parts.hostname, "aubo"
    ft = args.ft if args.ft is not None else ("twin" if robot == "twin" else None)
    if ft is None:
        raise UsageError(f"--ft is required with --robot aubo://...; accepted: {FT_FORMS.replace('twin, ', '')}")
    if ft != "twin":
        from hardware.kwr75b import transport_from_url
        try:
            transport_from_url(ft)
        except ValueError as error:
            raise UsageError(f"--ft: {error}") from None
    if robot == "twin" and ft != "twin":
        raise UsageError(f"--ft {ft!r} reads a real sensor, which cannot sit on the twin; with --robot twin use --ft twin")
    if robot == "aubo" and ft == "twin":
        raise UsageError("--ft twin needs --robot twin; a real arm needs a real sensor: "
                         "--ft serial:///dev/ttyUSB0 or tcp://HOST:8886")
    if args.direct and robot != "twin":
        raise UsageError("--direct applies to --robot twin only (the in-process twin instead of the drivers)")
    if robot == "aubo" and args.pace == "fast":
        raise UsageError("--fast applies to the twin only: the arm runs on the wall clock")
    if robot == "twin" and not args.direct and args.pace == "fast":
        raise UsageError("--fast needs --direct: through the real drivers the twin runs on the wall clock (--realtime)")
    if robot == "aubo" and args.site is None:
        raise UsageError("--site FILE is required with --robot aubo://... (workspace box, port position, home pose)")
    if robot == "twin" and args.site is not None:
        raise UsageError("--site applies to --robot aubo://... only")
    if robot == "aubo":
        load_site(args.site)
    pace = args.pace or ("fast" if args.direct else "realtime")
    seed = _integer("--seed", args.seed, 0, 2**32 - 1)
    options = dict(action=args.action, out=args.out, robot=robot, aubo_host=host, aubo_port=port, ft=ft,
                   direct=bool(args.direct), pace=pace, site=args.site, seed=seed)
    if args.action == "run":
        try:
            methods = tuple(method_names(args.method or ["all"]))
        except ValueError as error:
            raise UsageError(f"--method: {error} (or all)") from None
        trials = _integer("--trials", args.trials, 1, MAX_TRIALS)
        try:
            max_time = float(args.max_time)
        except ValueError:
            raise UsageError(f"--max-time must be a number of seconds in (0, 600], got {args.max_time!r}") from None
        if not (math.isfinite(max_time) and 0 < max_time <= 600):
            raise UsageError(f"--max-time must be a number of seconds in (0, 600], got {args.max_time!r}")
        options.update(methods=methods, trials=trials, max_time_s=max_time,
                       max_overruns=_integer("--max-overruns", args.max_overruns, 1, 10_000))
    _check_out(args.out)
    return Options(**options)


def _check_out(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / ".paco-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise UsageError(f"--out {folder} is not a writable folder: {error.strerror or error}") from None


# ---------------------------------------------------------------------------------------------- site (arm)

SITE_FIELDS = {"workspace_low": (3,), "workspace_high": (3,), "port_position": (3,), "task_rotation_vector": (3,),
               "home_pose": (6,), "sensor_offset_in_tcp_m": (3,)}


def load_site(path: Path) -> dict:
    """The arm's site file: every field of `SITE_FIELDS`, finite, of its shape; raises UsageError naming it."""
    try:
        fields = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise UsageError(f"--site {path}: cannot read it as JSON ({error})") from None
    if not isinstance(fields, dict):
        raise UsageError(f"--site {path}: expected a JSON object with {sorted(SITE_FIELDS)}")
    missing = sorted(set(SITE_FIELDS) - set(fields))
    if missing:
        raise UsageError(f"--site {path}: missing field(s) {missing}; needs {sorted(SITE_FIELDS)}")
    site = {}
    for name, shape in SITE_FIELDS.items():
        try:
            value = np.asarray(fields[name], dtype=np.float64)
        except (TypeError, ValueError):
            value = np.full(1, np.nan)
        if value.shape != shape or not np.all(np.isfinite(value)):
            raise UsageError(f"--site {path}: {name} must be {shape[0]} finite numbers, got {fields[name]!r}")
        site[name] = value
    if not np.all(site["workspace_low"] < site["workspace_high"]):
        raise UsageError(f"--site {path}: workspace_low must be below workspace_high on every axis")
    return site


# ---------------------------------------------------------------------------------------------- trial plan

def twin_task_for(seed: int, index: int):
    """The twin task of pair `index`: clearance, chamfer, belief error and start offset drawn from
    `seed` and `index` (so every method of a pair gets the same one)."""
    from hardware.twin import TwinTask

    rng = np.random.default_rng([seed, index])
    return TwinTask(clearance_m=float(rng.uniform(0.0003, 0.0006)), chamfer_m=float(rng.uniform(0.0004, 0.0008)),
                    belief_error_m=(*rng.uniform(-0.0006, 0.0006, 2), 0.0),
                    start_offset=(*rng.uniform(-0.001, 0.001, 2), float(rng.uniform(-0.001, 0.001)),
                                  *rng.uniform(-0.02, 0.02, 3)))


def twin_trial_task(task) -> TrialTask:
    from envs.scene import MATERIALS

    port = np.asarray(task.port_position_m)
    return TrialTask(believed_ports=task.believed_port_m[None], metrics_port=port,
                     workspace_low=port - np.array([0.03, 0.03, 0.012]), workspace_high=port + np.array([0.03, 0.03, 0.05]),
                     material=task.material, material_force_limit_n=MATERIALS[task.material].force_limit_n)


# ---------------------------------------------------------------------------------------------- sessions

class DirectTwinSession:
    """The twin in-process: `TwinRobot` and `TwinSensor`; lock-step (`fast`) or a real-time physics thread."""

    description = "twin (in-process)"

    def __init__(self, pace: str, task=None):
        from hardware.twin import Twin, TwinRobot, TwinSensor

        self.twin = Twin(task) if task is not None else Twin()
        self.realtime = pace == "realtime"
        if self.realtime:
            self.twin.start_realtime()
        self.robot, self.sensor = TwinRobot(self.twin), TwinSensor(self.twin)
        self.robot.connect()
        self.sensor.start()
        self.sensor_offset_in_tcp_m = tuple(self.twin.sensor_offset_in_tcp_m)

    def pacer(self, settings: LoopSettings):
        return RealtimePacer(settings.dt_s, settings.spin_s) if self.realtime else LockstepPacer(self.twin)

    def reset(self, task) -> None:
        self.twin.reset(task)

    def calibration_home(self) -> np.ndarray:
        return self.twin.tcp_pose() + np.array([0.0, 0.0, 0.016, 0.0, 0.0, 0.0])

    def close(self) -> None:
        self.sensor.stop()
        self.robot.close()
        self.twin.stop_realtime()


def _workspace(task) -> tuple:
    port = np.asarray(task.port_position_m)
    return port - np.array([0.04, 0.04, 0.015]), port + np.array([0.04, 0.04, 0.07])


class EmulatedTwinSession:
    """The real drivers against emulators backed by the twin (see the module docstring)."""

    description = "twin via pyaubo_sdk + KWR75B driver (emulated controller and sensor)"
    realtime = True

    def __init__(self, task=None, *, ft_faults=None, request_timeout_s: float = 0.01):
        from hardware.aubo import AuboRobot
        from hardware.aubo_emulator import EmulatorProcess
        from hardware.kwr75b import open_sensor
        from hardware.twin import TwinBackend, TwinTask

        task = task if task is not None else TwinTask()
        self.process = EmulatorProcess(functools.partial(TwinBackend, task=task.to_dict(), ft_faults=ft_faults))
        try:
            low, high = _workspace(task)
            self.robot = AuboRobot(self.process.host, self.process.port, workspace_low=low, workspace_high=high,
                                   request_timeout_s=request_timeout_s)
            self.robot.connect()
            self.sensor = open_sensor(self.process.call_backend("ft_url"))
            self.sensor.start()
        except BaseException:
            self.process.close()
            raise
        self.sensor_offset_in_tcp_m = (0.0, 0.0, 0.02)  # envs.scene.SceneConfig.peg_length_m

    def pacer(self, settings: LoopSettings):
        return RealtimePacer(settings.dt_s, settings.spin_s)

    def reset(self, task) -> None:
        self.process.call_backend("reset_task", task.to_dict())
        time.sleep(0.05)  # a few sensor frames of the new task before the loop reads any

    def calibration_home(self) -> np.ndarray:
        pose = self.robot.tcp_pose()
        if pose is None:
            raise RuntimeError("the AUBO driver read no TCP pose from the emulated controller")
        return pose.pose + np.array([0.0, 0.0, 0.016, 0.0, 0.0, 0.0])

    def close(self) -> None:
        try:
            self.sensor.stop()
            self.robot.close()
        finally:
            self.process.close()


class AuboSession:
    """The AUBO-i5 and the KWR75B: `--robot aubo://HOST`, `--ft serial://...|tcp://...`, `--site FILE`."""

    realtime = True

    def __init__(self, options: Options):
        from hardware.aubo import AuboRobot
        from hardware.kwr75b import open_sensor

        self.site = load_site(options.site)
        self.description = f"aubo://{options.aubo_host} + {options.ft}"
        kwargs = {} if options.aubo_port is None else {"port": options.aubo_port}
        self.robot = AuboRobot(options.aubo_host, workspace_low=self.site["workspace_low"],
                               workspace_high=self.site["workspace_high"], **kwargs)
        self.robot.connect()
        self.sensor = open_sensor(options.ft)
        self.sensor.start()
        self.sensor_offset_in_tcp_m = tuple(self.site["sensor_offset_in_tcp_m"])

    def pacer(self, settings: LoopSettings):
        return RealtimePacer(settings.dt_s, settings.spin_s)

    def reset(self, task) -> None:
        pass  # the operator resets the fixture between trials

    def calibration_home(self) -> np.ndarray:
        return self.site["home_pose"]

    def close(self) -> None:
        try:
            self.sensor.stop()
        finally:
            self.robot.close()


REALTIME_SWITCH_INTERVAL_S = 0.0005


def prefer_the_loop_thread() -> None:
    """Shorten CPython's GIL switch interval (5 ms by default) to 0.5 ms: the F/T reader and the VLA client
    threads then hand the GIL back to the 250 Hz loop within a fraction of its 4 ms period."""
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)


def open_session(options: Options, task=None):
    if options.robot == "aubo":
        return AuboSession(options)
    if options.direct:
        return DirectTwinSession(options.pace, task)
    return EmulatedTwinSession(task)


def arm_trial_task(site: dict) -> TrialTask:
    from hardware.aubo import rotvec_to_matrix

    port = site["port_position"]
    return TrialTask(believed_ports=port[None], metrics_port=port, workspace_low=site["workspace_low"],
                     workspace_high=site["workspace_high"], task_rotation=rotvec_to_matrix(site["task_rotation_vector"]))


# ---------------------------------------------------------------------------------------------- commands

def run_calibration(session, settings: LoopSettings) -> Calibration:
    """Seven static poses around the session's calibration home, then the least-squares fit."""
    poses = static_pose_set(session.calibration_home())
    rotations, wrenches = collect_static_poses(session.robot, session.sensor, session.pacer(settings), poses)
    return calibrate(rotations, wrenches)


def calibrate_command(options: Options, out=None) -> Calibration:
    settings = LoopSettings()
    session = open_session(options, twin_task_for(options.seed, 0) if options.robot == "twin" else None)
    try:
        calibration = run_calibration(session, settings)
    finally:
        session.close()
    path = options.out / CALIBRATION_FILE
    calibration.save(path)
    print(f"calibration from {calibration.pose_count} poses ({session.description}): mass {calibration.mass_kg:.4f} kg, "
          f"centre of mass {np.round(calibration.center_of_mass_m, 4).tolist()} m, bias "
          f"{np.round(calibration.bias_n_nm, 3).tolist()}, condition {calibration.condition_number:.1f}, residual "
          f"{calibration.residual_force_rms_n:.3g} N rms; wrote {path}", file=out)
    return calibration


def _trial_path(folder: Path, method_name: str, index: int) -> Path:
    path = folder / f"{method_name}-{index:03d}.trial"
    attempt = 1
    while path.exists():  # a trial never overwrites an earlier one
        path = folder / f"{method_name}-{index:03d}-{attempt}.trial"
        attempt += 1
    return path


def run_command(options: Options, out=None) -> list:
    """Trials `0..N-1`, each run by every method on the same task (pair id and seed shared)."""
    from experiments.tables import git_revision

    settings = LoopSettings(max_time_s=options.max_time_s, max_consecutive_overruns=options.max_overruns)
    first_task = twin_task_for(options.seed, 0) if options.robot == "twin" else None
    trials_dir = options.out / TRIALS_DIR
    trials_dir.mkdir(parents=True, exist_ok=True)
    session = open_session(options, first_task)
    if session.realtime:
        prefer_the_loop_thread()
    results = []
    try:
        settings = dataclasses.replace(settings, sensor_offset_in_tcp_m=session.sensor_offset_in_tcp_m)
        calibration = _load_or_calibrate(options, session, settings, out)
        revision = git_revision()
        for index in range(options.trials):
            twin_task = twin_task_for(options.seed, index) if options.robot == "twin" else None
            task = twin_trial_task(twin_task) if twin_task is not None else arm_trial_task(session.site)
            for name in options.methods:
                spec = method(name)
                if twin_task is not None:
                    session.reset(twin_task)
                pacer = session.pacer(settings)
                client = (AsyncClient(spec.service, source_id=spec.source_id, context_id=task.context_id)
                          if session.realtime else
                          LockstepClient(spec.service, source_id=spec.source_id, context_id=task.context_id))
                context = LoopContext(settings, task, calibration, make_supervisor(spec.supervisor, settings.shield),
                                      pose_metrics(task))
                header = {"trial_id": f"{spec.record_name}-{index:03d}-seed{options.seed}", "method": spec.record_name,
                          "pair_id": f"seed{options.seed}-pair{index:03d}", "seed": options.seed, "config": settings.shield,
                          "loop_settings": {k: v for k, v in dataclasses.asdict(settings).items() if k != "shield"},
                          "calibration": calibration.to_dict(), "git": revision, "robot": session.description,
                          "pace": "realtime" if session.realtime else "lockstep",
                          "task": twin_task.to_dict() if twin_task is not None else {"site": str(options.site)}}
                path = _trial_path(trials_dir, spec.record_name, index)
                with TrialRecorder(path, header) as recorder:
                    result = run_trial(session.robot, session.sensor, client, context, pacer, recorder=recorder)
                results.append((path, result))
                print(f"{spec.name:12s} trial {index:3d}: {result.stop_reason}; task {'ok' if result.task_success else 'no'}, "
                      f"contact {'ok' if result.physical_success else 'no'}, depth {1e3 * result.final_depth_m:.2f} mm, "
                      f"lateral {1e3 * result.final_lateral_error_m:.3f} mm, {result.samples} samples -> {path}",
                      file=out, flush=True)
    finally:
        session.close()
    return results


def _load_or_calibrate(options: Options, session, settings: LoopSettings, out) -> Calibration:
    path = options.out / CALIBRATION_FILE
    if path.exists():
        calibration = Calibration.load(path)
        print(f"calibration loaded from {path}", file=out)
        return calibration
    if options.robot != "twin":
        raise UsageError(f"no {path}: run `paco robot calibrate` on the arm first")
    calibration = run_calibration(session, settings)
    calibration.save(path)
    print(f"calibrated on the twin first ({calibration.pose_count} poses, mass {calibration.mass_kg:.4f} kg); "
          f"wrote {path}", file=out)
    return calibration


def report_command(options: Options, out=None):
    from hardware.report import build_table4, format_table4

    folder = options.out / TRIALS_DIR
    if not folder.is_dir():
        raise UsageError(f"--out {options.out}: no {TRIALS_DIR}/ folder of trial records; run `paco robot run` first")
    table = build_table4(folder)
    print(table.markdown(), file=out)
    for path in format_table4(table, options.out / REPORT_DIR):
        print(f"wrote {path}", file=out)
    return table


def main(argv: Optional[Sequence[str]] = None, out=None) -> int:
    out = sys.stdout if out is None else out
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        options = check_options(args)
    except UsageError as error:
        parser.exit(2, f"paco robot: error: {error}\n")
    try:
        if options.action == "calibrate":
            calibrate_command(options, out)
        elif options.action == "run":
            run_command(options, out)
        else:
            report_command(options, out)
    except UsageError as error:
        parser.exit(2, f"paco robot: error: {error}\n")
    except KeyboardInterrupt:
        print("paco robot: interrupted; the arm was stopped and the trial record closed", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
