"""The semantic task families' own tables: what each family asks of a source, and the material calibration.

Owns `FamiliesSettings`, the sweep (`families_manifest`, `open_families_sweep`, resumable and chunked like
Table 1's), the two tables it writes and `run`:

* `families`: for each family (binding, material, recovery) and difficulty, the oracle script (privileged: it
  reads the target, the material and the fixture's motion) against the nonsemantic shield (no language, no
  vision) on the same instances with the same keys: Task and Safe with Wilson 95% intervals, the exact
  McNemar test of the pair, and why trials failed. Each family has to separate the two.
* `material_matrix`: the material family calibrated with the oracle: for each material (rubber, plastic,
  metal) and each compliance regime (soft, medium, stiff), the oracle forced to that regime on the same
  instances: the regime the material needs must insert it, and each other one must fail measurably (part
  overload, jam or timeout), or the family would not test material semantics.

Items (one rollout each) are laid out family-table first: instance i of the families table is family
`FAMILIES[i % 3]`, difficulty `DIFFICULTY_NAMES[(i // 3) % 3]`, replicate i // 9, run by the oracle (item 2i)
and the nonsemantic shield (item 2i + 1); then instance j of the matrix is material j % 3, difficulty
`DIFFICULTY_NAMES[(j // 3) % 3]`, replicate j // 9, run with regimes soft, medium, stiff (items 3j + r).
Instance i is drawn from `envs.families.instance_rng(seed, i)` alone (matrix instances from purpose 1), and
its rollout key is `fold_in(key(seed), item)`, so nothing depends on how the sweep is chunked. Every item
runs in one compiled batch: `proposals.switch_source(["oracle", "nonsemantic"])` with per-item settings.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import language
from envs.families import family_config, instance_rng, sample_instance, stack_instances
from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.rollout import make_batch_rollout
from envs.scene import MATERIALS
from envs.tasks import DIFFICULTY_NAMES
from experiments.sweep import Sweep, code_digest, open_sweep
from experiments.tables import provenance
from paco_jax.constants import REGIMES
from paco_jax.reporting import Table, format_p, mcnemar_exact, paired_counts, rate_with_interval, write_table
from proposals import SwitchSettings, switch_source

SWEEP_NAME = "families"
SOURCES = ("oracle", "nonsemantic")
CODE_MODULES = ("experiments.families", "experiments.sweep")
ITEM_SCHEME = 1  # bump when the instance/key derivation changes: old sweeps then refuse to resume
MAX_TRIALS = 10**5


@dataclasses.dataclass(frozen=True)
class FamiliesSettings:
    trials: int = 48  # instances per family and difficulty (the families table)
    matrix_trials: int = 12  # instances per material and difficulty (the material matrix)
    seed: int = 2026
    chunk: int = 96  # rollouts per compiled batch and saved chunk
    env_config: object = None  # default: envs.families.family_config()

    def __post_init__(self):
        for name, low in (("trials", 1), ("matrix_trials", 0), ("chunk", 1)):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and low <= value <= MAX_TRIALS):
                raise ValueError(f"families setting {name} must be an integer in [{low}, {MAX_TRIALS}], got {value!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed <= 2**32 - 1):
            raise ValueError(f"families setting seed must be an integer in [0, 2^32 - 1], got {self.seed!r}")
        if self.env_config is None:
            object.__setattr__(self, "env_config", family_config())
        elif not isinstance(self.env_config, EnvConfig):
            raise ValueError(f"families setting env_config must be an EnvConfig, got {type(self.env_config).__name__}")

    @property
    def family_instances(self) -> int:
        return self.trials * len(language.FAMILIES) * len(DIFFICULTY_NAMES)

    @property
    def matrix_instances(self) -> int:
        return self.matrix_trials * len(language.MATERIALS) * len(DIFFICULTY_NAMES)

    @property
    def items(self) -> int:
        return self.family_instances * len(SOURCES) + self.matrix_instances * len(REGIMES)


# --------------------------------------------------------------------------------------------- the items


def family_instance(settings: FamiliesSettings, i: int):
    family = language.FAMILIES[i % 3]
    difficulty = DIFFICULTY_NAMES[(i // 3) % 3]
    return sample_instance(instance_rng(settings.seed, i), family, difficulty)


def matrix_instance(settings: FamiliesSettings, j: int):
    material, difficulty = j % 3, DIFFICULTY_NAMES[(j // 3) % 3]
    return sample_instance(instance_rng(settings.seed, j, 1), "material", difficulty, material=material)


def item_plan(settings: FamiliesSettings, item: int) -> tuple:
    """(instance, source index, forced regime or -1) of one sweep item."""
    families_items = settings.family_instances * len(SOURCES)
    if item < families_items:
        return family_instance(settings, item // 2), item % 2, -1
    j, regime = divmod(item - families_items, len(REGIMES))
    return matrix_instance(settings, j), 0, regime


@functools.lru_cache(maxsize=2)
def compiled_batch(env_config):
    env = InsertionEnv(env_config)
    switch = switch_source(list(SOURCES), env.config.shield)
    return env, make_batch_rollout(env, switch)


def rollout_items(settings: FamiliesSettings, items: np.ndarray):
    env, rollout = compiled_batch(settings.env_config)
    plans = [item_plan(settings, int(item)) for item in items]
    params = jax.tree.map(jnp.asarray, stack_instances([plan[0] for plan in plans]))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(settings.seed), i))(jnp.asarray(items, jnp.uint32))
    index = jnp.asarray([plan[1] for plan in plans], jnp.int32)
    regime = jnp.asarray([plan[2] for plan in plans], jnp.int32)
    outcome, _ = rollout(params, keys, SwitchSettings(index, (regime, None)))
    return outcome


def families_manifest(settings: FamiliesSettings) -> dict:
    return {"table": SWEEP_NAME, "item_scheme": ITEM_SCHEME, "trials": settings.trials,
            "matrix_trials": settings.matrix_trials, "seed": settings.seed, "chunk": settings.chunk,
            "sources": list(SOURCES), "regimes": list(REGIMES), "env_config": repr(settings.env_config),
            "x64": bool(jax.config.jax_enable_x64), "platform": jax.default_backend()}


def open_families_sweep(settings: FamiliesSettings, out_dir, *, fresh: bool = False,
                        allow_code_change: bool = False) -> Sweep:
    return open_sweep(out_dir, SWEEP_NAME, families_manifest(settings), items=settings.items,
                      chunk_size=settings.chunk, fresh=fresh, code=code_digest(CODE_MODULES),
                      allow_code_change=allow_code_change)


# -------------------------------------------------------------------------------------------- the tables


def _failures(failure: np.ndarray) -> str:
    counts = {Failure(int(code)).name.lower(): int(np.sum(failure == code)) for code in np.unique(failure)
              if code != Failure.NONE}
    return ", ".join(f"{name} {number}" for name, number in sorted(counts.items())) or "-"


def families_table(settings: FamiliesSettings, outcomes: dict, provenance_fields: dict) -> Table:
    count = settings.family_instances
    success = np.asarray(outcomes["success"][:2 * count], bool).reshape(count, 2)
    safe = np.asarray(outcomes["safety_success"][:2 * count], bool).reshape(count, 2)
    failure = np.asarray(outcomes["failure"][:2 * count]).reshape(count, 2)
    family = np.arange(count) % 3
    difficulty = (np.arange(count) // 3) % 3
    rows = []
    for f, name in enumerate(language.FAMILIES):
        for d in list(range(3)) + [None]:
            rows_of = (family == f) & ((difficulty == d) if d is not None else True)
            n = int(rows_of.sum())
            oracle, nonsemantic = success[rows_of, 0], success[rows_of, 1]
            b, c = paired_counts(oracle, nonsemantic)
            rows.append([name, DIFFICULTY_NAMES[d] if d is not None else "all", str(n),
                         rate_with_interval(int(oracle.sum()), n), rate_with_interval(int(safe[rows_of, 0].sum()), n),
                         rate_with_interval(int(nonsemantic.sum()), n),
                         rate_with_interval(int(safe[rows_of, 1].sum()), n), f"{b}/{c}, {format_p(mcnemar_exact(b, c))}",
                         _failures(failure[rows_of, 0]), _failures(failure[rows_of, 1])])
    notes = [
        f"The same instances and rollout keys for both sources; {settings.trials} instances per family and "
        f"difficulty, seed {settings.seed}.",
        "Oracle script: privileged (reads the instructed port, the part's material and the fixture's motion). "
        "Nonsemantic shield: one task-agnostic schedule, binds the believed port nearest the tool, sees no "
        "language and no camera. Both through the full shield.",
        "Task: inserted to the engaged depth below the chamfer, lateral error <= 0.5 mm, no safety stop, no part "
        "overload. Rates with Wilson 95% intervals; b/c: trials only the oracle / only the nonsemantic source "
        "inserted, p from the exact McNemar test.",
    ]
    return Table(name="families", title="Semantic task families: oracle script vs nonsemantic shield",
                 columns=["Family", "Difficulty", "N", "Oracle Task", "Oracle Safe", "Nonsemantic Task",
                          "Nonsemantic Safe", "b/c, exact McNemar", "Oracle failures", "Nonsemantic failures"],
                 rows=rows, notes=notes, provenance=provenance_fields)


def matrix_table(settings: FamiliesSettings, outcomes: dict, provenance_fields: dict) -> Table:
    start = 2 * settings.family_instances
    count = settings.matrix_instances
    shape = (count, len(REGIMES))
    success = np.asarray(outcomes["success"][start:], bool).reshape(shape)
    failure = np.asarray(outcomes["failure"][start:]).reshape(shape)
    held = np.asarray(outcomes["peak_held_force"][start:]).reshape(shape)
    material = np.arange(count) % 3
    rows = []
    for m, name in enumerate(language.MATERIALS):
        of = material == m
        n = int(of.sum())
        cells = [f"{rate_with_interval(int(success[of, r].sum()), n)}; {_failures(failure[of, r])}; held F max "
                 f"{held[of, r].max():.1f} N" for r in range(len(REGIMES))]
        rows.append([name, f"{MATERIALS[m].force_limit_n:g}", str(n), *cells])
    notes = [f"The oracle script on the material family, its INSERT regime forced to each column's, the same "
             f"{settings.matrix_trials} instances per material and difficulty for every regime, seed "
             f"{settings.seed}. The diagonal is the regime each material needs (paco_jax.constants."
             "MATERIAL_REGIME). Held F: the largest contact force held for 12 ms (what overloads a part)."]
    return Table(name="material_matrix", title="Material-by-schedule matrix (material family, oracle script)",
                 columns=["Material", "Admissible force (N)", "N", *[f"{r} regime" for r in REGIMES]],
                 rows=rows, notes=notes, provenance=provenance_fields)


def run(settings: FamiliesSettings, out_dir: Path, *, sweep: Sweep | None = None, fresh: bool = False,
        progress: bool = True) -> tuple:
    """Run (or resume) the families sweep; print and write both tables."""
    out_dir = Path(out_dir)
    own = sweep is None
    sweep = open_families_sweep(settings, out_dir, fresh=fresh) if own else sweep
    started = time.perf_counter()
    try:
        print(f"Semantic families: {settings.family_instances} instances x {len(SOURCES)} sources + "
              f"{settings.matrix_instances} material instances x {len(REGIMES)} regimes, seed {settings.seed}, "
              f"{sweep.num_chunks} chunks of {settings.chunk} ({sweep.folder})")

        def compute(items):
            outcome = rollout_items(settings, items)
            return {name: np.asarray(value) for name, value in jax.device_get(outcome)._asdict().items()}

        result = sweep.run(compute, progress=progress, description="families")
        fields = provenance(settings.seed, command=False, wall_clock=False, trials=settings.trials,
                            matrix_trials=settings.matrix_trials, chunk=settings.chunk,
                            **({"resumed_across_code_changes": "; ".join(sweep.code_changes)}
                               if sweep.code_changes else {}))
        tables = (families_table(settings, result.outcomes, fields), matrix_table(settings, result.outcomes, fields))
        for table in tables:
            write_table(table, out_dir)
        timing = {"total_s": round(time.perf_counter() - started, 2), "computed_chunks": result.computed_chunks,
                  "loaded_chunks": result.loaded_chunks}
        (sweep.folder / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    finally:
        if own:
            sweep.close()
    for table in tables:
        print()
        print(table.markdown())
    return tables
