"""The `paco` command line: run the paper's tables.

    paco run contract            Table 1 (top), the sampled runtime contract and its ablations
    paco run table1              Table 1 as far as it exists (the top; the bottom needs the insertion env)
    paco run insertion           the MJX insertion environment's nominal-source table (easy/medium/hard)
    paco run all                 every table that exists so far
    paco list                    the table names
    paco robot ...               the real-robot runtime and its twin (hardware/robot_cli.py)

Options are checked before any work starts (sizes, seed, dtype, device, output folder), and a bad one is
reported with the option's name and its limit. JAX is imported only after `--device` is applied.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent / "results"
TABLES = {
    "contract": "Table 1 (top): sampled runtime contract, No Proj. vs PaCo + Proj., ablations, at scale",
    "table1": "Table 1: the top half (contract); the bottom half arrives with the controller baselines",
    "insertion": "the insertion environment under the shield: nominal source on easy/medium/hard instances",
    "all": "every table that exists so far",
}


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paco", description="PaCo-VLA evaluation engine: run the paper's tables.")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run one table or all of them")
    run.add_argument("table", help="one of: " + ", ".join(TABLES))
    run.add_argument("--n", type=_positive_int("--n", 1, 10**10), default=1000,
                     help="adversarial samples per condition (default 1000, as the paper)")
    run.add_argument("--scale-n", type=_positive_int("--scale-n", 0, 10**11), default=1_000_000,
                     help="samples of the at-scale row (default 10^6; 0 skips it)")
    run.add_argument("--sequences", type=_positive_int("--sequences", 0, 10**7), default=256,
                     help="scanned sequences carrying the tank (default 256; 0 skips them)")
    run.add_argument("--steps", type=_positive_int("--steps", 1, 10**7), default=1000,
                     help="samples per sequence (default 1000)")
    run.add_argument("--trials", type=_positive_int("--trials", 1, 10**7), default=64,
                     help="insertion trials per difficulty (default 64; thousands on a GPU)")
    run.add_argument("--seed", type=_positive_int("--seed", 0, 2**32 - 1), default=2026)
    run.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    run.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto",
                     help="auto: the accelerator if JAX sees one, else the CPU")
    run.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    commands.add_parser("list", help="list the tables")
    commands.add_parser("robot", help="real-robot runtime: paco robot calibrate|run|report (see paco robot -h)")
    return parser


def _check_writable(folder: Path):
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".paco-write-test-"):
            pass
    except OSError as error:
        raise UsageError(f"--out {folder} is not a writable folder: {error.strerror or error}") from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["robot"]:  # delegated whole: the robot side imports no JAX
        from hardware import robot_cli

        return robot_cli.main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "list":
        for name, text in TABLES.items():
            print(f"{name:10s} {text}")
        return 0
    try:
        if args.table not in TABLES:
            raise UsageError(f"unknown table {args.table!r}; choose one of: {', '.join(TABLES)}")
        _check_writable(args.out)
    except UsageError as error:
        parser.exit(2, f"paco: error: {error}\n")
    if args.device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    import jax  # after JAX_PLATFORMS is set

    if args.device == "gpu" and jax.default_backend() == "cpu":
        parser.exit(2, "paco: error: --device gpu, but JAX sees no accelerator (install paco-jax[gpu])\n")
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from experiments import contract

    if args.table in ("contract", "table1", "all"):
        settings = contract.ContractSettings(n=args.n, scale_n=args.scale_n, sequences=args.sequences,
                                             steps=args.steps, seed=args.seed, dtype=args.dtype)
        contract.run(settings, args.out)
    if args.table in ("insertion", "all"):
        from experiments import insertion

        insertion.run(insertion.InsertionSettings(trials=args.trials, seed=args.seed), args.out)
    if args.table in ("table1", "all"):
        print("Table 1 (bottom), the controller comparison, needs the classical baselines: not built yet.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
