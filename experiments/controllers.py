"""Table 1 (bottom): the classical controllers, the nonsemantic shield and the oracle script on the same trials.

Owns `ControllerSettings`, the matched-trial scheme (`trial_tasks`, `trial_keys`, `item_of`), the sweep
(`controller_manifest`, `open_controller_sweep`, `run_sweep`), the table (`controller_table`) and `run`.

Matched trials: instance i (0..trials-1) has the same `TaskParams` and the same rollout key for every
controller. The instances are the semantic task families' (`envs.families`): instance i is family
`FAMILIES[i % 3]` (binding, material, recovery) at difficulty `DIFFICULTY_ORDER[(i // 3) % 3]`, drawn from
`envs.families.instance_rng(seed, i, TASK_PURPOSE)` alone; its rollout key is `fold_in(rollout key, i)`
from `jax.random.key(seed)`; so an instance does not depend on how the sweep is chunked. A controller
without language or vision binds the workcell program's port where the cell has one port (material,
one-port recovery) and the believed port nearest the tool elsewhere. Every controller runs in one compiled
batch rollout: the switch source `proposals.switch_source(controllers)` with a per-trial state that picks
the controller. The sweep's items are instance-major (item t is instance t // C under controller t % C), so
a chunk holds whole matched sets.

Columns: Task, Safe and Viol. (trials with a passivity violation, the paper's column) are rates with Wilson
95% intervals; Contract counts trials breaking any part of the Theorem 1 check; time to insert is the mean
over successes; peak lateral force the mean over all trials; "vs Oracle" is the exact McNemar test of Task
success against the oracle script (`REFERENCE`) on the same instances. The paper's Table 1 bottom is printed beside ours, labelled as
the paper's. The table files hold no wall-clock time (timing goes to the console and `timing.json`), so a
resumed sweep writes the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.rollout import make_batch_rollout
from envs import language
from envs.families import family_config, instance_rng, sample_instance, stack_instances, with_embeddings
from experiments.sweep import Sweep, code_digest, open_sweep
from experiments.tables import device_description, provenance
from paco_jax.reporting import (Table, format_p, git_revision, mcnemar_exact, paired_counts, rate_with_interval,
                                write_table)
from proposals import DISPLAY_NAMES, TABLE1_CONTROLLERS, source_names, switch_source
from proposals.vla.generate import checkpoint_camera, checkpoint_embedder

SWEEP_NAME = "table1_bottom"
TABLE_NAME = "table1_bottom"
DIFFICULTY_ORDER = ("easy", "medium", "hard")
TRIAL_SCHEME = 3  # bump when the instance/key derivation changes: old sweeps then refuse to resume
MAX_TRIALS = 10**6
MAX_CHUNK = 10**6
REFERENCE = "oracle"  # the paired comparison is against this controller
TASK_PURPOSE = 2  # instance_rng purpose of Table 1 (bottom) instances (the families table uses 0 and 1)

# The paper's Table 1 bottom (tab:runtime, "Controller comparison, N=192 each"): Task, Safe, Viol. These are
# the paper's reported numbers, shown for comparison only. The paper's "PaCo proposals" row is its learned
# model's ("paco-vla" here); the oracle script and the nonsemantic controller have no row there.
PAPER_TABLE1_BOTTOM = {
    "fixed-admittance": ("0.000", "0.979", "0.000"),
    "rule-admittance": ("0.255", "1.000", "0.000"),
    "passivity-observer": ("0.250", "0.990", "0.000"),
    "energy-tank": ("0.260", "0.995", "0.000"),
    "force-scheduling": ("0.000", "0.958", "0.000"),
    "paco-vla": ("0.318", "0.953", "0.000"),
}
PAPER_ROW_NAMES = {"paco-vla": "PaCo proposals (the paper's learned model)"}


def _table1_controllers() -> tuple:
    return tuple(TABLE1_CONTROLLERS)


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    trials: int = 192  # matched instances; every controller runs each of them
    seed: int = 2026
    controllers: tuple = None  # default: proposals.TABLE1_CONTROLLERS, in the table's order
    chunk: int = 84  # rollouts (instance x controller) per compiled batch and per saved chunk
    env_config: object = None  # envs.insertion.EnvConfig (default: envs.families.family_config()); in the manifest

    def __post_init__(self):
        if not (isinstance(self.trials, int) and 1 <= self.trials <= MAX_TRIALS):
            raise ValueError(f"controller setting trials must be an integer in [1, {MAX_TRIALS}], got {self.trials!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed <= 2**32 - 1):
            raise ValueError(f"controller setting seed must be an integer in [0, 2^32 - 1], got {self.seed!r}")
        if not (isinstance(self.chunk, int) and 1 <= self.chunk <= MAX_CHUNK):
            raise ValueError(f"controller setting chunk must be an integer in [1, {MAX_CHUNK}], got {self.chunk!r}")
        controllers = _table1_controllers() if self.controllers is None else self.controllers
        if isinstance(controllers, str) or not all(isinstance(name, str) for name in controllers):
            raise ValueError(f"controller setting controllers must be a sequence of source names, got {controllers!r}")
        controllers = tuple(controllers)
        known = source_names()
        unknown = [name for name in controllers if name not in known]
        if not controllers or unknown:
            raise ValueError(f"controller setting controllers must be a non-empty subset of {sorted(known)}, "
                             f"got unknown {unknown}" if unknown else "controller setting controllers is empty")
        if len(set(controllers)) != len(controllers):
            raise ValueError(f"controller setting controllers must not repeat a name, got {list(controllers)}")
        object.__setattr__(self, "controllers", controllers)
        if self.env_config is None:
            # the learned proposal model sees the cameras it was trained with
            object.__setattr__(self, "env_config", family_config(camera=checkpoint_camera()))
        elif not isinstance(self.env_config, EnvConfig):
            raise ValueError(f"controller setting env_config must be an EnvConfig, got {type(self.env_config).__name__}")

    @property
    def items(self) -> int:
        return self.trials * len(self.controllers)


# ------------------------------------------------------------------------------------------ matched trials


def family_of(instance: int) -> str:
    return language.FAMILIES[instance % len(language.FAMILIES)]


def difficulty_of(instance: int) -> str:
    return DIFFICULTY_ORDER[(instance // len(language.FAMILIES)) % len(DIFFICULTY_ORDER)]


def trial_tasks(seed: int, trials: int, scene):
    """`TaskParams` of every instance (leading axis `trials`), as numpy arrays."""
    tasks = [sample_instance(instance_rng(seed, i, TASK_PURPOSE), family_of(i), difficulty_of(i), scene=scene)
             for i in range(trials)]
    # the instruction's frozen sentence embedding, as the learned proposal model was trained with it
    return with_embeddings(stack_instances(tasks), [task.text for task in tasks], checkpoint_embedder())


def trial_keys(seed: int, instances):
    """The rollout key of each instance in `instances` (a typed key array)."""
    rollout_root = jax.random.fold_in(jax.random.key(seed), 1)
    return jax.vmap(lambda i: jax.random.fold_in(rollout_root, i))(jnp.asarray(instances, jnp.uint32))


def item_of(instance: int, controller: int, num_controllers: int) -> int:
    """The sweep item of (instance, controller): instance-major."""
    return instance * num_controllers + controller


# -------------------------------------------------------------------------------------------------- sweep


def controller_manifest(settings: ControllerSettings) -> dict:
    """Every setting that decides the sweep's outcomes (the sweep refuses to resume if one differs)."""
    return {"table": TABLE_NAME, "trial_scheme": TRIAL_SCHEME, "controllers": list(settings.controllers),
            "trials": settings.trials, "seed": settings.seed, "chunk": settings.chunk,
            "families": list(language.FAMILIES), "difficulties": list(DIFFICULTY_ORDER),
            "env_config": repr(settings.env_config),
            "x64": bool(jax.config.jax_enable_x64), "platform": jax.default_backend()}


def settings_from_manifest(manifest: dict) -> ControllerSettings:
    """The settings a stored manifest was made with (`paco view` rebuilds trials from them)."""
    try:
        settings = ControllerSettings(trials=manifest["trials"], seed=manifest["seed"],
                                      controllers=tuple(manifest["controllers"]), chunk=manifest["chunk"])
    except KeyError as missing:
        raise ValueError(f"the manifest has no field {missing}: it is not a controllers sweep") from None
    # The environment is the default one; `view_trial.check_same_code` refuses a sweep whose recorded
    # env_config this checkout's default does not reproduce.
    return settings


CODE_MODULES = ("experiments.controllers", "experiments.sweep")  # besides paco_jax, envs, proposals


def open_controller_sweep(settings: ControllerSettings, out_dir, *, fresh: bool = False,
                          allow_code_change: bool = False) -> Sweep:
    """Open `<out_dir>/table1_bottom/` for these settings; a mismatching stored sweep (settings or code) fails
    here, before work."""
    return open_sweep(out_dir, SWEEP_NAME, controller_manifest(settings), items=settings.items,
                      chunk_size=settings.chunk, fresh=fresh, code=code_digest(CODE_MODULES),
                      allow_code_change=allow_code_change)


@functools.lru_cache(maxsize=2)
def compiled_batch(controllers: tuple, env_config, record: bool = False):
    """(env, switch source, batch rollout) for these controllers; cached so one process compiles once.

    `record=True` also returns every sample's record; `paco view` replays a trial's whole chunk with it,
    since a trial's contact transients depend on float rounding, which only the same program and batch
    reproduce bit for bit.
    """
    env = InsertionEnv(env_config)
    switch = switch_source(list(controllers), env.config.shield)
    return env, switch, make_batch_rollout(env, switch, record=record)


def rollout_items(settings: ControllerSettings, items: np.ndarray, tasks, *, record: bool = False):
    """(outcomes, records or None) of the sweep items `items`, in one call of the compiled batch."""
    _, _, rollout = compiled_batch(settings.controllers, settings.env_config, record)
    count = len(settings.controllers)
    instances, controller_index = items // count, (items % count).astype(np.int32)
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf[instances]), tasks)
    keys = trial_keys(settings.seed, instances)
    return rollout(params, keys, jnp.asarray(controller_index))


def chunk_function(settings: ControllerSettings, chunk_seconds: list):
    """`padded item indices -> outcome arrays`, for `Sweep.run`; appends each call's wall time."""
    tasks = trial_tasks(settings.seed, settings.trials, settings.env_config.scene)

    def compute(items: np.ndarray) -> dict:
        started = time.perf_counter()
        outcome, _ = rollout_items(settings, items, tasks)
        arrays = {name: np.asarray(value) for name, value in jax.device_get(outcome)._asdict().items()}
        chunk_seconds.append(time.perf_counter() - started)
        return arrays

    return compute


def by_controller(outcomes: dict, settings: ControllerSettings) -> dict[str, dict]:
    """Controller name -> field -> array over instances 0..trials-1."""
    count = len(settings.controllers)
    return {name: {field: values.reshape((settings.trials, count) + values.shape[1:])[:, index]
                   for field, values in outcomes.items()}
            for index, name in enumerate(settings.controllers)}


# -------------------------------------------------------------------------------------------------- table


COLUMNS = ["Controller", "N", "Task", "Task: binding / material / recovery", "Safe", "Viol.", "Contract",
           "Time to insert (s)", "Peak lateral F (N)", "Task vs Oracle: b/c, exact McNemar",
           "Paper Task / Safe / Viol.", "Failures"]


def _failures(failure: np.ndarray) -> str:
    counts = {Failure(int(code)).name.lower(): int(np.sum(failure == code)) for code in np.unique(failure)
              if code != Failure.NONE}
    return ", ".join(f"{name} {number}" for name, number in sorted(counts.items())) or "-"


def controller_row(name: str, outcome: dict, reference: dict | None) -> list[str]:
    n = len(outcome["success"])
    success = np.asarray(outcome["success"], bool)
    inserted = success & np.isfinite(outcome["time_to_insert_s"])
    if reference is None or name == REFERENCE:
        paired = "-"
    else:
        b, c = paired_counts(success, np.asarray(reference["success"], bool))
        paired = f"{b}/{c}, {format_p(mcnemar_exact(b, c))}"
    paper = PAPER_TABLE1_BOTTOM.get(name)
    family = np.arange(n) % len(language.FAMILIES)
    by_family = " / ".join(f"{success[family == f].mean():.2f}" if (family == f).any() else "-"
                           for f in range(len(language.FAMILIES)))
    return [DISPLAY_NAMES[name], str(n), rate_with_interval(int(success.sum()), n), by_family,
            rate_with_interval(int(np.sum(outcome["safety_success"])), n),
            rate_with_interval(int(np.sum(outcome["passivity_violations"] > 0)), n),
            rate_with_interval(int(np.sum(outcome["contract_violations"] > 0)), n),
            f"{np.mean(outcome['time_to_insert_s'][inserted]):.2f}" if inserted.any() else "-",
            f"{np.mean(outcome['peak_lateral_force']):.2f}",
            paired, " / ".join(paper) if paper else "-", _failures(outcome["failure"]) + _unsafe(outcome)]


def _unsafe(outcome: dict) -> str:
    """Why trials were unsafe beyond a stop: hard force/torque events and part overloads (the part's limit)."""
    hard = int(np.sum(np.asarray(outcome["hard_events"]) > 0))
    overload = int(np.sum(outcome["part_overload"]))
    parts = [f"hard event {hard}"] * (hard > 0) + [f"part overload {overload}"] * (overload > 0)
    return f"; unsafe: {', '.join(parts)}" if parts else ""


def git_note(notes) -> str:
    """The code revision(s) the chunks were computed at: one, or each with its chunk range."""
    revisions = []
    for chunk, note in enumerate(notes):
        if revisions and revisions[-1][0] == note:
            revisions[-1][2] = chunk
        else:
            revisions.append([note, chunk, chunk])
    if len(revisions) == 1:
        return revisions[0][0]
    return ", ".join(f"{note} (chunks {first}-{last})" for note, first, last in revisions)


def env_config_label(env_config) -> str:
    """'EnvConfig sha256 0123456789ab': the sweep's environment (its full repr is in manifest.json)."""
    return f"EnvConfig sha256 {hashlib.sha256(repr(env_config).encode()).hexdigest()[:12]}"


def controller_table(settings: ControllerSettings, outcomes: dict, notes, code_changes=()) -> Table:
    """The table from the concatenated sweep outcomes (deterministic: same outcomes, same bytes)."""
    per = by_controller(outcomes, settings)
    reference = per.get(REFERENCE)
    rows = [controller_row(name, per[name], reference) for name in settings.controllers]
    per_family = ", ".join(f"{len(range(f, settings.trials, 3))} {name}" for f, name in enumerate(language.FAMILIES))
    notes_text = [
        (f"Matched trials: the same {settings.trials} instances ({per_family}; each family's instances cycle "
         f"easy, medium, hard) and rollout keys for every controller, seed {settings.seed}. The instances are "
         "the semantic families' (envs.families): binding (2-6 ports, the instruction names one), material "
         "(rubber, plastic or metal, each needing its own compliance) and recovery (the fixture moves 2-5 mm "
         "during the approach). A controller without language or vision binds the workcell's one port, or "
         "the believed port nearest the tool."),
        ("Task: inserted to the engaged depth below the chamfer, lateral error <= 0.5 mm, no safety stop, no "
         "part overload. Safe: no safety stop, no hard threshold event, no contact force held above the part's "
         "own limit (rubber 3.5 N, plastic 6.5 N, metal 40 N), no passivity violation. Viol.: trials with a "
         "sample breaking the Eq. 3 margin or the parameter box. Contract: trials breaking any part of the "
         "Theorem 1 check (boxes, margin, tank bounds, Eq. 7 storage, Eq. 6 residual). Rates with Wilson 95% "
         "intervals."),
        "Time to insert: mean over successes. Peak lateral F: mean over trials of the peak |(Fx, Fy)|.",
        ("Task vs Oracle: b = trials this controller inserted and the oracle script did not, c = the reverse, on "
         "the same instances; p from the two-sided exact McNemar (binomial) test." if reference is not None else
         "Task vs Oracle: the oracle script is not among the controllers of this run."),
        ("Oracle script (privileged): scripted stage-wise compliance from the task's truth (the instructed port, "
         "the part's admissible force); an upper bound, not a vision-language model. The paper's 'PaCo "
         "proposals' row is its learned model's, which this table does not run."),
        ("Paper Task / Safe / Viol.: the paper's Table 1 bottom (N=192 each), its reported values, not computed "
         "here; '-' where the paper has no row."),
    ]
    return Table(name=TABLE_NAME, title="Table 1 (bottom): controller comparison on matched connector trials",
                 columns=COLUMNS, rows=rows, notes=notes_text,
                 provenance=provenance(settings.seed, git=git_note(notes), command=False, wall_clock=False,
                                       trials_per_controller=settings.trials, chunk=settings.chunk,
                                       controllers=",".join(settings.controllers), env_config=env_config_label(settings.env_config),
                                       **({"resumed_across_code_changes": "; ".join(code_changes)} if code_changes else {})))


def paper_table() -> Table:
    """The paper's Table 1 bottom as it reports it (for the console, beside ours)."""
    rows = [[PAPER_ROW_NAMES.get(name) or DISPLAY_NAMES.get(name, name), "192", *values]
            for name, values in PAPER_TABLE1_BOTTOM.items()]
    return Table(name="table1_bottom_paper", title="Paper's Table 1 (bottom), as reported (reference values)",
                 columns=["Controller", "N", "Task", "Safe", "Viol."], rows=rows)


# ---------------------------------------------------------------------------------------------------- run


class CompileClock:
    """Sums JAX's own compile-phase durations (tracing, lowering, XLA compile) while it is entered."""

    PREFIX = "/jax/core/compile/"

    def __init__(self):
        self.seconds = 0.0

    def _listen(self, event: str, duration: float, **_):
        if event.startswith(self.PREFIX):
            self.seconds += duration

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


def run_sweep(settings: ControllerSettings, sweep: Sweep, *, progress: bool = True):
    """(sweep result, per-chunk seconds of the chunks this run computed, seconds spent compiling)."""
    chunk_seconds: list[float] = []
    with CompileClock() as clock:
        result = sweep.run(chunk_function(settings, chunk_seconds), note=git_revision(), progress=progress,
                           description="Table 1 bottom")
    return result, chunk_seconds, clock.seconds


def timing_summary(settings: ControllerSettings, result, chunk_seconds, compile_s: float, total_s: float) -> dict:
    summary = {"total_s": round(total_s, 3), "compile_s": round(compile_s, 3),
               "compile_share": round(compile_s / total_s, 3) if total_s > 0 else None,
               "compute_s": round(result.compute_s, 3), "chunks": result.loaded_chunks + result.computed_chunks,
               "loaded_chunks": result.loaded_chunks, "computed_chunks": result.computed_chunks,
               "chunk_s": [round(s, 3) for s in chunk_seconds], "rollouts_per_chunk": settings.chunk,
               "trials_per_controller": settings.trials, "controllers": len(settings.controllers),
               "device": device_description()}
    run_s = result.compute_s - compile_s
    if result.computed_chunks and run_s > 0:
        summary["rollouts_per_s_after_compile"] = round(result.computed_chunks * settings.chunk / run_s, 2)
    return summary


def run(settings: ControllerSettings, out_dir: Path, *, sweep: Sweep | None = None, fresh: bool = False,
        progress: bool = True) -> Table:
    """Run (or resume) the sweep, print and write the table; `timing.json` goes into the sweep folder."""
    out_dir = Path(out_dir)
    own = sweep is None
    sweep = open_controller_sweep(settings, out_dir, fresh=fresh) if own else sweep
    try:
        print(f"Table 1 (bottom): {len(settings.controllers)} controllers x {settings.trials} matched trials, "
              f"seed {settings.seed}, {sweep.num_chunks} chunk{'s' * (sweep.num_chunks != 1)} of {settings.chunk} rollouts "
              f"({sweep.folder})")
        started = time.perf_counter()
        result, chunk_seconds, compile_s = run_sweep(settings, sweep, progress=progress)
        total_s = time.perf_counter() - started
        table = controller_table(settings, result.outcomes, result.notes, sweep.code_changes)
        paths = write_table(table, out_dir)
        timing = timing_summary(settings, result, chunk_seconds, compile_s, total_s)
        (sweep.folder / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    finally:
        if own:
            sweep.close()
    print()
    print(table.markdown())
    print(paper_table().markdown())
    print(f"time: {total_s:.1f} s, {compile_s:.1f} s of it compiling; chunks computed {result.computed_chunks}, "
          f"loaded {result.loaded_chunks}; timing in {sweep.folder / 'timing.json'}")
    print("wrote " + ", ".join(str(p) for p in paths))
    return table
