"""Record one insertion trial to a rerun `.rrd` file, and open it if a viewer can.

    python -m experiments.view_trial --out trial.rrd [--difficulty easy] [--seed N] [--num-steps N]
                                     [--no-camera] [--open]
    paco view --trial oracle:17 [--sweep DIR] [--out FILE.rrd] [--no-open]     (experiments/cli.py)

Owns `run_trial` (one sampled instance rolled out under the shield with the scripted nominal source),
the sweep-trial path of `paco view` (`parse_trial_id`, `locate_sweep_trial`, which check an ID against a
sweep's manifest before anything compiles, and `rerun_sweep_trial`, which rebuilds that trial's instance
and key exactly as the sweep did and replays it in the sweep's own compiled batch, recording every sample),
`viewer_command` (whether and how a viewer can be started here) and `main`. Rollouts are compiled once per
(environment config, number of samples, source) and reused. The file is always written without a viewer;
it is then opened in the `rerun` viewer only where a `rerun` binary is on PATH (or beside this Python)
and, on Linux, a display exists; otherwise the path is printed. JAX and the environment are imported only
when a trial runs, so the CLI can check an ID (and apply --device) first.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple


class Trial(NamedTuple):
    env: Any  # envs.insertion.InsertionEnv
    params: Any  # envs.tasks.TaskParams, one instance
    final_state: Any  # envs.insertion.EnvState (None for a replayed sweep trial: its records end the same)
    records: Any  # envs.insertion.SampleRecord, one per sample
    outcome: Any  # envs.insertion.Outcome


@functools.lru_cache(maxsize=4)
def compiled_rollout(config, num_steps: int):
    """`(env, jitted (params, key) -> (final state, records, outcome))` for the nominal source."""
    import jax

    from envs.insertion import InsertionEnv
    from envs.nominal import nominal_source
    from envs.rollout import rollout

    env = InsertionEnv(config)
    source = nominal_source()
    return env, jax.jit(lambda params, key: rollout(env, params, key, source, num_steps=num_steps))


def run_trial(difficulty: str = "easy", seed: int = 0, *, num_steps: int | None = None, config=None) -> Trial:
    """One instance from `sample_task(difficulty)` with seed `seed`, rolled out for `num_steps` samples
    (default: the trial's time limit)."""
    import jax

    from envs.insertion import EnvConfig
    from envs.tasks import DIFFICULTIES, sample_task

    config = EnvConfig() if config is None else config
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


# ------------------------------------------------------------------------------------ one trial of a sweep

_TRIAL_ID = re.compile(r"^([A-Za-z0-9][A-Za-z0-9_.-]*):(\d+)$")


class SweepTrial(NamedTuple):
    """Where a trial ID points: a sweep folder, its manifest, the controller and the instance."""

    folder: Path
    manifest: dict
    controller: str
    controller_index: int
    instance: int


def parse_trial_id(text: str) -> tuple[str, int]:
    """'oracle:17' -> ('oracle', 17); a clear ValueError for anything else."""
    match = _TRIAL_ID.match(text.strip()) if isinstance(text, str) else None
    if match is None:
        raise ValueError(f"--trial must be CONTROLLER:INDEX (e.g. oracle:17), got {text!r}")
    return match.group(1), int(match.group(2))


def locate_sweep_trial(folder, trial_id: str) -> SweepTrial:
    """Check `trial_id` against the controllers sweep in `folder` (its manifest only: no JAX, no compile)."""
    from experiments.sweep import read_manifest

    controller, instance = parse_trial_id(trial_id)
    folder = Path(folder)
    manifest = read_manifest(folder)
    controllers, trials = manifest.get("controllers"), manifest.get("trials")
    is_controllers_sweep = isinstance(controllers, list) and isinstance(trials, int)
    if not is_controllers_sweep:
        raise ValueError(f"the sweep in {str(folder)!r} is not a controllers sweep (its manifest names no "
                         "controllers and trials)")
    if controller not in controllers:
        raise ValueError(f"--trial {trial_id}: controller {controller!r} is not in this sweep; it ran "
                         f"{', '.join(controllers)}")
    if not instance < trials:
        raise ValueError(f"--trial {trial_id}: index must be in [0, {trials}) (the sweep ran {trials} trials per "
                         f"controller), got {instance}")
    return SweepTrial(folder, manifest, controller, controllers.index(controller), instance)


def check_same_code(located: SweepTrial):
    """The current code must build the manifest the sweep was made with, or the rerun is another trial."""
    from experiments.controllers import CODE_MODULES, controller_manifest, settings_from_manifest
    from experiments.sweep import canonical, code_digest, manifest_differences

    settings = settings_from_manifest(located.manifest)
    current = canonical(dict(controller_manifest(settings), sweep_items=located.manifest.get("sweep_items"),
                             sweep_chunk_size=located.manifest.get("sweep_chunk_size"),
                             sweep_code=code_digest(CODE_MODULES)))
    differences = [d for d in manifest_differences(current, located.manifest) if not d.startswith("platform ")]
    if differences:
        raise ValueError(f"the sweep in {str(located.folder)!r} was made with other code or settings ("
                         + "; ".join(differences) + "): this checkout cannot rebuild its trials")


def rerun_sweep_trial(located: SweepTrial) -> Trial:
    """The located trial replayed exactly as the sweep ran it, with every sample recorded.

    A trial's contact transients depend on float rounding, and XLA rounds a program's operations in its own
    way: the same instance and key run alone (or in another batch) can peak at another lateral force. So the
    trial's whole chunk is rerun through the sweep's own batch rollout (the switch source, the same padded
    items in the same order) with records on, and the trial's row is taken out: that reproduces the stored
    outcome bit for bit on the platform the sweep ran on.
    """
    import jax

    from experiments.controllers import (
        compiled_batch,
        item_of,
        rollout_items,
        settings_from_manifest,
        trial_tasks,
    )
    from experiments.sweep import item_chunk

    check_same_code(located)
    settings = settings_from_manifest(located.manifest)
    env, _, _ = compiled_batch(settings.controllers, settings.env_config, True)
    item = item_of(located.instance, located.controller_index, len(settings.controllers))
    where = item_chunk(settings.items, settings.chunk, item)
    tasks = trial_tasks(settings.seed, settings.trials, env.config.scene)
    outcome, records = rollout_items(settings, where.items, tasks, record=True)
    take = lambda tree: jax.tree.map(lambda leaf: leaf[where.row], tree)
    params = jax.tree.map(lambda leaf: jax.numpy.asarray(leaf[located.instance]), tasks)
    return Trial(env, params, None, take(records), take(outcome))


def stored_outcome(located: SweepTrial) -> dict | None:
    """The sweep's own outcome of this trial if its chunk is finished (None while it is still running)."""
    from experiments.controllers import item_of
    from experiments.sweep import finished_item

    item = item_of(located.instance, located.controller_index, len(located.manifest["controllers"]))
    return finished_item(located.folder, item)


def outcome_differences(outcome, stored: dict) -> list[str]:
    """'field: rerun X, sweep Y' for each outcome field that is not bit for bit the stored one."""
    import numpy as np

    values = outcome._asdict()
    differences = []
    for field, stored_value in stored.items():
        mine = np.asarray(values[field])
        if not np.array_equal(mine, stored_value, equal_nan=np.issubdtype(mine.dtype, np.floating)):
            differences.append(f"{field}: rerun {mine.tolist()}, sweep {np.asarray(stored_value).tolist()}")
    return differences


# --------------------------------------------------------------------------------------------- viewer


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


def open_or_print(path) -> str:
    """Start the viewer on `path` where one can start here; the line to print either way."""
    command = viewer_command(path)
    if command is None:
        return (f"no rerun viewer can start here (no rerun binary, or no display); open {path} elsewhere with "
                "`rerun <file>`")
    subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return f"opened {path} in {command[0]}"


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
    from envs.tasks import DIFFICULTIES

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
    import jax

    from envs.insertion import Failure
    from envs.recording import RecordingOptions, record_trial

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
        print(open_or_print(summary.path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
