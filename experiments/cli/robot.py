"""`paco robot calibrate|run|report`: the command line of the deployment paths (`hardware.robot_runs`).

Owns the option checking (every bad option is named with its accepted forms before any work starts) and the
dispatch to `hardware.robot_runs`' commands. No JAX.

    paco robot calibrate --robot twin --out DIR            fit bias and tool load from 7 static poses
    paco robot run --robot twin --method all --trials 10   paired trials, one record per trial
    paco robot run ... --vla ws://HOST:PORT                 the same, proposals from `paco serve proposal`
    paco robot run --robot twin --direct --cameras          the twin's rendered cameras, vision client, videos
    paco robot run --robot twin --task ev-gun --trials 15  the EV charging-gun transfer task (DIR/trials-ev-gun)
    paco robot report --out DIR                            Table 4 from DIR/trials, the transfer line if any
    paco robot view TRIAL --out trial.rrd                  one trial's videos, F/T and shield state in rerun
    paco robot camera list|check|calibrate|selftest        the RealSense cameras (hardware/camera_cli.py)
"""

from __future__ import annotations

import argparse
import math
import sys
import urllib.parse
from pathlib import Path
from typing import Optional, Sequence

from hardware import robot_runs
from hardware.robot_runs import (DEFAULT_OUT, Options, RunError, calibrate_command, load_site, report_command,
                                 run_command)
from hardware.sources import METHODS, method_names

ROBOT_FORMS = "twin or aubo://HOST[:PORT]"
FT_FORMS = "twin, serial:///dev/ttyUSB0[?baud=N] or tcp://HOST[:PORT]"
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
        sub.add_argument("--task", default="connector",
                         help="connector (Table 4) or ev-gun (the EV charging-gun transfer task; twin: its scene)")
        if name == "run":
            sub.add_argument("--method", action="append", default=None,
                             help=f"{' | '.join(METHODS)} | all (repeatable; default all)")
            sub.add_argument("--trials", default="10", help="trials per method (integer >= 1, default 10)")
            sub.add_argument("--max-time", default="4.0", help="seconds per trial before a timeout (default 4.0)")
            sub.add_argument("--max-overruns", default="5",
                             help="deadline overruns in a row that stop a trial (integer >= 1, default 5)")
            sub.add_argument("--vla", default=None, metavar="ws://HOST:PORT",
                             help="take the proposals from a proposal server (paco serve proposal) instead of in-process")
            sub.add_argument("--vla-source", default=None,
                             help="with --vla and one --method: the server's source to use (default: the method's own)")
            sub.add_argument("--vla-token-file", type=Path, default=None,
                             help="with --vla: file (chmod 600) with the server's token; else $PACO_PROPOSAL_TOKEN")
            sub.add_argument("--cameras", action="store_true",
                             help="twin with --direct: render the wrist (D435i) and external (D415) cameras; "
                                  "proposals go through the vision client and every trial keeps both videos")
            sub.add_argument("--camera-size", default="640x480",
                             help="with --cameras: WIDTHxHEIGHT, 4:3 (default 640x480; nominal D400 intrinsics scaled)")
            sub.add_argument("--camera-calibration", type=Path, action="append", default=None,
                             help="with --cameras: a camera calibration file (paco robot camera calibrate) whose "
                                  "intrinsics and extrinsics the twin's camera of that role takes (repeatable)")
    return parser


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
        try:
            load_site(args.site)
        except RunError as error:
            raise UsageError(str(error)) from None
    pace = args.pace or ("fast" if args.direct else "realtime")
    seed = _integer("--seed", args.seed, 0, 2**32 - 1)
    if args.task not in robot_runs.TASKS:
        raise UsageError(f"--task must be one of {', '.join(robot_runs.TASKS)}, got {args.task!r}")
    options = dict(action=args.action, out=args.out, robot=robot, aubo_host=host, aubo_port=port, ft=ft,
                   direct=bool(args.direct), pace=pace, site=args.site, seed=seed, task=args.task)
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
        if args.cameras:
            if robot != "twin" or not args.direct:
                raise UsageError("--cameras renders the twin's cameras in-process: it needs --robot twin --direct")
            try:
                width, height = (int(v) for v in args.camera_size.lower().split("x"))
            except ValueError:
                raise UsageError(f"--camera-size must be WIDTHxHEIGHT (4:3, e.g. 320x240), got {args.camera_size!r}") from None
            if not (16 <= width <= 1024 and width * 3 == height * 4 and width % 4 == 0):
                raise UsageError(f"--camera-size must be 4:3 with a width divisible by 4 in [16, 1024], "
                                 f"got {args.camera_size!r}")
            options.update(cameras=True, camera_size=(width, height),
                           camera_calibrations=tuple(args.camera_calibration or ()))
        elif args.camera_calibration or args.camera_size != "640x480":
            raise UsageError("--camera-size and --camera-calibration apply with --cameras only")
        if args.vla is not None or args.vla_source is not None or args.vla_token_file is not None:
            # the serve extra (websockets, msgpack) is needed only with --vla
            from hardware.remote_service import vla_plan

            try:
                named = tuple(name for name in (args.method or ["all"]) if name != "all")
                options.update(zip(("vla", "vla_sources", "vla_token", "vla_required"),
                                   vla_plan(args.vla, methods, args.vla_source, args.vla_token_file, pace,
                                            named=named)))
            except ValueError as error:
                raise UsageError(str(error)) from None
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


def main(argv: Optional[Sequence[str]] = None, out=None) -> int:
    out = sys.stdout if out is None else out
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["view"]:  # the recorded trial's synchronised streams (hardware/trial_view.py)
        from hardware import trial_view

        return trial_view.main(argv[1:])
    if argv[:1] == ["camera"]:  # the cameras' own commands (hardware/camera_cli.py)
        from hardware import camera_cli

        return camera_cli.main(argv[1:])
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
    except (UsageError, RunError) as error:
        parser.exit(2, f"paco robot: error: {error}\n")
    except KeyboardInterrupt:
        print("paco robot: interrupted; the arm was stopped and the trial record closed", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
