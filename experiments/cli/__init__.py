"""The `paco` command line, every verb in one package: run the paper's tables, look at a trial, the robot.

    paco run table1              Table 1, both halves: the sampled contract (top), then the controllers (bottom)
    paco run contract            Table 1 (top), the sampled runtime contract and its ablations
    paco run controllers         Table 1 (bottom), the classical controllers and PaCo on matched trials
    paco run insertion           the MJX insertion environment's nominal-source table (easy/medium/hard)
    paco run families            the semantic task families: oracle vs nonsemantic, the material matrix
    paco run table2              Table 2, the counterfactual semantic sweep (11 modes x 3 families x 3 levels)
    paco run table3              Table 3, direct learned-action policies (OpenVLA, DP, ACT, Octo) vs PaCo
    paco run ev                  the EV charging-gun transfer task: oracle vs nonsemantic (8 per difficulty on CPU)
    paco run all                 every table that exists
    paco view --trial oracle:17  rerun one trial of a controllers sweep, write its rerun .rrd, open it
    paco figures                 draw every figure whose stored results exist (`experiments.figures`)
    paco list                    the table names
    paco robot ...               the real-robot runtime and its twin (`experiments.cli.robot`)
    paco serve proposal ...      a proposal server for robot loops on other machines (`hardware.serve_cli`)
    paco data proposal ...       the learned proposal model's training data from the engine (`proposals.vla.generate`)
    paco train proposal ...      train it (`proposals.vla.train`)
    paco eval proposal ...       evaluate it on held-out rows, or --closed-loop against the oracle (`proposals.vla.evaluate`)
    paco train dp|act|octo|openvla --data DEMOS --val DEMOS --out DIR   a direct learned-action policy
    paco train demos --out DEMOS  record the direct policies' demonstrations (`proposals.direct.cli`)

`--trials` depends on the table: insertion trials per difficulty (default 64); controller trials per
controller (default 192, the paper's size, on an accelerator, 48 on a CPU so that the main command
finishes in minutes on two cores; `--full` asks for 192 anywhere); Table 2 paired replicates per family and
difficulty (default 16, the paper's 1584 trials, on an accelerator or with `--full`, 2 on a CPU); Table 3
trials per condition (default 24 in both groups, `--full` the paper's 1200 and 144). The controller, Table 2
and Table 3 sweeps are resumable: they live in `<out>/table1_bottom/`, `<out>/table2/` and `<out>/table3/`, killed
and started again with the same options they compute only what is missing and write the same tables; with
other options they refuse (use another --out, or --fresh).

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
    "ev": "the EV charging-gun transfer task: oracle vs nonsemantic per difficulty (not in all)",
    "table2": "Table 2: the counterfactual semantic sweep, 11 modes x 3 families x 3 difficulties, paired",
    "table3": "Table 3: direct learned-action policies (OpenVLA tokens; DP, ACT, Octo +/- Proj.) vs PaCo",
    "all": "every table: table1 (both halves), insertion, families, table2, table3",
}
PARTS = {"ev": ("ev",), "table1": ("contract", "controllers"), "contract": ("contract",), "controllers": ("controllers",),
         "insertion": ("insertion",), "families": ("families",), "table2": ("table2",), "table3": ("table3",),
         "all": ("contract", "controllers", "insertion", "families", "table2", "table3")}
TABLE2_SWEEP = "table2"  # experiments.table2.SWEEP_NAME
PAPER_TABLE2_REPLICATES, CPU_TABLE2_REPLICATES = 16, 2  # per family x difficulty: 1584 and 198 trials
CPU_TABLE2_CHUNK, ACCELERATOR_TABLE2_CHUNK = 99, 792
TABLE3_TRIALS = {"cpu": (24, 24, 24), "full": (1200, 144, 48)}  # (OpenVLA group, matrix, chunk)
FAMILY_TRIALS = {"cpu": (8, 4), "accelerator": (48, 12), "full": (48, 12)}  # (per family x difficulty, matrix)
INSERTION_TRIALS = 64  # per difficulty
PAPER_CONTROLLER_TRIALS = 192  # per controller, the paper's Table 1 bottom
CPU_CONTROLLER_TRIALS = 48
CPU_CHUNK, ACCELERATOR_CHUNK = 84, 448  # rollouts per saved chunk of the controller sweep


# paco VERB proposal ...: the learned proposal model's commands, delegated whole to their modules
PROPOSAL_VERBS = {"data": ("proposals.vla.generate", "the model's training data from seeded family rollouts"),
                  "train": ("proposals.vla.train", "train the model (seeded, loss curves, safetensors)"),
                  "eval": ("proposals.vla.evaluate", "held-out metrics, or --closed-loop task success vs the oracle")}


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
                     f"{INSERTION_TRIALS}); table2: paired replicates per family and difficulty (default "
                     f"{PAPER_TABLE2_REPLICATES} on an accelerator, {CPU_TABLE2_REPLICATES} on CPU); table3: trials per "
                     f"condition of both groups (default {TABLE3_TRIALS['cpu'][0]})")
    run.add_argument("--full", action="store_true",
                     help=f"the paper's sizes on any device: controllers {PAPER_CONTROLLER_TRIALS} trials each, table2 "
                     f"{PAPER_TABLE2_REPLICATES} replicates (1584 trials), table3 {TABLE3_TRIALS['full'][0]} (OpenVLA group) "
                     f"and {TABLE3_TRIALS['full'][1]} (matrix) trials per condition")
    run.add_argument("--chunk", type=_positive_int("--chunk", 1, 10**6), default=None,
                     help=f"controllers: rollouts per compiled batch and saved chunk (default {CPU_CHUNK} on CPU, "
                     f"{ACCELERATOR_CHUNK} on an accelerator); table3: per chunk, dividing both trial counts")
    run.add_argument("--fresh", action="store_true",
                     help="delete the stored sweeps (controllers, families, table2, table3) in --out and start them over")
    run.add_argument("--live", choices=("auto", "vla", "stand-in"), default="auto",
                     help="table2: the live L+V source: the learned model (vla), or the privileged ideal-parse "
                     "stand-in; auto (default): the model where it loads, else the stand-in")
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
    figures = commands.add_parser("figures", help="draw every figure whose stored results exist (PNG and PDF); "
                                  "list what was skipped and why")
    figures.add_argument("--out", type=Path, default=DEFAULT_OUT,
                         help=f"the results folder `paco run` wrote (default {DEFAULT_OUT})")
    figures.add_argument("--figures", type=Path, default=None, help="where to write them (default <out>/figures)")
    figures.add_argument("--only", nargs="+", default=None, metavar="NAME",
                         help="some of: heatmap shield contact visual (default all)")
    figures.add_argument("--camera-size", type=_positive_int("--camera-size", 8, 256), default=64,
                         help="visual panel: camera frames are SIZE x SIZE pixels (default 64)")
    _add_device(figures)
    commands.add_parser("list", help="list the tables")
    commands.add_parser("robot", help="real-robot runtime: paco robot calibrate|run|report (see paco robot -h)")
    commands.add_parser("serve", help="proposal server: paco serve proposal --source NAME --port N "
                        "(see paco serve -h)")
    for verb, text in PROPOSAL_VERBS.items():
        extra = (" | paco train dp|act|octo|openvla|demos: a direct learned-action policy or its demonstrations"
                 if verb == "train" else "")
        commands.add_parser(verb, help=f"paco {verb} proposal: {text[1]} (see paco {verb} proposal -h){extra}")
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
    if "table3" in parts:  # checked before the first table runs, as the sweeps' settings
        try:
            table3_settings = table3_settings_from(args)
        except ValueError as error:
            return _fail(parser, error)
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
    table2_sweep = None
    if "table2" in parts:
        from experiments import table2
        from experiments.sweep import SweepBusy

        try:
            table2_settings = table2_settings_from(args, accelerator=jax.default_backend() != "cpu")
            table2_sweep = table2.open_table2_sweep(table2_settings, args.out, fresh=args.fresh,
                                                    allow_code_change=args.allow_code_change)
        except (ValueError, SweepBusy) as error:
            if sweep is not None:
                sweep.close()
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
        if "table2" in parts:
            print()
            table2.run(table2_settings, args.out, sweep=table2_sweep)
        if "table3" in parts:
            from experiments import table3

            print()
            table3.run(table3_settings, args.out, fresh=args.fresh)
        if "ev" in parts:
            from experiments import ev

            print()
            on_cpu = jax.default_backend() == "cpu" and not args.full
            trials = args.trials if args.trials is not None else (ev.CPU_TRIALS if on_cpu else ev.FULL_TRIALS)
            ev.run(ev.EvSettings(trials=trials, seed=args.seed), args.out)
    finally:
        if sweep is not None:
            sweep.close()
        if table2_sweep is not None:
            table2_sweep.close()
    return 0


def table2_settings_from(args, accelerator: bool):
    """Table 2's settings from the options: `--trials` is replicates per family and difficulty, `--chunk`
    rollouts per saved chunk (both only where the table run is table2 itself)."""
    from experiments.table2 import LIVE_SOURCE, Table2Settings

    own = args.table == "table2"
    if args.full:
        replicates = PAPER_TABLE2_REPLICATES
    elif args.trials is not None and own:
        replicates = args.trials
    else:
        replicates = PAPER_TABLE2_REPLICATES if accelerator else CPU_TABLE2_REPLICATES
    if args.chunk is not None and own:
        chunk = args.chunk
    else:
        chunk = ACCELERATOR_TABLE2_CHUNK if accelerator else CPU_TABLE2_CHUNK
    live = LIVE_SOURCE if args.live == "vla" else args.live  # the option's short name for the learned model
    return Table2Settings(replicates=replicates, seed=args.seed, chunk=chunk, live=live)


def table3_settings_from(args):
    """Table 3's settings from the options: `--trials` is trials per condition of both groups and `--chunk`
    rollouts per saved chunk (both only where the table run is table3 itself); `--full` the paper's sizes."""
    from experiments.table3 import Table3Settings

    openvla_trials, matrix_trials, chunk = TABLE3_TRIALS["full" if args.full else "cpu"]
    if args.trials is not None and args.table == "table3":
        openvla_trials = matrix_trials = args.trials
        chunk = args.chunk or args.trials
    elif args.chunk is not None and args.table == "table3":
        chunk = args.chunk
    return Table3Settings(openvla_trials=openvla_trials, matrix_trials=matrix_trials, seed=args.seed, chunk=chunk)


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


def draw_figures(parser, args) -> int:
    """`paco figures`: check the options, then draw what exists and say what was skipped."""
    names = ("heatmap", "shield", "contact", "visual")  # experiments.figures.FIGURE_NAMES (it imports matplotlib)
    try:
        only = tuple(args.only) if args.only else names
        unknown = [name for name in only if name not in names]
        if unknown:
            raise UsageError(f"--only: unknown figures {unknown}; choose from {', '.join(names)}")
        if not args.out.is_dir():
            raise UsageError(f"--out {args.out} is not a folder (run `paco run all --out {args.out}` first)")
        figures_dir = args.figures or args.out / "figures"
        _check_writable(figures_dir, "--figures")
        if any(name != "heatmap" for name in only):
            _apply_device(args.device)
    except UsageError as error:
        return _fail(parser, error)
    from experiments import figures

    results = figures.draw_all(args.out, figures_dir, only=only, camera_size=args.camera_size)
    drawn = [r for r in results if isinstance(r, figures.Drawn)]
    skipped = [r for r in results if isinstance(r, figures.Skipped)]
    print(f"{len(drawn)} figure{'s' * (len(drawn) != 1)} drawn in {figures_dir}"
          + (f"; skipped: {', '.join(r.name for r in skipped)}" if skipped else ""))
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
    if argv[:1] and argv[0] in PROPOSAL_VERBS and argv[1:2] == ["proposal"]:
        return importlib.import_module(PROPOSAL_VERBS[argv[0]][0]).main(argv[2:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in PROPOSAL_VERBS:
        parser.error(f"paco {args.command} takes one subject: proposal (paco {args.command} proposal -h)")
    if args.command == "list":
        for name, text in TABLES.items():
            print(f"{name:12s} {text}")
        return 0
    if args.command == "view":
        return view_trial(parser, args)
    if args.command == "figures":
        return draw_figures(parser, args)
    return run_tables(parser, args)


if __name__ == "__main__":
    sys.exit(main())
