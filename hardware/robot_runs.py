"""The robot's deployment paths: device sessions, the paired trial plan, and the calibrate/run/report commands.

Owns the run's settings (`Options`, checked by the `paco robot` command line, `experiments.cli.robot`), the
arm's site file (`load_site`), the device sessions (`EmulatedTwinSession`: the real AUBO and KWR75B drivers
against emulators backed by the twin; `DirectTwinSession`: the twin in-process; `AuboSession`: the arm), the
trial plan (seeded tasks, paired over methods) and the three commands (`calibrate_command`, `run_command`,
`report_command`). A problem the operator must fix (no calibration on the arm, no trial records) raises
`RunError` naming it. No JAX.

How `--robot twin` reaches the real driver code (the default; `--direct` skips it). An
`hardware.aubo_emulator.EmulatorProcess` is spawned with `hardware.twin.TwinBackend` as its backend: in
that child process the twin steps in real time on its own clock (1 kHz against time.monotonic), the AUBO
controller emulator answers the vendor SDK from it, and an `FTEmulator` streams its flange reading as KWR75B
frames over TCP. This process runs `hardware.aubo.AuboRobot` (pyaubo_sdk's RpcClient, port-30004 JSON-RPC)
and `hardware.kwr75b.KWR75B` (the frame parser) against them, and the loop paces itself in real time: a
trial takes its real duration (about 1-4 s). Trials reset the twin through the emulator's control pipe.
Lock-step cannot cross the process boundary without changing what the drivers see, so `--fast` needs
`--direct`, where the loop advances the twin 4 physics steps per sample and the clock is simulated time.

With `--vla ws://HOST:PORT` (`Options.vla`) each method's proposals come from a proposal server
(`paco serve proposal`, another process or machine) through `hardware.remote_service.RemoteAsyncClient`:
the link is opened once for the run, one per method, before the first trial (a server that does not answer,
or does not serve a method named with `--method`, is a `RunError`), and closed at the end; a method that
only `--method all` asked for and the server does not serve runs in-process, and the run says so. Its
observations carry the task's truth only where the server declares the method's source an oracle
(`LoopContext.privileged` is the welcome's `oracle`). The record
header's `proposal_service` says where the proposals came from (`transport`: in-process or remote, with the
URL and source); Table 4 gives remote trials their own rows.

Layout of `--out DIR`: `calibration.json`, `trials/<method>-<index>.trial`, `report/table4_real_robot.*`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from envs.scene import EV_INLET, EV_MATERIAL, MATERIALS
from hardware.calibration import Calibration, calibrate
from hardware.loop import (LockstepPacer, LoopContext, LoopSettings, RealtimePacer, TrialTask, collect_static_poses,
                           make_supervisor, pose_metrics, run_trial, static_pose_set)
from hardware.recorder import TrialRecorder
from hardware.report import build_table4, format_table4, transfer_lines
from hardware.sources import AsyncClient, LockstepClient, method
from hardware.video import TrialCameras
from hardware.vision_client import VisionClient
from paco_jax.constants import TASK_REFERENCES, TaskReference
from paco_jax.reporting import git_revision

DEFAULT_OUT = Path("robot_runs")
CALIBRATION_FILE = "calibration.json"
TRIALS_DIR = "trials"
REPORT_DIR = "report"


class RunError(ValueError):
    """Something the operator must fix before the command can run; the message names it."""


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
    vla: Optional[str] = None  # ws://HOST:PORT of a proposal server
    vla_sources: tuple = ()  # (method, source) pairs
    vla_token: Optional[bytes] = dataclasses.field(default=None, repr=False)
    vla_required: tuple = ()  # methods named on the command line: the server must serve them
    task: str = "connector"  # the twin's task: "connector" or "ev-gun" (the EV charging-gun transfer task)
    cameras: bool = False  # the twin's wrist and external cameras: proposals through the vision client, videos kept
    camera_size: tuple = (640, 480)  # the twin cameras' resolution (the nominal D400 intrinsics scaled to it)
    camera_calibrations: tuple = ()  # CameraCalibration files whose intrinsics and extrinsics the twin uses


# ---------------------------------------------------------------------------------------------- site (arm)

SITE_FIELDS = {"workspace_low": (3,), "workspace_high": (3,), "port_position": (3,), "task_rotation_vector": (3,),
               "home_pose": (6,), "sensor_offset_in_tcp_m": (3,)}


def load_site(path: Path) -> dict:
    """The arm's site file: every field of `SITE_FIELDS`, finite, of its shape; raises RunError naming it."""
    try:
        fields = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise RunError(f"--site {path}: cannot read it as JSON ({error})") from None
    if not isinstance(fields, dict):
        raise RunError(f"--site {path}: expected a JSON object with {sorted(SITE_FIELDS)}")
    missing = sorted(set(SITE_FIELDS) - set(fields))
    if missing:
        raise RunError(f"--site {path}: missing field(s) {missing}; needs {sorted(SITE_FIELDS)}")
    site = {}
    for name, shape in SITE_FIELDS.items():
        try:
            value = np.asarray(fields[name], dtype=np.float64)
        except (TypeError, ValueError):
            value = np.full(1, np.nan)
        if value.shape != shape or not np.all(np.isfinite(value)):
            raise RunError(f"--site {path}: {name} must be {shape[0]} finite numbers, got {fields[name]!r}")
        site[name] = value
    if not np.all(site["workspace_low"] < site["workspace_high"]):
        raise RunError(f"--site {path}: workspace_low must be below workspace_high on every axis")
    return site


# ---------------------------------------------------------------------------------------------- trial plan

TASKS = ("connector", "ev-gun")


def task_reference(task: str) -> TaskReference:
    if task not in TASKS:
        raise RunError(f"--task must be one of {TASKS}, got {task!r}")
    return TASK_REFERENCES[task]


def twin_task_for(seed: int, index: int, task: str = "connector"):
    """The twin task of pair `index`: clearance, chamfer, belief error and start offset drawn from
    `seed` and `index` (so every method of a pair gets the same one). The EV gun's: its shroud's clearance
    and chamfer (`envs.ev`'s ranges), its press fit, and the EV task's medium perturbations (belief +-1.5 mm,
    start +-2 mm, +-0.01 rad)."""
    from hardware.twin import TwinTask

    rng = np.random.default_rng([seed, index])
    if task == "ev-gun":
        return TwinTask(task="ev-gun", clearance_m=float(rng.uniform(0.0003, 0.0006)),
                        chamfer_m=float(rng.uniform(0.0015, 0.0025)), hole_depth_m=0.020, material=EV_MATERIAL,
                        interference_m=EV_INLET.interference_m, belief_error_m=(*rng.uniform(-0.0015, 0.0015, 2), 0.0),
                        start_offset=(*rng.uniform(-0.002, 0.002, 2), float(rng.uniform(-0.003, 0.003)),
                                      *rng.uniform(-0.01, 0.01, 3)))
    return TwinTask(clearance_m=float(rng.uniform(0.0003, 0.0006)), chamfer_m=float(rng.uniform(0.0004, 0.0008)),
                    belief_error_m=(*rng.uniform(-0.0006, 0.0006, 2), 0.0),
                    start_offset=(*rng.uniform(-0.001, 0.001, 2), float(rng.uniform(-0.001, 0.001)),
                                  *rng.uniform(-0.02, 0.02, 3)))


def _reach_m(task) -> float:
    """How deep below the port the loop's targets may go: the INSERT goal (insertion + push depth) and a margin."""
    reference = task.reference
    return reference.insertion_depth_m + reference.push_depth_m + 0.005


def twin_trial_task(task) -> TrialTask:
    port = np.asarray(task.port_position_m)
    low = max(0.012, _reach_m(task))
    return TrialTask(believed_ports=task.believed_port_m[None], metrics_port=port,
                     workspace_low=port - np.array([0.03, 0.03, low]), workspace_high=port + np.array([0.03, 0.03, 0.05]),
                     material=task.material, material_force_limit_n=MATERIALS[task.material].force_limit_n)


# ---------------------------------------------------------------------------------------------- sessions

class DirectTwinSession:
    """The twin in-process: `TwinRobot` and `TwinSensor`; lock-step (`fast`) or a real-time physics thread."""

    description = "twin (in-process)"

    def __init__(self, pace: str, task=None, *, cameras: Optional[dict] = None):
        from hardware.twin import Twin, TwinRobot, TwinSensor

        self.twin = Twin(task) if task is not None else Twin()
        self.realtime = pace == "realtime"
        self.rig = None
        if cameras is not None:  # the twin's rendered cameras (hardware.twin_cameras; JAX, lazily)
            from hardware.twin_cameras import open_rig

            self.rig = open_rig(self.twin, **cameras)
            self.rig.render_snapshot(*self.rig.snapshot()[1:])  # compile before the first trial's clock runs
            self.rig.render_times_s.clear()
        if self.realtime:
            self.twin.start_realtime()
            if self.rig is not None:
                self.rig.reset()
                self.rig.start_realtime()
        self.robot, self.sensor = TwinRobot(self.twin), TwinSensor(self.twin)
        self.robot.connect()
        self.sensor.start()
        self.sensor_offset_in_tcp_m = tuple(self.twin.sensor_offset_in_tcp_m)

    def rig_description(self) -> dict:
        """What renders the cameras, for the trial header."""
        rig = self.rig
        return {"kind": "twin", "renderer": "envs.camera (JAX ray caster) on the twin's C MuJoCo kinematics",
                "fps": 1.0 / rig.period_s, "latency_s": rig.latency_s if not self.realtime else "rendering time",
                "roles": sorted(rig.cameras)}

    @property
    def cameras(self) -> dict:
        """role -> `hardware.cameras.Camera` (none without --cameras)."""
        return {} if self.rig is None else dict(self.rig.cameras)

    def pacer(self, settings: LoopSettings):
        if self.realtime:
            return RealtimePacer(settings.dt_s, settings.spin_s)
        return LockstepPacer(self.twin, on_step=None if self.rig is None else self.rig.poll)

    def reset(self, task) -> None:
        self.twin.reset(task)
        if self.rig is not None:
            self.rig.reset()
            if not self.realtime:
                self.rig.poll()  # the first frame of the new scene, at time 0

    def calibration_home(self) -> np.ndarray:
        return self.twin.tcp_pose() + np.array([0.0, 0.0, 0.016, 0.0, 0.0, 0.0])

    def close(self) -> None:
        self.sensor.stop()
        self.robot.close()
        if self.rig is not None:
            self.rig.close()
        self.twin.stop_realtime()


def _workspace(task) -> tuple:
    port = np.asarray(task.port_position_m)
    return port - np.array([0.04, 0.04, max(0.015, _reach_m(task) + 0.003)]), port + np.array([0.04, 0.04, 0.07])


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
        self.sensor_offset_in_tcp_m = (0.0, 0.0, task.scene.peg_length_m)  # the wrist site above the tip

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


def camera_settings(options: Options) -> Optional[dict]:
    """The twin rig's settings of `--cameras` (None without): size, and the calibrations' own intrinsics
    and extrinsics per role."""
    if not options.cameras:
        return None
    if options.robot != "twin" or not options.direct:
        raise RunError("--cameras renders the twin's cameras in this process: it needs --robot twin --direct "
                       "(the arm's RealSense cameras are hardware.realsense's, not wired into `paco robot run` yet)")
    calibrations = {}
    if options.camera_calibrations:
        from hardware.camera_calibration import CameraCalibration

        for path in options.camera_calibrations:
            try:
                calibration = CameraCalibration.load(path)
            except (OSError, ValueError) as error:
                raise RunError(f"--camera-calibration {path}: {error}") from None
            if calibration.role in calibrations:
                raise RunError(f"--camera-calibration: two calibrations of the {calibration.role} camera")
            calibrations[calibration.role] = calibration
    width, height = options.camera_size
    return {"width": width, "height": height, "calibrations": calibrations}


def open_session(options: Options, task=None):
    if options.robot == "aubo":
        return AuboSession(options)
    if options.direct:
        return DirectTwinSession(options.pace, task, cameras=camera_settings(options))
    camera_settings(options)  # --cameras without --direct is refused here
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
    settings = LoopSettings(reference=task_reference(options.task))
    session = open_session(options, twin_task_for(options.seed, 0, options.task) if options.robot == "twin" else None)
    try:
        calibration = run_calibration(session, settings)
    finally:
        session.close()
    path = options.out / calibration_file(options.task)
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
    settings = LoopSettings(max_time_s=options.max_time_s, max_consecutive_overruns=options.max_overruns,
                            reference=task_reference(options.task))
    first_task = twin_task_for(options.seed, 0, options.task) if options.robot == "twin" else None
    trials_dir = options.out / trials_folder(options.task)
    trials_dir.mkdir(parents=True, exist_ok=True)
    session = open_session(options, first_task)
    if session.realtime:
        prefer_the_loop_thread()
    results = []
    remotes = {}
    try:
        if options.vla is not None:
            # the serve extra (websockets, msgpack) is needed only with --vla
            from hardware.remote_service import RemoteAsyncClient, open_remote_services

            try:
                remotes = open_remote_services(options.vla, dict(options.vla_sources), token=options.vla_token,
                                               optional=[m for m, _ in options.vla_sources
                                                         if m not in options.vla_required])
            except ValueError as error:
                raise RunError(str(error)) from None
            for name, source in options.vla_sources:
                print(f"{name:12s} proposals from {source!r} at {options.vla}" if name in remotes else
                      f"{name:12s} proposals in-process: the server at {options.vla} does not serve {source!r} "
                      "(--method all; name the method to require it)", file=out, flush=True)
        settings = dataclasses.replace(settings, sensor_offset_in_tcp_m=session.sensor_offset_in_tcp_m)
        calibration = _load_or_calibrate(options, session, settings, out)
        revision = git_revision()
        events = _Events()
        for index in range(options.trials):
            twin_task = twin_task_for(options.seed, index, options.task) if options.robot == "twin" else None
            task = twin_trial_task(twin_task) if twin_task is not None else arm_trial_task(session.site)
            for name in options.methods:
                spec = method(name)
                if twin_task is not None:
                    session.reset(twin_task)
                pacer = session.pacer(settings)
                remote = remotes.get(name)
                if remote is not None:
                    client = RemoteAsyncClient(remote, source_id=spec.source_id, context_id=task.context_id)
                    privileged = bool(remote.welcome.oracle)  # the truth goes only to a source the server calls an oracle
                    service_record = remote.describe()
                else:
                    client = (AsyncClient(spec.make_service(settings.shield), source_id=spec.source_id,
                                          context_id=task.context_id)
                              if session.realtime else
                              LockstepClient(spec.make_service(settings.shield), source_id=spec.source_id,
                                             context_id=task.context_id))
                    privileged = spec.privileged
                    service_record = {"transport": "in-process", "method": spec.name}
                cameras = getattr(session, "cameras", {})
                if cameras:
                    client = VisionClient(client, cameras, on_event=events.emit)
                context = LoopContext(settings, task, calibration, make_supervisor(spec.supervisor, settings.shield),
                                      pose_metrics(task), privileged=privileged)
                header = {"trial_id": f"{spec.record_name}-{index:03d}-seed{options.seed}", "method": spec.record_name,
                          "pair_id": f"seed{options.seed}-pair{index:03d}", "seed": options.seed, "config": settings.shield,
                          "supervisor": spec.supervisor,
                          "loop_settings": {k: v for k, v in dataclasses.asdict(settings).items() if k != "shield"},
                          "privileged": privileged,
                          "calibration": calibration.to_dict(), "git": revision, "robot": session.description,
                          "pace": "realtime" if session.realtime else "lockstep", "task_name": options.task,
                          "task": twin_task.to_dict() if twin_task is not None else {"site": str(options.site)},
                          "proposal_service": service_record}
                path = _trial_path(trials_dir, spec.record_name, index)
                with contextlib.ExitStack() as stack:
                    if cameras:
                        streams = stack.enter_context(TrialCameras(path, list(cameras.values())))
                        header["cameras"] = streams.header_entry()
                        header["camera_source"] = session.rig_description()
                        events.targets.append(streams.event)
                    recorder = stack.enter_context(TrialRecorder(path, header))
                    events.targets.append(lambda t, kind, **data: recorder.event(kind, t, **data))
                    result = run_trial(session.robot, session.sensor, client, context, pacer, recorder=recorder)
                    events.targets.clear()
                results.append((path, result))
                print(f"{spec.name:12s} trial {index:3d}: {result.stop_reason}; task {'ok' if result.task_success else 'no'}, "
                      f"contact {'ok' if result.physical_success else 'no'}, depth {1e3 * result.final_depth_m:.2f} mm, "
                      f"lateral {1e3 * result.final_lateral_error_m:.3f} mm, {result.samples} samples -> {path}",
                      file=out, flush=True)
    finally:
        for remote in remotes.values():
            remote.close()
        session.close()
    return results


class _Events:
    """The vision client's events (`on_event(time_s, kind, data)`), passed to the trial's record and its camera
    streams while a trial runs."""

    def __init__(self):
        self.targets = []

    def emit(self, time_s: float, kind: str, data: dict) -> None:
        for target in list(self.targets):
            target(time_s, kind, **data)


def calibration_file(task: str) -> str:
    """The tool's calibration in the run folder: the connector's `CALIBRATION_FILE`, another tool its own."""
    return CALIBRATION_FILE if task == "connector" else f"calibration-{task}.json"


def trials_folder(task: str) -> str:
    """The task's trial records: `TRIALS_DIR` (Table 4) for the connector, `trials-<task>` for a transfer task."""
    return TRIALS_DIR if task == "connector" else f"{TRIALS_DIR}-{task}"


def _load_or_calibrate(options: Options, session, settings: LoopSettings, out) -> Calibration:
    path = options.out / calibration_file(options.task)
    if path.exists():
        calibration = Calibration.load(path)
        print(f"calibration loaded from {path}", file=out)
        return calibration
    if options.robot != "twin":
        raise RunError(f"no {path}: run `paco robot calibrate` on the arm first")
    calibration = run_calibration(session, settings)
    calibration.save(path)
    print(f"calibrated on the twin first ({calibration.pose_count} poses, mass {calibration.mass_kg:.4f} kg); "
          f"wrote {path}", file=out)
    return calibration


def report_command(options: Options, out=None):
    folder = options.out / TRIALS_DIR
    if not folder.is_dir():
        raise RunError(f"--out {options.out}: no {TRIALS_DIR}/ folder of trial records; run `paco robot run` first")
    table = build_table4(folder)
    print(table.markdown(), file=out)
    for path in format_table4(table, options.out / REPORT_DIR):
        print(f"wrote {path}", file=out)
    for task in TASKS[1:]:
        transfer = options.out / trials_folder(task)
        if transfer.is_dir() and any(transfer.glob("*.trial")):
            lines = transfer_lines(transfer, task)
            print("\n".join(lines), file=out)
            path = options.out / REPORT_DIR / f"transfer_{task}.md"
            path.write_text("\n".join(lines) + "\n")
            print(f"wrote {path}", file=out)
    return table


