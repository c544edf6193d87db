"""The `paco` command line, every verb in one package: run the paper's tables, look at a trial, the robot.

    paco run table1              Table 1, both halves: the sampled contract (top), then the controllers (bottom)
    paco run contract            Table 1 (top), the sampled runtime contract and its ablations
    paco run controllers         Table 1 (bottom), the classical controllers and PaCo on matched trials
    paco run insertion           the MJX insertion environment's nominal-source table (easy/medium/hard)
    paco run table3              Table 3, direct learned-action policies (OpenVLA, DP, ACT, Octo) vs PaCo
    paco run all                 every table that exists
    paco view --trial oracle:17  rerun one trial of a controllers sweep, write its rerun .rrd, open it
    paco list                    the table names
    paco robot ...               the real-robot runtime and its twin (`experiments.cli.robot`)
    paco serve proposal ...      a proposal server for robot loops on other machines (`hardware.serve_cli`)
    paco train dp|act|octo|openvla --data DEMOS --val DEMOS --out DIR   a direct learned-action policy
    paco train demos --out DEMOS  record the direct policies' demonstrations (`proposals.direct.cli`)

`--trials` depends on the table: insertion trials per difficulty (default 64); controller trials per
controller (default 192, the paper's size, on an accelerator, 48 on a CPU so that the main command
finishes in minutes on two cores; `--full` asks for 192 anywhere). The controller sweep is resumable: it
lives in `<out>/table1_bottom/`, killed and started again with the same options it computes only what is
missing and writes the same table; with other options it refuses (use another --out, or --fresh).

Options are checked before any work starts (sizes, seed, dtype, device, output folder, a stored sweep's
settings, a trial ID against its sweep), and a bad one is reported with the option's name and its limit.
JAX is imported only after `--device` is applied.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent / "results"
CONTROLLER_SWEEP = "table1_bottom"  # experiments.controllers.SWEEP_NAME (not imported here: it imports JAX)
TABLES = {
    "table1": "Table 1: both halves, the sampled contract (top) then the controller comparison (bottom)",
    "contract": "Table 1 (top): sampled runtime contract, No Proj. vs PaCo + Proj., ablations, at scale",
    "controllers": "Table 1 (bottom): the classical controllers and PaCo on the same connector trials",
    "insertion": "the insertion environment under the shield: nominal source on easy/medium/hard instances",
    "families": "the semantic task families: oracle vs nonsemantic per family and difficulty, the material matrix",
    "table3": "Table 3: direct learned-action policies (OpenVLA tokens; DP, ACT, Octo +/- Proj.) vs PaCo",
    "all": "every table: table1 (both halves), insertion, families, table3",
}
PARTS = {"table1": ("contract", "controllers"), "contract": ("contract",), "controllers": ("controllers",),
         "insertion": ("insertion",), "families": ("families",),
         "table3": ("table3",), "all": ("contract", "controllers", "insertion", "families", "table3")}
TABLE3_TRIALS = {"cpu": (24, 24, 24), "full": (1200, 144, 48)}  # (OpenVLA group, matrix, chunk)
FAMILY_TRIALS = {"cpu": (8, 4), "accelerator": (48, 12), "full": (48, 12)}  # (per family x difficulty, matrix)
INSERTION_TRIALS = 64  # per difficulty
PAPER_CONTROLLER_TRIALS = 192  # per controller, the paper's Table 1 bottom
CPU_CONTROLLER_TRIALS = 48
CPU_CHUNK, ACCELERATOR_CHUNK = 84, 448  # rollouts per saved chunk of the controller sweep


class UsageError(Exception):
    pass


def _positive_int(name, low, high):
    def parse(text):
        try:
            value = int(float(text)) if "e" in text.lower() else int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{name} must be in [{low}, {high}], got {value}")
        return value
    return parse


def _add_device(parser):
    parser.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto",
                        help="auto: the accelerator if JAX sees one, else the CPU")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paco", description="PaCo-VLA evaluation engine: run the paper's tables.")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run one table or all of them")
    run.add_argument("table", help="one of: " + ", ".join(TABLES))
    run.add_argument("--n", type=_positive_int("--n", 1, 10**10), default=1000,
                     help="contract: adversarial samples per condition (default 1000, as the paper)")
    run.add_argument("--scale-n", type=_positive_int("--scale-n", 0, 10**11), default=1_000_000,
                     help="contract: samples of the at-scale row (default 10^6; 0 skips it)")
    run.add_argument("--sequences", type=_positive_int("--sequences", 0, 10**7), default=256,
                     help="contract: scanned sequences carrying the tank (default 256; 0 skips them)")
    run.add_argument("--steps", type=_positive_int("--steps", 1, 10**7), default=1000,
                     help="contract: samples per sequence (default 1000)")
    run.add_argument("--trials", type=_positive_int("--trials", 1, 10**6), default=None,
                     help=f"controllers: matched trials per controller (default {PAPER_CONTROLLER_TRIALS} on an "
                     f"accelerator, {CPU_CONTROLLER_TRIALS} on CPU); insertion: trials per difficulty (default "
                     f"{INSERTION_TRIALS})")
    run.add_argument("--full", action="store_true",
                     help=f"controllers at the paper's size, {PAPER_CONTROLLER_TRIALS} trials each, on any device")
    run.add_argument("--chunk", type=_positive_int("--chunk", 1, 10**6), default=None,
                     help=f"controllers: rollouts per compiled batch and saved chunk (default {CPU_CHUNK} on CPU, "
                     f"{ACCELERATOR_CHUNK} on an accelerator)")
    run.add_argument("--fresh", action="store_true",
                     help="delete a stored controller sweep in --out and start it over")
    run.add_argument("--allow-code-change", action="store_true",
                     help="resume a stored sweep although the code that computed its chunks has changed (the "
                     "table's provenance then names the changed files)")
    run.add_argument("--seed", type=_positive_int("--seed", 0, 2**32 - 1), default=2026)
    run.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    _add_device(run)
    run.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    view = commands.add_parser("view", help="rerun one trial of a controllers sweep and write (and open) its "
                               "rerun recording")
    view.add_argument("--trial", required=True, help="CONTROLLER:INDEX, e.g. oracle:17 (instance 17 of the oracle "
                      "script)")
    view.add_argument("--sweep", type=Path, default=DEFAULT_OUT / CONTROLLER_SWEEP,
                      help=f"the sweep folder (default {DEFAULT_OUT / CONTROLLER_SWEEP}); a running one is fine")
    view.add_argument("--out", type=Path, default=None,
                      help="the .rrd file to write (default <sweep>/trial-CONTROLLER-INDEX.rrd)")
    view.add_argument("--no-open", action="store_true", help="write the file only; do not start a viewer")
    view.add_argument("--no-camera", action="store_true", help="do not try MuJoCo's offscreen renderer")
    _add_device(view)
    commands.add_parser("list", help="list the tables")
    commands.add_parser("robot", help="real-robot runtime: paco robot calibrate|run|report (see paco robot -h)")
    commands.add_parser("serve", help="proposal server: paco serve proposal --source NAME --port N "
                        "(see paco serve -h)")
    return parser


def _check_writable(folder: Path, option: str = "--out"):
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".paco-write-test-"):
            pass
    except OSError as error:
        raise UsageError(f"{option} {folder} is not a writable folder: {error.strerror or error}") from None


def _apply_device(device: str):
    """Select the platform before JAX starts; returns the jax module."""
    if device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    import jax  # after JAX_PLATFORMS is set

    from envs.sharding import maybe_initialize_distributed

    try:  # a multi-host launch (README: "On a cluster") joins here, before any device is touched
        maybe_initialize_distributed()
    except ValueError as error:
        raise UsageError(str(error)) from None
    if device == "gpu" and jax.default_backend() == "cpu":
        raise UsageError("--device gpu, but JAX sees no accelerator (install paco-jax[gpu])")
    return jax


def _fail(parser, error) -> int:
    parser.exit(2, f"paco: error: {error}\n")
    return 2


def controller_settings(args, accelerator: bool):
    """The controller sweep's settings from the options (the table decides the default size)."""
    from experiments.controllers import ControllerSettings

    if args.full:
        trials = PAPER_CONTROLLER_TRIALS
    elif args.trials is not None:
        trials = args.trials
    else:
        trials = PAPER_CONTROLLER_TRIALS if accelerator else CPU_CONTROLLER_TRIALS
    chunk = args.chunk if args.chunk is not None else (ACCELERATOR_CHUNK if accelerator else CPU_CHUNK)
    return ControllerSettings(trials=trials, seed=args.seed, chunk=chunk)


def run_tables(parser, args) -> int:
    try:
        if args.table not in TABLES:
            raise UsageError(f"unknown table {args.table!r}; choose one of: {', '.join(TABLES)}")
        if args.full and args.trials is not None:
            raise UsageError(f"--full runs {PAPER_CONTROLLER_TRIALS} trials per controller; leave out --trials")
        _check_writable(args.out)
        jax = _apply_device(args.device)
        if jax.process_index() > 0:  # every process gets every result; only process 0 writes the shared folder
            args.out = args.out / f"process-{jax.process_index()}"
            _check_writable(args.out)
    except UsageError as error:
        return _fail(parser, error)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    parts = PARTS[args.table]
    sweep = None
    if "controllers" in parts:  # its settings and any stored sweep are checked before the first table runs
        from experiments import controllers
        from experiments.sweep import SweepBusy

        try:
            settings = controller_settings(args, accelerator=jax.default_backend() != "cpu")
            sweep = controllers.open_controller_sweep(settings, args.out, fresh=args.fresh,
                                                      allow_code_change=args.allow_code_change)
        except (ValueError, SweepBusy) as error:
            return _fail(parser, error)
    try:
        if "contract" in parts:
            from experiments import contract

            contract.run(contract.ContractSettings(n=args.n, scale_n=args.scale_n, sequences=args.sequences,
                                                   steps=args.steps, seed=args.seed, dtype=args.dtype), args.out)
        if "controllers" in parts:
            print()
            controllers.run(settings, args.out, sweep=sweep)
        if "insertion" in parts:
            from experiments import insertion

            print()
            trials = INSERTION_TRIALS if args.trials is None else args.trials
            insertion.run(insertion.InsertionSettings(trials=trials, seed=args.seed), args.out)
        if "families" in parts:
            from experiments import families

            print()
            size = "full" if args.full else ("accelerator" if jax.default_backend() != "cpu" else "cpu")
            trials, matrix = FAMILY_TRIALS[size]
            if args.trials is not None and args.table == "families":
                trials, matrix = args.trials, max(1, args.trials // 4)
            families.run(families.FamiliesSettings(trials=trials, matrix_trials=matrix, seed=args.seed), args.out,
                         fresh=args.fresh)
        if "table3" in parts:
            from experiments import table3

            print()
            openvla_trials, matrix_trials, chunk = TABLE3_TRIALS["full" if args.full else "cpu"]
            if args.trials is not None and args.table == "table3":
                openvla_trials = matrix_trials = args.trials
                chunk = args.chunk or args.trials
            elif args.chunk is not None and args.table == "table3":
                chunk = args.chunk
            try:
                settings3 = table3.Table3Settings(openvla_trials=openvla_trials, matrix_trials=matrix_trials,
                                                  seed=args.seed, chunk=chunk)
            except ValueError as error:
                return _fail(parser, error)
            table3.run(settings3, args.out, fresh=args.fresh)
    finally:
        if sweep is not None:
            sweep.close()
    return 0


def view_trial(parser, args) -> int:
    """`paco view`: check the ID and the output first, then rerun, record and open (or print the path)."""
    from experiments import view_trial as viewing

    try:
        if importlib.util.find_spec("rerun") is None:
            raise UsageError("paco view writes a rerun recording and needs rerun-sdk: pip install -e '.[viz]'")
        located = viewing.locate_sweep_trial(args.sweep, args.trial)
        out = args.out or located.folder / f"trial-{located.controller}-{located.instance}.rrd"
        if out.suffix != ".rrd":
            raise UsageError(f"--out must end in .rrd, got {str(out)!r}")
        if not out.parent.is_dir():
            raise UsageError(f"--out's folder {str(out.parent)!r} does not exist")
        if not os.access(out.parent, os.W_OK):
            raise UsageError(f"--out's folder {str(out.parent)!r} is not writable")
        jax = _apply_device(args.device)
        viewing.check_same_code(located)
    except (UsageError, ValueError, FileNotFoundError) as error:
        return _fail(parser, error)
    from envs.insertion import Failure
    from envs.recording import RecordingOptions, record_trial

    if located.manifest.get("platform") != jax.default_backend():
        print(f"note: the sweep ran on {located.manifest.get('platform')}, this rerun on {jax.default_backend()}; "
              "contact-rich trials can differ across platforms")
    trial = viewing.rerun_sweep_trial(located)
    summary = record_trial(out, trial.env, trial.params, trial.records, trial.outcome,
                           options=RecordingOptions(camera=not args.no_camera))
    outcome = jax.tree.map(lambda a: a.item(), trial.outcome)
    from experiments.controllers import difficulty_of, family_of

    print(f"trial {located.controller}:{located.instance} ({family_of(located.instance)}, "
          f"{difficulty_of(located.instance)} instance, "
          f"{located.folder}): success={outcome.success} "
          f"safe={outcome.safety_success} failure={Failure(outcome.failure).name} depth={outcome.depth * 1e3:.2f} mm "
          f"peak lateral F={outcome.peak_lateral_force:.2f} N passivity viol.={outcome.passivity_violations} "
          f"contract viol.={outcome.contract_violations} samples={summary.num_samples}")
    stored = viewing.stored_outcome(located)
    if stored is None:
        print("the sweep has not finished this trial's chunk yet: no stored outcome to compare with")
    else:
        differences = viewing.outcome_differences(trial.outcome, stored)
        print("the rerun matches the sweep's stored outcome bit for bit" if not differences else
              "warning: the rerun differs from the sweep's stored outcome: " + "; ".join(differences))
    if summary.camera_skipped:
        print(f"camera skipped: {summary.camera_skipped}")
    print(f"wrote {summary.path}")
    if not args.no_open:
        print(viewing.open_or_print(summary.path))
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["robot"]:  # delegated whole: the robot side imports no JAX
        from experiments.cli import robot

        return robot.main(argv[1:])
    if argv[:1] == ["train"] and argv[1:2] and argv[1] in ("dp", "act", "octo", "openvla", "demos"):
        from proposals.direct import cli as direct_cli  # torch only; JAX for demos

        return direct_cli.main(argv[1:] if argv[1] == "demos" else argv)
    if argv[:1] == ["serve"]:  # delegated whole, as robot: the server imports no JAX (and needs the serve extra)
        from hardware import serve_cli

        return serve_cli.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "list":
        for name, text in TABLES.items():
            print(f"{name:12s} {text}")
        return 0
    if args.command == "view":
        return view_trial(parser, args)
    return run_tables(parser, args)


if __name__ == "__main__":
    sys.exit(main())
