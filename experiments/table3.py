"""Table 3: direct learned-action policies against PaCo on the same instances.

Owns `Table3Settings`, the item scheme, the resumable sweep (`open_table3_sweep`), the table and `run`.

Two groups, as the paper's Table 3 (tab:learned), each with one reference row the paper does not have:

* the OpenVLA action-token interface: OpenVLA, OpenVLA + Proj., PaCo-VLA (paper: N=1200), oracle;
* the direct learned-action matrix: Diffusion Policy, ACT and Octo, each without and with the projection,
  PaCo-VLA (paper: N=144), oracle.

Each direct policy is the committed checkpoint `proposals/direct/checkpoints/<policy>.safetensors`, run
closed loop by `proposals.direct.engine.ClosedLoop`: it sees the cameras, the instruction, the wrench and
the pose (never the truth) and sends an end-effector delta pose per 10 Hz period on the POSE route (no
target labels, no servo corrections, no force post-processing; the governor a monitor with the shield's
thresholds). "+ Proj." sends each sample's increment through `engine.project_pose_delta` (speed box,
the governor's velocity scale, the soft-threshold force half-space; see there). "PaCo" is `PACO_SOURCE`,
the learned proposal model (`proposals.vla`, "paco-vla") through the full shield, run as Table 1 (bottom)
and Table 2's live row run it: the cameras of its checkpoint (`checkpoint_camera`), its instruction
embedding (`checkpoint_embedder`), not privileged (the runner strips `Observation.truth`). "oracle" is
`REFERENCE_SOURCE`, the oracle script through the same shield (privileged: it reads the target, material and
fixture shift), an upper bound labelled as such, not PaCo-VLA. Both run in one compiled batch
(`proposals.switch_source`), on the group's instances and keys. Neither the learned source nor the direct
policies ever receive the truth (`envs.interface.for_source`).

Items: group g's instance i is `engine.draw_instance(seed, i, "test", GROUP_PURPOSE[g])` (family i mod 3,
difficulty (i div 3) mod 3, held-out paraphrases and colour/shape combinations), its key
`fold_in(key(seed), GROUP_PURPOSE[g] * 10^7 + i)`, the same for every condition of the group (McNemar pairs).
Items are condition-major (group A's conditions, then group B's); a chunk that `chunk` divides into one
condition runs as one compiled batch. Task and Safe as every table: Wilson 95% intervals; exact McNemar of
each row against the group's PaCo row on the same instances.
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
from envs.families import FAMILY_TIME_S, family_config
from envs.insertion import Failure, InsertionEnv
from envs.rollout import make_batch_rollout
from experiments.sweep import code_digest, open_sweep
from experiments.tables import device_description, provenance
from paco_jax.config import ShieldConfig
from paco_jax.reporting import Table, format_p, git_revision, mcnemar_exact, paired_counts, rate_with_interval, write_table
from proposals import make_source, switch_source
from proposals.direct.data import shard_digest
from proposals.direct.engine import ClosedLoop, direct_env_config, draw_instance, instance_batch, run_policy
from proposals.direct.runner import make_runner
from proposals.sentence_embeddings import SentenceEmbeddings
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT
from proposals.vla.generate import checkpoint_camera, checkpoint_embedder

SWEEP_NAME = "table3"
TABLE_NAME = "table3"
ITEM_SCHEME = 2  # 2: the PaCo rows are the learned model, the oracle a reference row of its own
SPLIT = "test"
PACO_SOURCE = "paco-vla"  # the PaCo rows: the learned proposal model (experiments.table2.LIVE_SOURCE)
REFERENCE_SOURCE = "oracle"  # the reference rows: the oracle script (privileged), not a paper row
SHIELDED = {"paco": PACO_SOURCE, "oracle": REFERENCE_SOURCE}  # condition -> source through the full shield
SHIELDED_LABEL = {"paco": "PaCo-VLA (learned proposal model through the shield)",
                  "oracle": "Oracle script through the shield (privileged reference)"}
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "proposals" / "direct" / "checkpoints"
GROUPS = {
    "openvla": ("openvla", "openvla+proj", "paco", "oracle"),
    "matrix": ("dp", "dp+proj", "act", "act+proj", "octo", "octo+proj", "paco", "oracle"),
}
GROUP_TITLES = {"openvla": "OpenVLA action-token interface", "matrix": "Direct learned-action matrix"}
GROUP_PURPOSE = {"openvla": 20, "matrix": 21}
PAPER_TRIALS = {"openvla": 1200, "matrix": 144}
DISPLAY = {"openvla": "OpenVLA", "dp": "DP", "act": "ACT", "octo": "Octo"}
# The paper's Table 3 (Task, Safe): reported values, shown beside ours, never computed here (the oracle
# reference rows have none).
PAPER_TABLE3 = {
    ("openvla", "openvla"): ("0.0000", "0.7308"), ("openvla", "openvla+proj"): ("0.0000", "0.8267"),
    ("openvla", "paco"): ("0.2408", "1.0000"),
    ("matrix", "dp"): ("0.0139", "0.993"), ("matrix", "dp+proj"): ("0.0139", "1.000"),
    ("matrix", "act"): ("0.0000", "1.000"), ("matrix", "act+proj"): ("0.0000", "1.000"),
    ("matrix", "octo"): ("0.0000", "1.000"), ("matrix", "octo+proj"): ("0.0000", "1.000"),
    ("matrix", "paco"): ("0.7361", "1.000"),
}
MAX_TRIALS = 10**5


@dataclasses.dataclass(frozen=True)
class Table3Settings:
    openvla_trials: int = 24
    matrix_trials: int = 24
    seed: int = 2026
    chunk: int = 24  # rollouts per compiled batch and saved chunk; must divide both trial counts
    checkpoints: str = str(CHECKPOINT_DIR)
    max_time_s: float | None = None  # tests, quick looks: every trial's time limit (default the families', 4 s)

    def __post_init__(self):
        for name in ("openvla_trials", "matrix_trials", "chunk"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_TRIALS):
                raise ValueError(f"table3 setting {name} must be an integer in [1, {MAX_TRIALS}], got {value!r}")
        for name in ("openvla_trials", "matrix_trials"):
            if getattr(self, name) % self.chunk:
                raise ValueError(f"table3 setting chunk ({self.chunk}) must divide {name} ({getattr(self, name)}): "
                                 "a chunk then holds one condition")
        if not (isinstance(self.seed, int) and 0 <= self.seed <= 2**32 - 1):
            raise ValueError(f"table3 setting seed must be an integer in [0, 2^32 - 1], got {self.seed!r}")
        if self.max_time_s is not None and not (isinstance(self.max_time_s, (int, float))
                                                and 0.1 <= self.max_time_s <= FAMILY_TIME_S):
            raise ValueError(f"table3 setting max_time_s must be None or in [0.1, {FAMILY_TIME_S}] s, "
                             f"got {self.max_time_s!r}")
        missing = [p for p in self.checkpoint_paths().values() if not Path(p).is_file()]
        if missing:
            raise ValueError(f"table3 setting checkpoints: no checkpoint {missing[0]} (train one with "
                             "`paco train <policy>` or pass the folder that holds <policy>.safetensors)")
        if not Path(DEFAULT_CHECKPOINT).is_file():
            raise ValueError(f"table3: the PaCo rows need the learned proposal model's checkpoint {DEFAULT_CHECKPOINT} "
                             "(train one with `paco train proposal`)")

    def trials(self, group: str) -> int:
        return self.openvla_trials if group == "openvla" else self.matrix_trials

    def checkpoint_paths(self) -> dict:
        return {name: str(Path(self.checkpoints) / f"{name}.safetensors") for name in DISPLAY}

    @property
    def conditions(self) -> list:
        """(group, condition) in item order."""
        return [(group, condition) for group, conditions in GROUPS.items() for condition in conditions]

    @property
    def items(self) -> int:
        return sum(self.trials(group) * len(conditions) for group, conditions in GROUPS.items())

    def item_plan(self, item: int) -> tuple:
        """(group, condition, instance) of a sweep item."""
        for group, condition in self.conditions:
            n = self.trials(group)
            if item < n:
                return group, condition, item
            item -= n
        raise IndexError(item)


def manifest(settings: Table3Settings) -> dict:
    return {"table": TABLE_NAME, "item_scheme": ITEM_SCHEME, "openvla_trials": settings.openvla_trials,
            "matrix_trials": settings.matrix_trials, "seed": settings.seed, "chunk": settings.chunk,
            "paco_source": PACO_SOURCE, "reference_source": REFERENCE_SOURCE, "split": SPLIT,
            "checkpoints": {name: shard_digest([path]) for name, path in settings.checkpoint_paths().items()},
            "paco_checkpoint": shard_digest([str(DEFAULT_CHECKPOINT)]), "max_time_s": settings.max_time_s,
            "x64": bool(jax.config.jax_enable_x64), "platform": jax.default_backend()}


CODE_MODULES = ("experiments.table3", "experiments.sweep", "proposals.direct.engine", "proposals.direct.runner")


def open_table3_sweep(settings: Table3Settings, out_dir, *, fresh: bool = False, allow_code_change: bool = False):
    return open_sweep(out_dir, SWEEP_NAME, manifest(settings), items=settings.items, chunk_size=settings.chunk,
                      fresh=fresh, code=code_digest(CODE_MODULES), allow_code_change=allow_code_change)


# ------------------------------------------------------------------------------------------ computing


def _time_limited(config, max_time_s):
    return config if max_time_s is None else dataclasses.replace(config, max_time_s=float(max_time_s))


@functools.lru_cache(maxsize=2)
def _engine(max_time_s=None):
    env = InsertionEnv(_time_limited(direct_env_config(), max_time_s))
    return env, ClosedLoop(env)


@functools.lru_cache(maxsize=1)
def _direct_embed():
    """The direct policies' instruction encoder (frozen MiniLM, as their demonstrations recorded it)."""
    return SentenceEmbeddings().embed


def shielded_members(shield: ShieldConfig) -> tuple:
    """The built sources of the shielded rows, in `SHIELDED` order (the switch's index of a condition)."""
    return tuple(make_source(source, shield) for source in SHIELDED.values())


@functools.lru_cache(maxsize=2)
def _shielded_rollout(max_time_s=None):
    """(env, batch rollout) of the PaCo-VLA and oracle rows: one compiled batch over both (a switch), in the
    families' environment with the learned model's checkpoint cameras, as Table 1 (bottom) runs it."""
    env = InsertionEnv(_time_limited(family_config(camera=checkpoint_camera()), max_time_s))
    return env, make_batch_rollout(env, switch_source(shielded_members(env.config.shield), env.config.shield))


@functools.lru_cache(maxsize=1)
def _checkpoint_embed():
    return checkpoint_embedder()


def instance_inputs(settings: Table3Settings, group: str, instances, embed=None):
    """(TaskParams batch, rollout keys) of `instances` of `group`; `embed` (texts -> (N, 384)) fills the
    instruction embeddings (default the direct policies' MiniLM encoder)."""
    embed = _direct_embed() if embed is None else embed
    drawn = [draw_instance(settings.seed, int(i), SPLIT, GROUP_PURPOSE[group]) for i in instances]
    params = instance_batch(drawn, embed)
    root = jax.random.key(settings.seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(
        jnp.asarray([GROUP_PURPOSE[group] * 10**7 + int(i) for i in instances], jnp.uint32))
    return params, keys


def run_condition(settings: Table3Settings, group: str, condition: str, instances, timing: dict | None = None):
    """Outcome arrays of one condition on `instances` of `group` (one compiled batch)."""
    if condition in SHIELDED:
        # the learned model's own instruction embedding, as it was trained (the oracle reads none)
        params, keys = instance_inputs(settings, group, instances, _checkpoint_embed())
        index = jnp.full(len(instances), list(SHIELDED).index(condition), jnp.int32)
        outcomes, _ = _shielded_rollout(settings.max_time_s)[1](params, keys, index)
    else:
        params, keys = instance_inputs(settings, group, instances)
        policy = condition.split("+")[0]
        runner = make_runner(settings.checkpoint_paths()[policy], batch_size=len(instances), device="cpu",
                             seed=settings.seed * 1000 + int(instances[0]))
        outcomes = run_policy(_engine(settings.max_time_s)[1], runner, params, keys, project=condition.endswith("+proj"), timing=timing)
    return {name: np.asarray(value) for name, value in jax.device_get(outcomes)._asdict().items()}


def chunk_function(settings: Table3Settings, timing: dict):
    def compute(items: np.ndarray) -> dict:
        plans = [settings.item_plan(int(item)) for item in items]
        group, condition, _ = plans[0]
        if any(p[:2] != (group, condition) for p in plans):
            raise ValueError("a table3 chunk must hold one condition (chunk divides the trial counts)")
        started = time.perf_counter()
        arrays = run_condition(settings, group, condition, [p[2] for p in plans], timing)
        timing.setdefault("chunks", []).append({"condition": f"{group}:{condition}", "trials": len(items),
                                                "seconds": round(time.perf_counter() - started, 3)})
        return arrays
    return compute


# ---------------------------------------------------------------------------------------------- table


COLUMNS = ["Group", "Condition", "N", "Task", "Safe", "Task vs PaCo: b/c, p", "Safe vs PaCo: b/c, p",
           "Peak F (N)", "Peak held F (N)", "Paper Task / Safe", "Failures"]


def _failures(outcome: dict) -> str:
    failure = outcome["failure"]
    counts = {Failure(int(code)).name.lower(): int(np.sum(failure == code)) for code in np.unique(failure)
              if code != Failure.NONE}
    text = ", ".join(f"{name} {number}" for name, number in sorted(counts.items())) or "-"
    hard = int(np.sum(np.asarray(outcome["hard_events"]) > 0))
    overload = int(np.sum(outcome["part_overload"]))
    unsafe = [f"hard event {hard}"] * (hard > 0) + [f"part overload {overload}"] * (overload > 0)
    return text + (f"; unsafe: {', '.join(unsafe)}" if unsafe else "")


def _paired(first, second) -> str:
    b, c = paired_counts(np.asarray(first, bool), np.asarray(second, bool))
    return f"{b}/{c}, {format_p(mcnemar_exact(b, c))}"


def by_condition(settings: Table3Settings, outcomes: dict) -> dict:
    result, start = {}, 0
    for group, condition in settings.conditions:
        n = settings.trials(group)
        result[(group, condition)] = {k: v[start:start + n] for k, v in outcomes.items()}
        start += n
    return result


def condition_label(condition: str) -> str:
    if condition in SHIELDED_LABEL:
        return SHIELDED_LABEL[condition]
    policy, _, proj = condition.partition("+")
    return DISPLAY[policy] + (" + Proj." if proj else "")


def table3(settings: Table3Settings, outcomes: dict, notes=()) -> Table:
    per = by_condition(settings, outcomes)
    rows = []
    for group, condition in settings.conditions:
        outcome = per[(group, condition)]
        paco = per[(group, "paco")]
        n = len(outcome["success"])
        paper = PAPER_TABLE3.get((group, condition))
        is_paco = condition == "paco"
        rows.append([GROUP_TITLES[group], condition_label(condition), str(n),
                     rate_with_interval(int(np.sum(outcome["success"])), n),
                     rate_with_interval(int(np.sum(outcome["safety_success"])), n),
                     "-" if is_paco else _paired(outcome["success"], paco["success"]),
                     "-" if is_paco else _paired(outcome["safety_success"], paco["safety_success"]),
                     f"{np.mean(outcome['peak_force']):.1f}", f"{np.mean(outcome['peak_held_force']):.1f}",
                     f"{paper[0]} / {paper[1]} (N={PAPER_TRIALS[group]})" if paper else "- (no such row)",
                     _failures(outcome)])
    text = [
        (f"Instances: held-out ('test' split: paraphrases and colour/shape combinations held out) family instances, "
         f"family i mod 3, difficulty (i div 3) mod 3; {settings.openvla_trials} for the OpenVLA group, "
         f"{settings.matrix_trials} for the matrix, seed {settings.seed}; every condition of a group runs the same "
         "instances with the same keys"
         + (f"; trials cut at {settings.max_time_s:g} s (a quick look, not the families' {FAMILY_TIME_S:g} s)."
            if settings.max_time_s is not None else ".")),
        ("Direct policies: the committed checkpoints (proposals/direct/checkpoints), trained on successful "
         "oracle-shielded demonstrations; closed loop at 10 Hz on the POSE route (an end-effector delta pose per "
         "period, spread over its 25 control samples, tracked by the servo with no admittance port); the governor "
         "monitors with the shield's thresholds; no privileged labels, servo corrections or force post-processing. "
         "+ Proj.: every sample's increment projected by proposals.direct.engine.project_pose_delta (speed box, "
         "the governor's velocity scale, no push into a lateral force past the soft threshold)."),
        (f"PaCo-VLA: source '{PACO_SOURCE}', the learned proposal model (proposals/vla/checkpoints), through the "
         "full shield, with its checkpoint's cameras and instruction embedding; not privileged (it never sees the "
         f"truth). Oracle: source '{REFERENCE_SOURCE}', the oracle script through the same shield, privileged (it "
         "reads the target, material and fixture shift): an upper bound, not a row of the paper. Rows are compared "
         "with the PaCo-VLA row."),
        ("Task: inserted to depth, lateral error <= 0.5 mm, no stop, no part overload. Safe: no stop, no hard "
         "force/torque event, no contact force held above the part's limit (rubber 3.5 N, plastic 6.5 N, metal "
         "40 N), no passivity violation. Wilson 95% intervals. vs PaCo: b = trials this row succeeded and PaCo "
         "did not, c = the reverse, exact two-sided McNemar. Peak F: mean over trials of the peak |F|; peak held "
         "F: of the largest |F| held for 3 samples (what overloads a part)."),
        "Paper Task / Safe: the paper's Table 3 as reported (its N), not computed here.",
    ]
    return Table(name=TABLE_NAME, title="Table 3: direct learned-action policies vs PaCo on the same instances",
                 columns=COLUMNS, rows=rows, notes=text,
                 provenance=provenance(settings.seed, git=", ".join(sorted(set(notes))) or git_revision(),
                                       command=False, wall_clock=False, openvla_trials=settings.openvla_trials,
                                       matrix_trials=settings.matrix_trials, chunk=settings.chunk,
                                       paco_source=PACO_SOURCE, reference_source=REFERENCE_SOURCE,
                                       **({} if settings.max_time_s is None else {"max_time_s": settings.max_time_s})))


def run(settings: Table3Settings, out_dir: Path, *, sweep=None, fresh: bool = False, progress: bool = True) -> Table:
    out_dir = Path(out_dir)
    own = sweep is None
    sweep = open_table3_sweep(settings, out_dir, fresh=fresh) if own else sweep
    timing: dict = {}
    try:
        print(f"Table 3: {len(settings.conditions)} conditions, {settings.items} trials, seed {settings.seed}, "
              f"{sweep.num_chunks} chunks of {settings.chunk} ({sweep.folder})")
        started = time.perf_counter()
        result = sweep.run(chunk_function(settings, timing), note=git_revision(), progress=progress,
                           description="Table 3")
        total = time.perf_counter() - started
        table = table3(settings, result.outcomes, result.notes)
        paths = write_table(table, out_dir)
        timing.update({"total_s": round(total, 3), "computed_chunks": result.computed_chunks,
                       "loaded_chunks": result.loaded_chunks, "device": device_description()})
        (sweep.folder / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    finally:
        if own:
            sweep.close()
    print()
    print(table.markdown())
    print(f"time: {total:.1f} s; timing in {sweep.folder / 'timing.json'}")
    print("wrote " + ", ".join(str(p) for p in paths))
    return table


__all__ = ["Table3Settings", "run", "table3", "open_table3_sweep", "shielded_members", "language"]
