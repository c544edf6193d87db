"""The insertion environment's own table: the scripted nominal source on easy, medium and hard instances.

Owns `InsertionSettings` and `run`: `trials` sampled instances per difficulty (seeded), rolled out under
the full shield with `envs.rollout.make_batch_rollout` (all local devices), summarised per difficulty as
task success, safety success and trials with a passivity violation (Wilson 95% intervals), mean time to
insert, mean and max peak lateral force, and why the failures failed. It is the environment's health
check: the paper's controller comparison (Table 1 bottom) runs other sources through this same path.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.nominal import nominal_source
from envs.rollout import make_batch_rollout
from envs.tasks import sample_tasks
from experiments.tables import provenance
from paco_jax.reporting import Table, rate_with_interval, write_table

DIFFICULTY_ORDER = ("easy", "medium", "hard")


@dataclasses.dataclass(frozen=True)
class InsertionSettings:
    trials: int = 64  # per difficulty
    seed: int = 2026
    chunk: int = 4096  # instances per compiled batch
    env_config: object = None  # envs.insertion.EnvConfig (default: its defaults)

    def __post_init__(self):
        if self.env_config is None:
            object.__setattr__(self, "env_config", EnvConfig())
        elif not isinstance(self.env_config, EnvConfig):
            raise ValueError(f"env_config must be an EnvConfig, got {type(self.env_config).__name__}")
        if not (isinstance(self.trials, int) and 1 <= self.trials <= 10**7):
            raise ValueError(f"trials must be an integer in [1, 10^7], got {self.trials!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"chunk must be an integer >= 1, got {self.chunk!r}")


def run_difficulty(env, rollout, difficulty: str, trials: int, key, chunk: int):
    """Outcomes of `trials` instances as numpy arrays, in chunks of at most `chunk` (one compile per size)."""
    parts = []
    for start in range(0, trials, chunk):
        count = min(chunk, trials - start)
        chunk_key = jax.random.fold_in(key, start)
        params = sample_tasks(jax.random.fold_in(chunk_key, 0), count, env.config.scene, difficulty)
        keys = jax.random.split(jax.random.fold_in(chunk_key, 1), count)
        outcome, _ = rollout(params, keys)
        parts.append(jax.device_get(outcome))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def _row(difficulty: str, outcome) -> list[str]:
    n = len(outcome.success)
    inserted = np.isfinite(outcome.time_to_insert_s) & outcome.success
    failures = {Failure(code).name.lower(): int(np.sum(outcome.failure == code)) for code in np.unique(outcome.failure)
                if code != Failure.NONE}
    return [difficulty, str(n), rate_with_interval(int(outcome.success.sum()), n),
            rate_with_interval(int(outcome.safety_success.sum()), n),
            rate_with_interval(int(np.sum(outcome.passivity_violations > 0)), n),
            f"{np.mean(outcome.time_to_insert_s[inserted]):.2f}" if inserted.any() else "-",
            f"{np.mean(outcome.peak_lateral_force):.2f} / {np.max(outcome.peak_lateral_force):.2f}",
            ", ".join(f"{name} {count}" for name, count in sorted(failures.items())) or "-"]


def run(settings: InsertionSettings, out_dir: Path, progress=print) -> Table:
    env = InsertionEnv(settings.env_config)
    rollout = make_batch_rollout(env, nominal_source())
    key = jax.random.key(settings.seed)
    rows, started = [], time.perf_counter()
    for index, difficulty in enumerate(DIFFICULTY_ORDER):
        outcome = run_difficulty(env, rollout, difficulty, settings.trials, jax.random.fold_in(key, index),
                                 settings.chunk)
        rows.append(_row(difficulty, outcome))
        progress(f"  {difficulty}: {rows[-1][2]} task success ({time.perf_counter() - started:.0f} s)")
    table = Table(
        name="insertion_nominal",
        title="Insertion environment: scripted nominal source under the full shield",
        columns=["Difficulty", "N", "Task", "Safe", "Viol.", "Time to insert (s)", "Peak lateral F mean / max (N)",
                 "Failures"],
        rows=rows,
        provenance=provenance(settings.seed, trials_per_difficulty=settings.trials,
                              devices=f"{len(jax.devices())} x {jax.devices()[0].device_kind}"),
        notes=["Task: inserted 4.5 mm with lateral error <= 0.5 mm and no safety stop; Safe: no stop, no hard "
               "threshold event, no passivity violation; Viol.: trials with an applied passivity violation.",
               "Rates with Wilson 95% intervals."])
    print(table.markdown())
    write_table(table, out_dir)
    return table
