"""Record one insertion trial of the nominal source to a rerun `.rrd` file, and open it if a viewer can.

    python -m experiments.view_trial --out trial.rrd [--difficulty easy] [--seed N] [--num-steps N]
                                     [--no-camera] [--open]

Owns `run_trial` (one sampled instance rolled out under the shield with the scripted nominal source),
`viewer_command` (whether and how a viewer can be started here) and `main`. The trial is compiled once per
(environment config, number of samples) and reused, so a second trial of the same length is fast. The file
is always written without a viewer; `--open` then starts the `rerun` viewer on it only where a `rerun`
binary is on PATH (or beside this Python) and, on Linux, a display exists; otherwise it prints the path.
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax

from envs.insertion import EnvConfig, EnvState, Failure, InsertionEnv, Outcome, SampleRecord
from envs.nominal import nominal_source
from envs.recording import RecordingOptions, record_trial
from envs.tasks import DIFFICULTIES, TaskParams, sample_task


class Trial(NamedTuple):
    env: InsertionEnv
    params: TaskParams
    final_state: EnvState
    records: SampleRecord
    outcome: Outcome


@functools.lru_cache(maxsize=4)
def compiled_rollout(config: EnvConfig, num_steps: int):
    """`(env, jitted (params, key) -> (final state, records, outcome))` for the nominal source."""
    env = InsertionEnv(config)
    source = nominal_source()
    return env, jax.jit(lambda params, key: env.rollout(params, key, source, num_steps=num_steps))


def run_trial(difficulty: str = "easy", seed: int = 0, *, num_steps: int | None = None,
              config: EnvConfig = EnvConfig()) -> Trial:
    """One instance from `sample_task(difficulty)` with seed `seed`, rolled out for `num_steps` samples
    (default: the trial's time limit)."""
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {sorted(DIFFICULTIES)}, got {difficulty!r}")
    num_steps = config.max_steps if num_steps is None else num_steps
    if not (isinstance(num_steps, int) and num_steps >= 1):
        raise ValueError(f"num_steps must be an integer >= 1, got {num_steps!r}")
    env, rollout = compiled_rollout(config, num_steps)
    task_key, rollout_key = jax.random.split(jax.random.PRNGKey(seed))
    params = sample_task(task_key, config.scene, difficulty)
    final_state, records, outcome = rollout(params, rollout_key)
    return Trial(env, params, final_state, records, outcome)


def viewer_command(path, *, which=shutil.which, environ=None, platform: str | None = None,
                   executable: str = sys.executable) -> list | None:
    """The command that opens `path` in the rerun viewer, or None where no viewer can start here."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    binary = which("rerun")
    if binary is None:
        beside = Path(executable).parent / "rerun"
        binary = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
    if binary is None:
        return None
    if platform.startswith("linux") and not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
        return None
    return [binary, str(path)]


def _seed(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be an integer, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"--seed must be in [0, 2^32), got {value}")
    return value


def _num_steps(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--num-steps must be an integer, got {text!r}") from None
    if not 1 <= value <= 10**6:
        raise argparse.ArgumentTypeError(f"--num-steps must be in [1, 10^6], got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.view_trial",
                                     description="Record one nominal insertion trial to a rerun .rrd file.")
    parser.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    parser.add_argument("--difficulty", choices=sorted(DIFFICULTIES), default="easy")
    parser.add_argument("--seed", type=_seed, default=0)
    parser.add_argument("--num-steps", type=_num_steps, default=None,
                        help="control samples to simulate (default: the trial's time limit)")
    parser.add_argument("--no-camera", action="store_true", help="do not try MuJoCo's offscreen renderer")
    parser.add_argument("--open", action="store_true",
                        help="open the file in the rerun viewer if one can start here (else print the path)")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.out.suffix != ".rrd":
        build_parser().error(f"--out must end in .rrd, got {str(args.out)!r}")
    if not args.out.parent.is_dir():
        build_parser().error(f"--out's folder {str(args.out.parent)!r} does not exist")
    trial = run_trial(args.difficulty, args.seed, num_steps=args.num_steps)
    summary = record_trial(args.out, trial.env, trial.params, trial.records, trial.outcome,
                           options=RecordingOptions(camera=not args.no_camera))
    outcome = jax.tree.map(lambda a: a.item(), trial.outcome)
    print(f"trial: {args.difficulty}, seed {args.seed}: success={outcome.success} "
          f"failure={Failure(outcome.failure).name} depth={outcome.depth * 1e3:.2f} mm "
          f"samples={summary.num_samples}")
    if summary.camera_skipped:
        print(f"camera skipped: {summary.camera_skipped}")
    elif summary.camera_frames:
        print(f"camera: {summary.camera_frames} frames")
    print(f"wrote {summary.path}")
    if args.open:
        command = viewer_command(summary.path)
        if command is None:
            print(f"no rerun viewer can start here (no rerun binary, or no display); open {summary.path} "
                  "elsewhere with `rerun <file>`")
        else:
            subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            print(f"opened {summary.path} in {command[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
