"""The EV charging-gun transfer task in simulation: the oracle script and the nonsemantic shield on the same
instances (`paco run ev`).

Owns `EvSettings` and `run`: `trials` EV instances per difficulty (`envs.ev.sample_ev_tasks`, seeded), each
rolled out by both sources with the same rollout key, in one compiled batch
(`proposals.switch_source(["oracle", "nonsemantic"])`, all local devices), summarised per difficulty and
overall as task and safety success (Wilson 95% intervals), paired b/c with the exact McNemar p, time to
insert, peak held force (what breaks the press fit in) and peak lateral force, and the failures. CPU-small
by default (8 per difficulty); `--trials N` or `--full` (64) on an accelerator.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.ev import EV_DIFFICULTIES, ev_env_config, sample_ev_tasks
from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.rollout import make_batch_rollout
from experiments.tables import provenance
from paco_jax.reporting import Table, mcnemar_exact, paired_counts, rate_with_interval, write_table
from proposals import switch_source

SOURCES = ("oracle", "nonsemantic")
DIFFICULTY_ORDER = ("easy", "medium", "hard")
CPU_TRIALS, FULL_TRIALS = 8, 64


@dataclasses.dataclass(frozen=True)
class EvSettings:
    trials: int = CPU_TRIALS  # per difficulty, each run by both sources
    seed: int = 2026
    chunk: int = 1024  # instances (x 2 sources) per compiled batch
    env_config: object = None  # envs.insertion.EnvConfig (default envs.ev.ev_env_config())

    def __post_init__(self):
        if self.env_config is None:
            object.__setattr__(self, "env_config", ev_env_config())
        elif not isinstance(self.env_config, EnvConfig) or not self.env_config.scene.pins:
            raise ValueError("env_config must be the EV task's EnvConfig (envs.ev.ev_env_config)")
        if not (isinstance(self.trials, int) and 1 <= self.trials <= 10**6):
            raise ValueError(f"trials must be an integer in [1, 10^6], got {self.trials!r}")
        if not (isinstance(self.chunk, int) and self.chunk >= 1):
            raise ValueError(f"chunk must be an integer >= 1, got {self.chunk!r}")


@functools.lru_cache(maxsize=2)
def compiled_batch(env_config):
    env = InsertionEnv(env_config)
    return env, make_batch_rollout(env, switch_source(list(SOURCES), env.config.shield))


def run_difficulty(settings: EvSettings, difficulty: str, key) -> dict:
    """source -> outcomes (numpy) of the `trials` instances of `difficulty`, paired by instance and key."""
    env, rollout = compiled_batch(settings.env_config)
    parts = {name: [] for name in SOURCES}
    for start in range(0, settings.trials, settings.chunk):
        count = min(settings.chunk, settings.trials - start)
        chunk_key = jax.random.fold_in(key, start)
        params = sample_ev_tasks(jax.random.fold_in(chunk_key, 0), count, difficulty)
        keys = jax.random.split(jax.random.fold_in(chunk_key, 1), count)
        both = jax.tree.map(lambda x: jnp.concatenate([x] * len(SOURCES)), (params, keys))
        index = jnp.repeat(jnp.arange(len(SOURCES), dtype=jnp.int32), count)
        outcome, _ = rollout(*both, index)
        outcome = jax.device_get(outcome)
        for s, name in enumerate(SOURCES):
            parts[name].append(jax.tree.map(lambda x: x[s * count:(s + 1) * count], outcome))
    return {name: jax.tree.map(lambda *xs: np.concatenate(xs), *chunks) for name, chunks in parts.items()}


def _failures(outcome) -> str:
    codes, counts = np.unique(outcome.failure[~outcome.success], return_counts=True)
    return ", ".join(f"{Failure(int(c)).name.lower()} {int(n)}" for c, n in zip(codes, counts)) or "-"


def _row(label: str, outcomes: dict) -> list:
    oracle, nonsemantic = outcomes["oracle"], outcomes["nonsemantic"]
    n = len(oracle.success)
    b, c = paired_counts(oracle.success, nonsemantic.success)
    p = mcnemar_exact(b, c)
    cells = [label, str(n)]
    for outcome in (oracle, nonsemantic):
        inserted = outcome.success & np.isfinite(outcome.time_to_insert_s)
        cells += [rate_with_interval(int(outcome.success.sum()), n), rate_with_interval(int(outcome.safety_success.sum()), n),
                  f"{np.mean(outcome.time_to_insert_s[inserted]):.2f}" if inserted.any() else "-",
                  f"{np.median(outcome.peak_held_force):.1f} / {np.max(outcome.peak_held_force):.1f}"]
    cells += [f"{b}/{c}, p={'<0.001' if p < 0.001 else f'{p:.3f}'}", _failures(oracle), _failures(nonsemantic)]
    return cells


def run(settings: EvSettings, out_dir: Path, progress=print) -> Table:
    key = jax.random.key(settings.seed)
    rows, everything, started = [], {name: [] for name in SOURCES}, time.perf_counter()
    for index, difficulty in enumerate(DIFFICULTY_ORDER):
        outcomes = run_difficulty(settings, difficulty, jax.random.fold_in(key, index))
        rows.append(_row(difficulty, outcomes))
        for name in SOURCES:
            everything[name].append(outcomes[name])
        progress(f"  {difficulty}: oracle {rows[-1][2]}, nonsemantic {rows[-1][6]} ({time.perf_counter() - started:.0f} s)")
    rows.append(_row("all", {name: jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
                             for name, parts in everything.items()}))
    limits = ", ".join(f"{d}: start +-{1e3 * v.lateral_m:g} mm / +-{v.angle_rad:g} rad, belief +-{1e3 * v.belief_m:g} mm"
                       for d, v in EV_DIFFICULTIES.items())
    table = Table(
        name="ev_gun",
        title="EV charging-gun transfer task: oracle script vs nonsemantic shield (simulation)",
        columns=["Difficulty", "N", "Oracle Task", "Oracle Safe", "Oracle time (s)", "Oracle held F median / max (N)",
                 "Nonsemantic Task", "Nonsemantic Safe", "Nonsemantic time (s)",
                 "Nonsemantic held F median / max (N)", "b/c, exact McNemar", "Oracle failures", "Nonsemantic failures"],
        rows=rows,
        provenance=provenance(settings.seed, trials_per_difficulty=settings.trials,
                              devices=f"{len(jax.devices())} x {jax.devices()[0].device_kind}",
                              wall_s=round(time.perf_counter() - started, 1)),
        notes=["Task: the pins 8 mm into their holes (28 mm below the shroud's mouth) with the lateral error <= 0.5 mm "
               "and no safety stop; Safe: no stop, no hard threshold event, no held force above the part's 150 N, "
               "no passivity violation. Held F: the largest contact force held for 12 ms (the press fit's break-in).",
               f"Instances (envs.ev): {limits}; shroud clearance 0.3-0.6 mm (y), 150 um press fit (x), chamfer 1.5-2.5 mm.",
               "b/c: instances only the oracle / only the nonsemantic shield inserts. Rates with Wilson 95% intervals."])
    print(table.markdown())
    write_table(table, out_dir)
    return table
