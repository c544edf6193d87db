"""The paper's figures from stored results: `paco figures` draws every figure whose inputs exist.

    paco figures [--out RESULTS] [--figures DIR] [--only heatmap shield contact visual] [--camera-size 64]

Owns the four figures, each a function from arrays to a matplotlib figure written as PNG and PDF
(`draw_heatmap`, `draw_shield_mechanism`, `draw_contact_traces`, `draw_visual_validation`), the readers that
build those arrays from a results folder (`read_cells`, `stored_outcomes`, `select_contact_pair`,
`rerun_chunks`, `shield_samples`, `visual_rollouts`), and `draw_all`, which `paco figures` calls and which
reports, per figure, the files it wrote or why it skipped it.

Inputs, under the results folder that `paco run` writes (`--out`, default `experiments/results`):

* **Semantic attribution heatmap** (`heatmap`): `<out>/table2/cells.csv`, one row per (mode, family,
  difficulty) with the counts `trials, task, safe, valid` (Table 2's sweep writes it). Task success is
  drawn as `task / trials`: family x mode (summed over difficulties), and family x difficulty x mode. Modes
  and families keep the CSV's order of first appearance; difficulties are ordered easy, medium, hard.
* **Shield mechanism** (`shield`), **contact-aligned traces** (`contact`): the Table 1 (bottom) controllers
  sweep, `<out>/table1_bottom/`. A sweep stores outcomes only, so the figures rerun the trials they need:
  the sweep chunk that holds the chosen instance, rebuilt from the stored manifest (the same instances,
  keys, padded items and batch shape, as `paco view` does; `check_same_code` refuses a sweep made by
  other code), through `probe_rollout`, which is `envs.rollout.rollout` that also returns, per sample, the
  source's own command (its proposed schedule, whether one was present, the route). Every rerun trial's
  outcome is compared with the stored one and the differences are reported.
  - The contact pair (`select_contact_pair`): an instance on which a shielded controller (the nonsemantic
    shield, else the oracle script) succeeded and an unshielded classical controller (DIRECT route)
    failed, preferring a safety stop or part overload and then the largest peak force. First contact is
    the first sample whose measured contact force |F| reaches `CONTACT_FORCE_N`; both traces are drawn
    against the time since it, the shielded run's stages shaded.
  - The shield samples (`shield_samples`): every applied sample (before the trial ended, dt valid, not
    terminated) of every shielded trial in the rerun chunk. The trace records the applied schedule, beta,
    A_k, E_k and the damping credit, not the candidate; the candidate theta^0_k is rebuilt exactly from what
    is recorded: the source's schedule on FRESH samples, the last accepted one on LATCHED samples (the
    gate's cache), `paco_jax.shield.recovery` of theta_{k-1} on RECOVERY and GOVERNOR samples. Then
    theta^box = `clip_to_box`, theta^pass = `project` (the shield's own functions), and the rebuild is
    checked: theta_{k-1} + beta (theta^pass - theta_{k-1}) must equal the recorded theta_k (the largest
    difference is printed). E^-_k = min(E_max, E_{k-1} + P_D,k).
  - A second row, where `<out>/table1_top_dynamic.md` exists (`paco run contract`): the first
    `CONTRACT_SEQUENCES_DRAWN` of Table 1 (top)'s dynamic sequences (condition PaCo + Proj., the seed,
    sequence count and length read from that table's provenance, keys as `experiments.contract` derives
    them), rerun with records (`experiments.dynamic_contract.run_sequence`); the proposal each sample
    received is rebuilt from the sequence's own adversarial stream at the recorded clock and port state,
    and checked the same way. The connector trials' scripted sources stay inside the box and the margin,
    so the first row shows the shield idle where the second shows it acting.
  - Panels, per row: (a) stiffness against damping (x, y, z axes) of the unfiltered proposals (the
    received FRESH proposals of the shielded runs and, in the first row, for contrast, the schedules the
    classical controllers of the same chunk sent, which their DIRECT runtime clips into the same box), an
    arrow to where the box sends each one outside it, values beyond the panel drawn at its edge; (b)
    min_i rho_i(theta^box; theta_{k-1}) against min_i rho_i(theta^pass; theta_{k-1}) with the line
    2 d_margin; (c) beta_k against the tank demand alpha A_k / [E^-_k - E_min]_+ (samples with A_k > 0),
    coloured by E^-_k, with Alg. 3's beta = min(1, 1 / demand); and E_k over time.
* **Visual-validation panel** (`visual`): three rollouts of Table 1's instances, one per difficulty (the
  visual-recovery family's first instance of each, under the oracle script: the fixture moves, so the
  frames show the recovery), with the environment's camera in the rollout (`EnvConfig.camera =
  envs.camera.RolloutCamera`, 10 Hz, `record_frames`: the JAX ray caster, rendered at the first sample of
  each camera tick inside the scan); the start, middle and final camera ticks of each (the final one is
  the first tick at or after the trial ended, when the state no longer changes), overview and wrist. These three trials run
  as their own batch of three (not the sweep's chunk), so their outcome may differ from the stored one
  in contact rounding; the figure's row labels give the rerun's own outcome.

Nothing here imports JAX until a figure that reruns trials is drawn; the heatmap needs only numpy and
matplotlib.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import NamedTuple

import numpy as np

FIGURES_DIR = "figures"  # <out>/figures/ unless told otherwise
CELLS_CSV = Path("table2") / "cells.csv"
CELL_COLUMNS = ("mode", "family", "difficulty", "trials", "task", "safe", "valid")
DIFFICULTY_ORDER = ("easy", "medium", "hard")
CONTACT_FORCE_N = 1.0  # first contact: the measured |F| reaches this (the sensor's noise is 0.05 N per substep)
SHIELDED = ("nonsemantic", "oracle")  # Table 1 controllers that send Proposals through the shield, preferred first
CONTRACT_TABLE = "table1_top_dynamic.md"  # written by `paco run contract` into <out>
CONTRACT_SEQUENCES_DRAWN = 8
VISUAL_FAMILY = "recovery"
VISUAL_CONTROLLER = "oracle"
FIGURE_NAMES = ("heatmap", "shield", "contact", "visual")


class Drawn(NamedTuple):
    """A figure written: its files, a one-line account of what it shows, and the values it drew."""

    name: str
    paths: tuple
    summary: str
    values: dict


class Skipped(NamedTuple):
    name: str
    reason: str


def _new_figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _save(figure, out_base: Path) -> tuple:
    out_base = Path(out_base)
    out_base.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for suffix in (".png", ".pdf"):
        path = out_base.with_suffix(suffix)
        figure.savefig(path, dpi=150 if suffix == ".png" else None)
        paths.append(path)
    return tuple(paths)


# ------------------------------------------------------------------------------- semantic attribution heatmap


class Cells(NamedTuple):
    """Table 2's per-cell counts, as arrays (family, difficulty, mode); trials 0 where a cell is absent."""

    modes: tuple
    families: tuple
    difficulties: tuple
    trials: np.ndarray
    task: np.ndarray
    safe: np.ndarray
    valid: np.ndarray


def _ordered(values, preferred=()) -> tuple:
    seen = list(dict.fromkeys(values))
    first = [v for v in preferred if v in seen]
    return tuple(first + [v for v in seen if v not in first])


def read_cells(path) -> Cells:
    """`cells.csv` (columns `CELL_COLUMNS`) as `Cells`; a clear ValueError naming the row and field otherwise."""
    path = Path(path)
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        missing = [c for c in CELL_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path}: missing columns {missing} (needs {', '.join(CELL_COLUMNS)})")
        rows = []
        for number, row in enumerate(reader, start=2):
            counts = {}
            for field in ("trials", "task", "safe", "valid"):
                text = (row[field] or "").strip()
                try:
                    counts[field] = int(text)
                except ValueError:
                    raise ValueError(f"{path} line {number}: {field} must be an integer count, got {text!r}") from None
                if counts[field] < 0:
                    raise ValueError(f"{path} line {number}: {field} must be >= 0, got {counts[field]}")
            if counts["trials"] < 1:
                raise ValueError(f"{path} line {number}: trials must be >= 1, got {counts['trials']}")
            for field in ("task", "safe", "valid"):
                if counts[field] > counts["trials"]:
                    raise ValueError(f"{path} line {number}: {field} must be <= trials = {counts['trials']}, "
                                     f"got {counts[field]}")
            key = tuple((row[c] or "").strip() for c in ("mode", "family", "difficulty"))
            if not all(key):
                raise ValueError(f"{path} line {number}: mode, family and difficulty must be non-empty, got {key}")
            rows.append((key, counts, number))
    if not rows:
        raise ValueError(f"{path}: no rows")
    modes = _ordered([k[0] for k, _, _ in rows])
    families = _ordered([k[1] for k, _, _ in rows])
    difficulties = _ordered([k[2] for k, _, _ in rows], DIFFICULTY_ORDER)
    shape = (len(families), len(difficulties), len(modes))
    arrays = {field: np.zeros(shape, np.int64) for field in ("trials", "task", "safe", "valid")}
    seen = {}
    for (mode, family, difficulty), counts, number in rows:
        if (mode, family, difficulty) in seen:
            raise ValueError(f"{path} line {number}: the cell ({mode}, {family}, {difficulty}) repeats line "
                             f"{seen[(mode, family, difficulty)]}")
        seen[(mode, family, difficulty)] = number
        at = (families.index(family), difficulties.index(difficulty), modes.index(mode))
        for field, value in counts.items():
            arrays[field][at] = value
    return Cells(modes, families, difficulties, **arrays)


def heatmap_rates(cells: Cells) -> tuple[np.ndarray, np.ndarray]:
    """(family x mode, (family, difficulty) x mode) Task rates; NaN where a cell has no trials."""
    with np.errstate(invalid="ignore", divide="ignore"):
        by_family = cells.task.sum(axis=1) / cells.trials.sum(axis=1)
        stratified = (cells.task / cells.trials).reshape(-1, len(cells.modes))
    by_family = np.where(cells.trials.sum(axis=1) > 0, by_family, np.nan)
    stratified = np.where(cells.trials.reshape(-1, len(cells.modes)) > 0, stratified, np.nan)
    return by_family, stratified


def draw_heatmap(cells: Cells, out_base) -> Drawn:
    """Task success, family x mode (top) and family x difficulty x mode (bottom), each cell annotated k/n."""
    from matplotlib import colormaps

    by_family, stratified = heatmap_rates(cells)
    num_modes = len(cells.modes)
    rows_top, rows_bottom = len(cells.families), stratified.shape[0]
    figure = _new_figure(max(6.0, 0.85 * num_modes + 2.2), 0.42 * (rows_top + rows_bottom) + 2.6)
    axes_top, axes_bottom = figure.subplots(2, 1, height_ratios=[rows_top + 0.5, rows_bottom + 0.5])
    cmap = colormaps["viridis"].with_extremes(bad="0.85")
    family_k, family_n = cells.task.sum(axis=1), cells.trials.sum(axis=1)
    drawn = {}
    for axes, rates, k, n, labels, key in (
            (axes_top, by_family, family_k, family_n, list(cells.families), "family"),
            (axes_bottom, stratified, cells.task.reshape(-1, num_modes), cells.trials.reshape(-1, num_modes),
             [f"{f} / {d}" for f in cells.families for d in cells.difficulties], "stratified")):
        image = axes.imshow(np.ma.masked_invalid(rates), cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
        drawn[key] = np.ma.filled(image.get_array().astype(float), np.nan)
        for (row, column), rate in np.ndenumerate(rates):
            text = "n/a" if not np.isfinite(rate) else f"{rate:.2f}\n{k[row, column]}/{n[row, column]}"
            colour = "black" if (np.isfinite(rate) and rate > 0.6) or not np.isfinite(rate) else "white"
            axes.text(column, row, text, ha="center", va="center", fontsize=7, color=colour)
        axes.set_yticks(range(len(labels)), labels, fontsize=8)
        if key == "stratified":  # the top panel has the same columns
            axes.set_xticks(range(num_modes), cells.modes, rotation=35, ha="right", fontsize=8)
        else:
            axes.set_xticks(range(num_modes), [""] * num_modes)
        if key == "stratified":
            for boundary in range(1, len(cells.families)):
                axes.axhline(boundary * len(cells.difficulties) - 0.5, color="white", linewidth=2)
    axes_top.set_title("Task success by semantic family and mode", fontsize=10)
    axes_bottom.set_title("by family and difficulty", fontsize=9)
    figure.colorbar(axes_top.images[0], ax=[axes_top, axes_bottom], label="Task success rate", shrink=0.6)
    paths = _save(figure, out_base)
    total = int(cells.trials.sum())
    return Drawn("heatmap", paths, f"Task success of {num_modes} modes x {len(cells.families)} families x "
                 f"{len(cells.difficulties)} difficulties ({total} trials)", drawn)


# ------------------------------------------------------------------------------------- stored controllers sweep


def stored_outcomes(folder) -> tuple[dict, dict]:
    """(manifest, {controller: {field: array over instances}}) of a controllers sweep's finished chunks; the
    instances of unfinished chunks are NaN/-1 and listed by `present` (a bool array over instances)."""
    from experiments.sweep import chunk_items, chunk_name, digest, load_chunk, read_manifest

    folder = Path(folder)
    manifest = read_manifest(folder)
    try:
        controllers, trials = list(manifest["controllers"]), int(manifest["trials"])
        items, chunk_size = int(manifest["sweep_items"]), int(manifest["sweep_chunk_size"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"the sweep in {str(folder)!r} is not a controllers sweep (its manifest names no "
                         "controllers, trials, sweep_items and sweep_chunk_size)") from None
    wanted = digest(manifest)
    fields, done = {}, np.zeros(items, bool)
    for chunk in range(-(-items // chunk_size)):
        indices = chunk_items(items, chunk_size, chunk)
        loaded = load_chunk(folder / chunk_name(chunk), wanted, indices)
        if loaded is None:
            continue
        for key, value in loaded[0].items():
            if key not in fields:
                fill = np.nan if np.issubdtype(value.dtype, np.floating) else -1
                fields[key] = np.full((items,) + value.shape[1:], fill, value.dtype)
            fields[key][indices] = value
        done[indices] = True
    if not fields:
        raise FileNotFoundError(f"the sweep in {str(folder)!r} has no finished chunk yet")
    count = len(controllers)
    per = {name: {key: value.reshape((trials, count) + value.shape[1:])[:, index] for key, value in fields.items()}
           for index, name in enumerate(controllers)}
    for index, name in enumerate(controllers):
        per[name]["present"] = done.reshape(trials, count)[:, index]
    return manifest, per


class ContactPair(NamedTuple):
    instance: int
    shielded: str
    unshielded: str


def select_contact_pair(per: dict) -> ContactPair:
    """A shielded success and an unshielded failure on one instance (see the module docstring)."""
    from envs.insertion import Failure

    shielded = [name for name in SHIELDED if name in per]
    unshielded = [name for name in per if name not in SHIELDED]
    if not shielded or not unshielded:
        raise ValueError(f"the sweep needs a shielded controller ({', '.join(SHIELDED)}) and an unshielded one; "
                         f"it ran {', '.join(per)}")
    force_failures = (int(Failure.SAFETY_STOP), int(Failure.PART_OVERLOAD))
    for name in shielded:
        won = per[name]["present"] & per[name]["success"].astype(bool)
        best, best_key = None, None
        for other in unshielded:
            o = per[other]
            lost = won & o["present"] & ~o["success"].astype(bool) & (o["peak_force"] >= CONTACT_FORCE_N)
            for instance in np.flatnonzero(lost):
                key = (int(o["failure"][instance]) in force_failures, float(o["peak_force"][instance]))
                if best_key is None or key > best_key:
                    best, best_key = ContactPair(int(instance), name, other), key
        if best is not None:
            return best
    raise ValueError("no instance of the stored sweep has a shielded success and an unshielded failure with contact")


def probe_rollout(env, params, key, source, settings=None):
    """`envs.rollout.rollout` (the same scan, keys and camera ticks) that also returns what the source sent
    each sample: `(records, proposed Schedule, present, route, outcome)`."""
    from envs.interface import as_command
    from envs.rollout import rollout

    def sent(out):
        command = as_command(out)
        return command.proposal.theta, command.proposal.present, command.route

    _, (records, (proposed, present, route)), outcome = rollout(
        env, params, key, source, num_steps=env.config.max_steps, settings=settings, probe=sent)
    return records, proposed, present, route, outcome


class Rerun(NamedTuple):
    """Rerun sweep items: per item (leading axis) the records, the source's commands, the outcome."""

    items: np.ndarray  # sweep item indices
    instances: np.ndarray
    controllers: tuple  # controller name per item
    records: object  # envs.insertion.SampleRecord, (items, samples)
    proposed: object  # paco_jax.types.Schedule, (items, samples, 6)
    present: np.ndarray  # (items, samples)
    route: np.ndarray  # (items, samples)
    outcome: dict  # field -> (items,)
    differences: dict  # item -> list of 'field: rerun X, sweep Y' against the stored outcome
    env: object
    tasks: object  # TaskParams of every instance of the sweep (numpy)


def rerun_chunks(folder, instances) -> Rerun:
    """Every item of the sweep chunks holding `instances`, rerun as the sweep ran them (see the docstring)."""
    import jax
    import jax.numpy as jnp

    from experiments.controllers import compiled_batch, settings_from_manifest, trial_keys, trial_tasks
    from experiments.sweep import finished_item, item_chunk, read_manifest
    from experiments.view_trial import SweepTrial, check_same_code, outcome_differences

    folder = Path(folder)
    manifest = read_manifest(folder)
    check_same_code(SweepTrial(folder, manifest, manifest["controllers"][0], 0, 0))
    settings = settings_from_manifest(manifest)
    count = len(settings.controllers)
    chunks = sorted({item_chunk(settings.items, settings.chunk, i * count + c).chunk
                     for i in instances for c in range(count)})
    env, switch, _ = compiled_batch(settings.controllers, settings.env_config, False)
    batch = jax.jit(jax.vmap(lambda p, k, s: probe_rollout(env, p, k, switch, s)))
    tasks = trial_tasks(settings.seed, settings.trials, env.config.scene)
    parts = []
    for chunk in chunks:
        padded = item_chunk(settings.items, settings.chunk, chunk * settings.chunk).items
        real = np.unique(padded)
        inst, index = padded // count, (padded % count).astype(np.int32)
        params = jax.tree.map(lambda leaf: jnp.asarray(leaf[inst]), tasks)
        result = jax.device_get(batch(params, trial_keys(settings.seed, inst), jnp.asarray(index)))
        rows = np.searchsorted(padded, real)  # the first row of each real item (padding repeats the last)
        parts.append((real, jax.tree.map(lambda leaf: np.asarray(leaf)[rows], result)))
    items = np.concatenate([real for real, _ in parts])
    records, proposed, present, route, outcome = jax.tree.map(lambda *xs: np.concatenate(xs), *[p for _, p in parts])
    differences = {}
    for row, item in enumerate(items):
        stored = finished_item(folder, int(item))
        if stored is not None:
            mine = jax.tree.map(lambda leaf: leaf[row], outcome)
            found = outcome_differences(mine, stored)
            if found:
                differences[int(item)] = found
    return Rerun(items, items // count, tuple(settings.controllers[i % count] for i in items), records, proposed,
                 present, route, outcome._asdict(), differences, env, tasks)


def _live(records) -> np.ndarray:
    """(items, samples) bool: the samples up to and including the one that ended the trial."""
    done = np.asarray(records.done, bool)
    before = np.cumsum(done, axis=1) - done  # samples strictly before the first done
    return before == 0


# --------------------------------------------------------------------------------------------- shield figure


class ShieldSamples(NamedTuple):
    """Applied samples of shielded trials, flattened (samples,), with per-axis arrays (samples, 6)."""

    fresh: np.ndarray  # bool: the candidate is a received, accepted proposal
    proposed: object  # Schedule: theta^0 (the candidate)
    boxed: object  # Schedule: theta^box
    passed: object  # Schedule: theta^pass
    applied: object  # Schedule: theta_k (recorded)
    rho_box: np.ndarray  # min_i rho_i(theta^box; theta_{k-1})
    rho_pass: np.ndarray  # min_i rho_i(theta^pass; theta_{k-1})
    beta: np.ndarray
    charge: np.ndarray  # A_k
    energy_pre: np.ndarray  # E^-_k
    energy: np.ndarray  # E_k
    time_s: np.ndarray  # sample time within its trial
    trial: np.ndarray  # which trial (row of the rerun)
    rebuild_error: float  # max |theta_{k-1} + beta (theta^pass - theta_{k-1}) - theta_k| / (1 + |theta_k|)
    unshielded: object  # Schedule of the classical controllers' sent schedules (present samples), (n, 6)


def shield_samples(rerun: Rerun) -> ShieldSamples:
    """The candidate, box and margin projections and the tank of every applied sample of the rerun's shielded
    trials (module docstring); the classical controllers' sent schedules ride along for panel (a)."""
    import jax

    from envs.interface import Route
    from paco_jax.types import Schedule

    route = np.asarray(rerun.route)
    live = _live(rerun.records)
    shielded = np.all((route == Route.SHIELD) | ~live, axis=1)
    if not shielded.any():
        raise ValueError("the rerun chunk holds no shielded trial")
    sent = np.asarray(rerun.present, bool) & live & ~shielded[:, None]
    unshielded = Schedule(*(np.asarray(x, np.float64)[sent] for x in rerun.proposed))
    pick = lambda tree: jax.tree.map(lambda x: np.asarray(x)[shielded], tree)  # noqa: E731
    return samples_from_trace(rerun.env.config.shield, pick(rerun.records.shield), pick(rerun.proposed),
                              live[shielded], unshielded)


def samples_from_trace(config, trace, proposed, live, unshielded=None, dt_s=None) -> ShieldSamples:
    """`ShieldSamples` of shielded trials from their recorded `Trace` (axes (trials, samples)), the schedule
    the source sent each sample (`proposed`, a Schedule (trials, samples, 6)) and `live` (the samples before
    each trial ended). Every trial starts from `shield_init(config)`; `dt_s` (trials, samples) is each
    sample's interval (default: the nominal period `config.dt_s`)."""
    import jax
    import jax.numpy as jnp

    from paco_jax.config import CandidateKind
    from paco_jax.energy import clip_to_box
    from paco_jax.shield import project, recovery, shield_init
    from paco_jax.types import Schedule

    initial = shield_init(config, jnp.float32)
    applied = Schedule(*(np.asarray(x, np.float64) for x in trace.theta))
    trials = applied.mass.shape[0]
    dt_all = np.full(applied.mass.shape[:2], config.dt_s, np.float32) if dt_s is None else np.asarray(dt_s, np.float32)
    first = Schedule(*(np.broadcast_to(np.asarray(x, np.float64), (trials, 1, 6)) for x in initial.theta))
    prev = Schedule(*(np.concatenate([f, a[:, :-1]], axis=1) for f, a in zip(first, applied)))
    proposed = Schedule(*(np.asarray(x, np.float64) for x in proposed))
    accepted = np.asarray(trace.accepted, bool)
    # The gate's cache: the last accepted proposal's schedule, forward filled (before any: the initial one).
    last = np.maximum.accumulate(np.where(accepted, np.arange(accepted.shape[1])[None, :], -1), axis=1)
    rows = np.arange(trials)[:, None]
    cached = Schedule(*(np.where((last >= 0)[..., None], p[rows, np.maximum(last, 0)], f)
                        for p, f in zip(proposed, first)))
    candidate = np.asarray(trace.candidate)
    intervention = candidate == CandidateKind.GOVERNOR
    recovered = jax.device_get(recovery(config, Schedule(*(jnp.asarray(x, jnp.float32) for x in prev)),
                                        jnp.asarray(intervention)[..., None]))
    fresh_all, latched_all = (candidate == CandidateKind.FRESH)[..., None], (candidate == CandidateKind.LATCHED)[..., None]
    theta0 = Schedule(*(np.where(fresh_all, f, np.where(latched_all, c, np.asarray(r, np.float64)))
                        for f, c, r in zip(proposed, cached, recovered)))
    use = np.asarray(live, bool) & np.asarray(trace.dt_ok, bool) & ~np.asarray(trace.terminated, bool)
    flat = lambda tree: Schedule(*(np.asarray(x)[use] for x in tree))  # noqa: E731
    theta0, prev_f, applied_f = flat(theta0), flat(prev), flat(applied)
    dt = dt_all[use]
    as_jax = lambda s: Schedule(*(jnp.asarray(x, jnp.float32) for x in s))  # noqa: E731
    boxed = Schedule(*(np.asarray(x, np.float64) for x in jax.device_get(clip_to_box(config, as_jax(theta0)))))
    passed = jax.vmap(lambda t, p, d: project(config, t, p, d))(as_jax(theta0), as_jax(prev_f), jnp.asarray(dt))
    passed = Schedule(*(np.asarray(x, np.float64) for x in jax.device_get(passed)))
    beta = np.asarray(trace.beta, np.float64)[use]
    rebuilt = Schedule(*(p + beta[:, None] * (q - p) for p, q in zip(prev_f, passed)))
    error = max(float(np.max(np.abs(r - a) / (1 + np.abs(a)), initial=0.0)) for r, a in zip(rebuilt, applied_f))
    rho = lambda t: np.min(2 * t.damping - (t.mass - prev_f.mass) / dt[:, None].astype(np.float64), axis=1)  # noqa: E731
    energy = np.asarray(trace.tank_energy, np.float64)
    energy_prev = np.concatenate([np.full((trials, 1), config.tank_initial), energy[:, :-1]], axis=1)
    energy_pre = np.minimum(config.tank_max, energy_prev + np.asarray(trace.damping_credit, np.float64))
    times = np.cumsum(dt_all.astype(np.float64), axis=1)
    if unshielded is None:
        unshielded = Schedule(*(np.zeros((0, 6)),) * 3)
    return ShieldSamples(fresh=(candidate == CandidateKind.FRESH)[use], proposed=theta0, boxed=boxed, passed=passed,
                         applied=applied_f, rho_box=rho(boxed), rho_pass=rho(passed), beta=beta,
                         charge=np.asarray(trace.tank_charge, np.float64)[use], energy_pre=energy_pre[use],
                         energy=energy[use], time_s=times[use], trial=np.broadcast_to(rows, use.shape)[use],
                         rebuild_error=error, unshielded=unshielded)


def _outside(config, k, d, axis: int = 0):
    k_lo, k_hi = (np.broadcast_to(np.asarray(v, float), (6,))[axis] for v in (config.stiffness_min, config.stiffness_max))
    d_lo, d_hi = (np.broadcast_to(np.asarray(v, float), (6,))[axis] for v in (config.damping_min, config.damping_max))
    return ~((k >= k_lo) & (k <= k_hi) & (d >= d_lo) & (d <= d_hi))


def shield_counts(samples: ShieldSamples, config) -> dict:
    """What the shield did on these samples: the numbers the panels' titles and the summary give."""
    fresh = samples.fresh
    k, d = samples.proposed.stiffness[fresh][:, :3], samples.proposed.damping[fresh][:, :3]
    threshold = 2 * config.d_margin
    return {"samples": int(samples.beta.size), "trials": int(len(np.unique(samples.trial))),
            "proposal_values": int(k.size), "outside_box": int(np.sum(_outside(config, k, d))),
            "classical_values": int(samples.unshielded.stiffness[:, :3].size),
            "classical_outside": int(np.sum(_outside(config, samples.unshielded.stiffness[:, :3],
                                                     samples.unshielded.damping[:, :3]))),
            "margin_short": int(np.sum(samples.rho_box < threshold)),
            "margin_short_after": int(np.sum(samples.rho_pass < threshold - 1e-3)),
            "charged": int(np.sum(samples.charge > 0)), "scaled": int(np.sum(samples.beta < 1)),
            "min_energy": float(samples.energy.min()) if samples.energy.size else float("nan"),
            "rebuild_error": float(samples.rebuild_error)}


def _box_panel(ax, samples: ShieldSamples, config, counts: dict):
    from matplotlib.patches import Rectangle

    k_lo, k_hi, d_lo, d_hi = (np.broadcast_to(np.asarray(v, float), (6,))[0] for v in
                              (config.stiffness_min, config.stiffness_max, config.damping_min, config.damping_max))
    ax.add_patch(Rectangle((k_lo, d_lo), k_hi - k_lo, d_hi - d_lo, fill=False, edgecolor="black", linewidth=1.2,
                           label=r"$\Theta_{box}$ (x, y, z)"))
    fresh = samples.fresh
    groups = [("classical (sent; clipped by the same box)", samples.unshielded.stiffness[:, :3].ravel(),
               samples.unshielded.damping[:, :3].ravel(), "tab:red", "x"),
              ("shielded proposals (received)", samples.proposed.stiffness[fresh][:, :3].ravel(),
               samples.proposed.damping[fresh][:, :3].ravel(), "tab:blue", "o")]
    # Values far outside the box are drawn at the panel's edge (their arrow shows where the box sends them).
    edge_k, edge_d = (-1.0, 3 * k_hi), (d_lo / 3, 3 * d_hi)
    for label, k, d, colour, marker in groups:
        if not k.size:
            continue
        kc, dc = np.clip(np.nan_to_num(k, nan=edge_k[1]), *edge_k), np.clip(np.nan_to_num(d, nan=edge_d[1]), *edge_d)
        moved = _outside(config, k, d)
        ends = np.stack([kc, dc, np.clip(np.nan_to_num(k, nan=k_hi), k_lo, k_hi),
                         np.clip(np.nan_to_num(d, nan=d_hi), d_lo, d_hi)], 1)
        for k0, d0, k1, d1 in np.unique(ends[moved], axis=0)[:150]:
            ax.annotate("", (k1, d1), (k0, d0), arrowprops=dict(arrowstyle="->", color=colour, lw=0.5, alpha=0.5))
        unique = np.unique(np.stack([kc, dc], 1), axis=0)
        ax.scatter(unique[:, 0], unique[:, 1], s=16, marker=marker, label=label, zorder=3,
                   **({"facecolors": "none", "edgecolors": colour} if marker == "o" else {"color": colour}))
    ax.set_xscale("symlog", linthresh=10)
    ax.set_yscale("log")
    ax.set_xlim(edge_k[0] - 1, edge_k[1] * 1.3)
    ax.set_ylim(edge_d[0] / 1.3, edge_d[1] * 1.3)
    ax.set_xlabel("stiffness K (N/m), axes x, y, z")
    ax.set_ylabel("damping D (N s/m)")
    ax.set_title(f"(a) box projection: outside the box\n{counts['outside_box']}/{counts['proposal_values']} "
                 f"shielded, {counts['classical_outside']}/{counts['classical_values']} classical values", fontsize=8)
    ax.legend(fontsize=6, loc="lower right")


def _margin_panel(ax, samples: ShieldSamples, config, counts: dict):
    threshold = 2 * config.d_margin
    below = samples.rho_box < threshold
    ax.scatter(samples.rho_box[~below], samples.rho_pass[~below], s=5, color="0.6", label="kept")
    ax.scatter(samples.rho_box[below], samples.rho_pass[below], s=12, color="tab:orange",
               label=r"projected ($\rho^{box} < 2d_{margin}$)")
    ax.axhline(threshold, color="black", linestyle="--", linewidth=1, label=r"$2d_{margin}$")
    ax.axvline(threshold, color="black", linestyle=":", linewidth=1)
    ax.set_xscale("symlog", linthresh=10)
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xlabel(r"$\min_i \rho_i(\theta^{box};\theta_{k-1})$")
    ax.set_ylabel(r"$\min_i \rho_i(\theta^{pass};\theta_{k-1})$")
    ax.set_title(f"(b) margin projection onto $\\rho \\geq 2d_{{margin}} = {threshold:g}$\n"
                 f"short: {counts['margin_short']}/{counts['samples']} before, {counts['margin_short_after']} after",
                 fontsize=8)
    ax.legend(fontsize=6, loc="lower right")


def _tank_panel(ax, samples: ShieldSamples, config, counts: dict, figure):
    available = np.maximum(samples.energy_pre - config.tank_min, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        demand = config.alpha * samples.charge / available
    shown = (samples.charge > 0) & np.isfinite(demand)
    points = ax.scatter(demand[shown], samples.beta[shown], c=samples.energy_pre[shown], s=7, cmap="plasma",
                        vmin=config.tank_min, vmax=config.tank_max)
    grid = np.logspace(-6, 3, 200)
    ax.plot(grid, np.minimum(1, 1 / grid), color="black", linewidth=1,
            label=r"Alg. 3: $\beta=\min(1, 1/\mathrm{demand})$")
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.1)
    ax.set_xlabel(r"tank demand $\alpha A_k / [E^-_k - E_{min}]_+$")
    ax.set_ylabel(r"$\beta_k$")
    ax.set_title(f"(c) tank scaling: {counts['charged']}/{counts['samples']} samples\nwith $A_k > 0$, "
                 f"{counts['scaled']} with $\\beta_k < 1$", fontsize=8)
    ax.legend(fontsize=6, loc="lower left")
    figure.colorbar(points, ax=ax, label=r"$E^-_k$ (J)")


def _energy_panel(ax, samples: ShieldSamples, config, counts: dict):
    for trial in np.unique(samples.trial)[:24]:
        of = samples.trial == trial
        ax.plot(samples.time_s[of], samples.energy[of], linewidth=0.7)
    ax.axhline(config.tank_min, color="black", linestyle="--", linewidth=1, label=r"$E_{min}$")
    ax.set_ylim(0, config.tank_max * 1.05)
    ax.set_xlabel("time in run (s)")
    ax.set_ylabel(r"$E_k$ (J)")
    ax.set_title(f"tank energy $E_k$, min {counts['min_energy']:.2f} J", fontsize=8)
    ax.legend(fontsize=6)


def draw_shield_mechanism(rows: list, config, out_base, *, title_note: str = "") -> Drawn:
    """Per row of (label, ShieldSamples): (a) box projection, (b) margin projection, (c) tank scaling, and the
    tank's energy over time (module docstring)."""
    if not rows:
        raise ValueError("draw_shield_mechanism needs at least one row of samples")
    figure = _new_figure(15.0, 4.3 * len(rows) + 0.4)
    subfigures = np.atleast_1d(figure.subfigures(len(rows), 1))
    values, summaries = {}, []
    for (label, samples), sub in zip(rows, subfigures):
        counts = shield_counts(samples, config)
        axes = sub.subplots(1, 4, width_ratios=[1.1, 1, 1, 0.8])
        _box_panel(axes[0], samples, config, counts)
        _margin_panel(axes[1], samples, config, counts)
        _tank_panel(axes[2], samples, config, counts, sub)
        _energy_panel(axes[3], samples, config, counts)
        sub.suptitle(label, fontsize=9, fontweight="bold")
        values[label] = counts
        summaries.append(f"{label}: {counts['samples']} applied samples of {counts['trials']} runs, "
                         f"{counts['outside_box']}/{counts['proposal_values']} shielded and "
                         f"{counts['classical_outside']}/{counts['classical_values']} classical proposal values "
                         f"outside the box, {counts['margin_short']} samples short of 2 d_margin before the margin "
                         f"projection and {counts['margin_short_after']} after, {counts['charged']} with A_k > 0 and "
                         f"{counts['scaled']} with beta < 1, min E_k {counts['min_energy']:.3f} J, rebuild error "
                         f"{counts['rebuild_error']:.1e}")
    if title_note:
        figure.suptitle(title_note, fontsize=8)
    paths = _save(figure, out_base)
    return Drawn("shield", paths, "; ".join(summaries), values)


def contract_sequence_samples(seed: int, sequences: int, steps: int, count: int) -> ShieldSamples:
    """The first `count` of Table 1 (top)'s dynamic sequences (`paco run contract`: condition PaCo + Proj.,
    `sequences` x `steps` from the seed), rerun with records: the adversarial proposal each sample received
    is rebuilt from the sequence's own stream (`adversarial_stream` at the recorded time and port state)."""
    import jax
    import jax.numpy as jnp

    from experiments.dynamic_contract import adversarial_stream, run_sequence, sample_sequence_params
    from paco_jax.config import ShieldConfig

    if not 1 <= count <= sequences:
        raise ValueError(f"count must be in [1, {sequences}], got {count}")
    config = ShieldConfig()
    dtype = jnp.dtype("float32")
    key = jax.random.fold_in(jax.random.key(seed), 3)  # experiments.contract.dynamic_table's key
    keys = jax.random.split(key, sequences)[:count]

    def one(k):
        audit, trace = run_sequence(config, k, steps, dtype, record=True)
        params = sample_sequence_params(k, steps, dtype)
        propose, _, _ = adversarial_stream(params, dtype)
        # The run's clock: 1 s at sample 0, then + dt_k (the interval that ends at sample k), in its dtype.
        time = jax.lax.scan(lambda t, d: (t + d, t + d), jnp.asarray(1.0, dtype), audit.dt_s[1:])[1]
        time = jnp.concatenate([jnp.asarray([1.0], dtype), time])
        step = jnp.arange(steps)
        u = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(jax.random.fold_in(params.key, 2), i), (26,),
                                                  dtype))(step)
        proposals = jax.vmap(propose)(step, time, audit.position, audit.velocity, u)
        return trace, proposals.theta, audit.dt_s

    trace, proposed, dt = jax.device_get(jax.jit(jax.vmap(one))(keys))
    live = np.ones(np.asarray(trace.beta).shape, bool)
    return samples_from_trace(config, trace, proposed, live, dt_s=dt)


# ---------------------------------------------------------------------------------- contact-aligned traces


class ContactTrace(NamedTuple):
    label: str
    time_s: np.ndarray  # since first contact
    force: np.ndarray  # |F| (N)
    lateral: np.ndarray  # |(Fx, Fy)|
    axial: np.ndarray  # Fz
    torque: np.ndarray  # |T|
    stage: np.ndarray  # int shield stage per sample
    outcome: str


def contact_trace(records, row: int, label: str, outcome: str, dt: float) -> ContactTrace:
    """One rerun trial's wrench, aligned at its first contact (|F| >= CONTACT_FORCE_N), cut where it ended."""
    live = _live(records)[row]
    wrench = np.asarray(records.wrench, np.float64)[row][live]
    force = np.linalg.norm(wrench[:, :3], axis=1)
    touching = np.flatnonzero(force >= CONTACT_FORCE_N)
    if touching.size == 0:
        raise ValueError(f"{label}: the trial never reaches {CONTACT_FORCE_N} N of contact force")
    time = (np.arange(len(force)) - touching[0]) * dt
    stage = np.asarray(records.shield.stage)[row][live]
    return ContactTrace(label, time, force, np.linalg.norm(wrench[:, :2], axis=1), wrench[:, 2],
                        np.linalg.norm(wrench[:, 3:], axis=1), stage, outcome)


def draw_contact_traces(success: ContactTrace, failure: ContactTrace, out_base, *, force_limit: float | None = None,
                        title: str = "") -> Drawn:
    """|F|, lateral |(Fx, Fy)| and |T| against time since first contact; the success's stages shaded."""
    from paco_jax.constants import Stage

    figure = _new_figure(7.5, 6.0)
    axes = figure.subplots(3, 1, sharex=True)
    colours = {"APPROACH": "0.95", "ALIGN": "#e8f0fb", "INSERT": "#e9f7e9", "DONE": "#fdf3e1"}
    for ax in axes:
        changes = np.flatnonzero(np.diff(success.stage)) + 1
        starts = np.concatenate([[0], changes])
        ends = np.concatenate([changes, [len(success.stage)]])
        for start, end in zip(starts, ends):
            name = Stage(int(success.stage[start])).name
            ax.axvspan(success.time_s[start], success.time_s[min(end, len(success.time_s) - 1)],
                       color=colours.get(name, "0.9"), zorder=0)
        ax.axvline(0, color="black", linewidth=0.8, linestyle=":")
    for trace, colour in ((success, "tab:blue"), (failure, "tab:red")):
        for ax, values in zip(axes, (trace.force, trace.lateral, trace.torque)):
            ax.plot(trace.time_s, values, color=colour, linewidth=1.0, label=f"{trace.label}: {trace.outcome}")
            ax.plot(trace.time_s[-1], values[-1], marker="o", color=colour, markersize=4)
    if force_limit is not None:
        axes[0].axhline(force_limit, color="black", linestyle="--", linewidth=0.8, label=f"part limit {force_limit:g} N")
    axes[0].set_ylabel("|F| (N)")
    axes[1].set_ylabel("|(Fx, Fy)| (N)")
    axes[2].set_ylabel("|T| (N m)")
    axes[2].set_xlabel("time since first contact (s)")
    axes[0].legend(fontsize=7, loc="upper left")
    x_lo = max(min(success.time_s[0], failure.time_s[0], -0.2), -0.5)
    x_hi = max(success.time_s[-1], failure.time_s[-1]) + 0.05
    axes[0].set_xlim(x_lo, x_hi)
    # Stage names of the shaded bands (the shielded run's), each at the start of its band within view.
    starts = np.concatenate([[0], np.flatnonzero(np.diff(success.stage)) + 1])
    ends = np.concatenate([starts[1:], [len(success.stage) - 1]])
    for start, end in zip(starts, ends):
        left = max(success.time_s[start], x_lo)
        if success.time_s[end] - left > 0.04 * (x_hi - x_lo):
            axes[0].text(left, 1.02, Stage(int(success.stage[start])).name.lower(), fontsize=7, va="bottom",
                         transform=axes[0].get_xaxis_transform())
    failure_changes = np.flatnonzero(np.diff(failure.stage)) + 1
    for change in failure_changes:  # the unshielded run's own stage changes
        axes[2].axvline(failure.time_s[change], color="tab:red", linewidth=0.6, linestyle=":")
    if title:
        figure.suptitle(title, fontsize=9)
    paths = _save(figure, out_base)
    summary = (f"{success.label} ({success.outcome}, peak |F| {success.force.max():.1f} N) against {failure.label} "
               f"({failure.outcome}, peak |F| {failure.force.max():.1f} N), aligned at first contact")
    return Drawn("contact", paths, summary, {"success_peak": success.force.max(), "failure_peak": failure.force.max()})


# ----------------------------------------------------------------------------------- visual-validation panel


class VisualRow(NamedTuple):
    label: str
    times_s: tuple  # (start, middle, final) capture times
    overview: np.ndarray  # (3, H, W, 3) uint8
    wrist: np.ndarray  # (3, H, W, 3) uint8


def frame_ticks(done_sample: int, num_ticks: int, period: int) -> tuple[int, int, int]:
    """(start, middle, final) tick indices: tick 0, the tick nearest half the trial, and the first tick at or
    after the sample that ended it (clipped to the last tick)."""
    final = min(num_ticks - 1, -(-(done_sample + 1) // period))
    middle = min(final, int(round((done_sample + 1) / 2 / period)))
    return 0, middle, final


def draw_visual_validation(rows: list[VisualRow], out_base, *, title: str = "") -> Drawn:
    """A grid: one row per rollout, columns start / middle / final for the overview then the wrist camera."""
    if not rows:
        raise ValueError("draw_visual_validation needs at least one rollout row")
    figure = _new_figure(10.5, 1.9 * len(rows) + 0.6)
    grid = figure.subplots(len(rows), 6, squeeze=False)
    names = ("start", "middle", "final")
    for r, row in enumerate(rows):
        for c in range(6):
            view, index = ("overview", c) if c < 3 else ("wrist", c - 3)
            image = getattr(row, view)[index]
            ax = grid[r, c]
            ax.imshow(image, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{view} {names[index]}", fontsize=8)
            ax.text(0.02, 0.03, f"t={row.times_s[index]:.2f} s", transform=ax.transAxes, color="white", fontsize=6)
        grid[r, 0].set_ylabel(row.label, fontsize=7)
    if title:
        figure.suptitle(title, fontsize=9)
    paths = _save(figure, out_base)
    return Drawn("visual", paths, f"{len(rows)} rollouts x (start, middle, final) x (overview, wrist)",
                 {"mean_rgb": float(np.mean([np.mean(r.overview) for r in rows]))})


def visual_rollouts(folder, *, size: int = 64, family: str = VISUAL_FAMILY,
                    controller: str = VISUAL_CONTROLLER) -> tuple[list[VisualRow], str]:
    """Rows for the panel: for each difficulty, the first `family` instance of the stored sweep, rolled out
    under `controller` with the camera at its rate in the scan; (rows, a note on how they ran)."""
    import jax
    import jax.numpy as jnp

    from envs.insertion import Failure
    from experiments.controllers import (compiled_batch, difficulty_of, family_of, settings_from_manifest, trial_keys,
                                         trial_tasks)
    from experiments.sweep import read_manifest
    from experiments.view_trial import SweepTrial, check_same_code

    folder = Path(folder)
    manifest = read_manifest(folder)
    check_same_code(SweepTrial(folder, manifest, manifest["controllers"][0], 0, 0))
    settings = settings_from_manifest(manifest)
    if controller not in settings.controllers:
        raise ValueError(f"the sweep did not run {controller!r}")
    instances = []
    for difficulty in DIFFICULTY_ORDER:
        found = [i for i in range(settings.trials) if family_of(i) == family and difficulty_of(i) == difficulty]
        if not found:
            raise ValueError(f"the sweep's {settings.trials} trials hold no {family} instance at {difficulty}")
        instances.append(found[0])
    tasks = trial_tasks(settings.seed, settings.trials, settings.env_config.scene)
    params = jax.tree.map(lambda leaf: jnp.asarray(leaf[np.asarray(instances)]), tasks)
    keys = trial_keys(settings.seed, instances)
    # the controller alone (its outcomes alone equal those inside the sweep's switch: tests): the panel's camera
    # size is not the one a camera-reading member of the switch (the learned model) was trained on
    index = jnp.zeros(len(instances), jnp.int32)
    _, switch, _ = compiled_batch((controller,), settings.env_config, False)
    frames, times, done, outcome, period = _camera_batch(settings.env_config, switch, params, keys, index, size)
    rows = []
    for row, instance in enumerate(instances):
        ticks = frame_ticks(int(done[row]), frames["overview"].shape[1], period)
        result = "success" if outcome["success"][row] else Failure(int(outcome["failure"][row])).name.lower()
        label = f"{difficulty_of(instance)}: {family} #{instance}\n{controller}, {result}"
        rows.append(VisualRow(label, tuple(float(times[row, t]) for t in ticks),
                              frames["overview"][row, list(ticks)], frames["wrist"][row, list(ticks)]))
    note = (f"instances {instances} of {folder} (seed {settings.seed}), {controller} script, {size}x{size} JAX "
            f"ray-cast camera every {period} samples")
    return rows, note


def _camera_batch(env_config, switch, params, keys, index, size: int):
    """The rollouts with the camera in the scan (`EnvConfig.camera = RolloutCamera(size, size)`, 10 Hz) and
    `record_frames`: ({view: (B, ticks, H, W, 3) uint8}, capture times (B, ticks), the sample that ended
    each trial (B,), outcome fields, camera period in samples)."""
    import jax

    from envs.camera import RolloutCamera
    from envs.insertion import InsertionEnv
    from envs.rollout import make_batch_rollout

    env = InsertionEnv(dataclasses.replace(env_config, camera=RolloutCamera(width=size, height=size)))
    rollout = make_batch_rollout(env, switch, record=True, record_frames=True)
    outcome, records, ticks = jax.device_get(rollout(params, keys, index))
    frames = {view: np.asarray(getattr(ticks.frames, view).rgb) for view in ("overview", "wrist")}
    ended = np.asarray(records.done, bool)
    done = np.where(ended.any(axis=1), np.argmax(ended, axis=1), ended.shape[1] - 1)
    return frames, np.asarray(ticks.frames_time_s), done, outcome._asdict(), env.camera_period_samples


# ------------------------------------------------------------------------------------------------- draw all


def _controllers_folder(out: Path) -> Path:
    from experiments.cli import CONTROLLER_SWEEP

    return Path(out) / CONTROLLER_SWEEP


def draw_all(out, figures_dir=None, *, only=FIGURE_NAMES, camera_size: int = 64, log=print) -> list:
    """Every figure in `only` whose inputs exist under `out`: a list of `Drawn` and `Skipped`."""
    out = Path(out)
    figures_dir = out / FIGURES_DIR if figures_dir is None else Path(figures_dir)
    unknown = [name for name in only if name not in FIGURE_NAMES]
    if unknown:
        raise ValueError(f"unknown figures {unknown}; choose from {', '.join(FIGURE_NAMES)}")
    results = []
    if "heatmap" in only:
        cells_path = out / CELLS_CSV
        if not cells_path.is_file():
            results.append(Skipped("heatmap", f"{cells_path} does not exist (run `paco run table2` first)"))
        else:
            results.append(draw_heatmap(read_cells(cells_path), figures_dir / "semantic_attribution_heatmap"))
        log(_line(results[-1]))
    sweep = _controllers_folder(out)
    needs_sweep = [name for name in ("shield", "contact", "visual") if name in only]
    if needs_sweep and not (sweep / "manifest.json").is_file():
        for name in needs_sweep:
            results.append(Skipped(name, f"{sweep} holds no controllers sweep (run `paco run controllers` first)"))
            log(_line(results[-1]))
        return results
    if "shield" in only or "contact" in only:
        results.extend(_sweep_figures(sweep, figures_dir, [n for n in ("shield", "contact") if n in only], log))
    if "visual" in only:
        try:
            rows, note = visual_rollouts(sweep, size=camera_size)
            results.append(draw_visual_validation(rows, figures_dir / "visual_validation", title=note))
        except (ValueError, FileNotFoundError) as error:
            results.append(Skipped("visual", str(error)))
        log(_line(results[-1]))
    return results


def _sweep_figures(sweep: Path, figures_dir: Path, names: list, log) -> list:
    from envs.insertion import Failure
    from envs.scene import MATERIALS
    from proposals import DISPLAY_NAMES

    pair, pair_error = None, None
    try:
        manifest, per = stored_outcomes(sweep)
        try:
            pair = select_contact_pair(per)
        except ValueError as error:
            pair_error = str(error)
        if pair is not None:
            instance = pair.instance
            log(f"rerunning the sweep chunk of instance {instance} ({pair.shielded} succeeded, {pair.unshielded} "
                "failed) with every sample recorded ...")
        else:
            finished = np.flatnonzero(next(iter(per.values()))["present"])
            if not finished.size:
                raise FileNotFoundError(f"the sweep in {str(sweep)!r} has no finished chunk yet")
            instance = int(finished[0])
            log(f"rerunning the sweep chunk of instance {instance} with every sample recorded ...")
        rerun = rerun_chunks(sweep, [instance])
    except (ValueError, FileNotFoundError) as error:
        return [_logged(log, Skipped(name, str(error))) for name in names]
    checked = f"{len(rerun.items)} rerun trials match the sweep's stored outcomes bit for bit"
    if rerun.differences:
        checked = (f"{len(rerun.differences)} of {len(rerun.items)} rerun trials differ from the sweep's stored "
                   "outcome (first: item " + ", ".join(f"{item}: {'; '.join(d)[:200]}" for item, d in
                                                        list(rerun.differences.items())[:1]) + ")")
    log(checked)
    results = []
    dt = rerun.env.config.control_dt_s
    if "shield" in names:
        try:
            rows = [(f"Table 1 (bottom): the shielded trials of the sweep chunk of instance {instance} (connector "
                     "contact)", shield_samples(rerun))]
            contract = stored_contract_settings(sweep.parent)
            if contract is None:
                log(f"shield: no {sweep.parent / CONTRACT_TABLE} (paco run contract): the Table 1 (top) row is left out")
            else:
                seed, sequences, steps = contract
                count = min(CONTRACT_SEQUENCES_DRAWN, sequences)
                log(f"shield: rerunning {count} of Table 1 (top)'s {sequences} dynamic sequences (seed {seed}) ...")
                rows.append((f"Table 1 (top), dynamic: sequences 0-{count - 1} of {sequences} x {steps} samples "
                             "(adversarial proposals, contact)",
                             contract_sequence_samples(seed, sequences, steps, count)))
            results.append(_logged(log, draw_shield_mechanism(rows, rerun.env.config.shield,
                                                              figures_dir / "shield_mechanism",
                                                              title_note=f"{sweep}: {checked}")))
        except ValueError as error:
            results.append(_logged(log, Skipped("shield", str(error))))
    if "contact" in names and pair is None:
        results.append(_logged(log, Skipped("contact", pair_error)))
    elif "contact" in names:
        try:
            rows = {(int(i), c): r for r, (i, c) in enumerate(zip(rerun.instances, rerun.controllers))}
            traces = []
            for name in (pair.shielded, pair.unshielded):
                row = rows[(pair.instance, name)]
                result = ("success" if rerun.outcome["success"][row]
                          else Failure(int(rerun.outcome["failure"][row])).name.lower())
                traces.append(contact_trace(rerun.records, row, DISPLAY_NAMES.get(name, name), result, dt))
            material = int(np.asarray(rerun.tasks.material)[pair.instance])
            from experiments.controllers import difficulty_of, family_of

            title = (f"instance {pair.instance} ({family_of(pair.instance)}, {difficulty_of(pair.instance)}, "
                     f"{MATERIALS[material].name}) of {sweep}")
            results.append(_logged(log, draw_contact_traces(*traces, figures_dir / "contact_traces",
                                                            force_limit=MATERIALS[material].force_limit_n,
                                                            title=title)))
        except ValueError as error:
            results.append(_logged(log, Skipped("contact", str(error))))
    return results


def stored_contract_settings(out: Path):
    """(seed, sequences, steps) of the Table 1 (top) dynamic table in `out`, from its provenance; None if absent."""
    import re

    path = Path(out) / CONTRACT_TABLE
    if not path.is_file():
        return None
    text = path.read_text()
    found = {}
    for name in ("seed", "sequences", "steps"):
        match = re.search(rf"^- {name}: `(\d+)`$", text, re.MULTILINE)
        if match is None:
            raise ValueError(f"{path}: its provenance has no {name}")
        found[name] = int(match.group(1))
    if found["sequences"] < 1:
        raise ValueError(f"{path}: it ran no dynamic sequences")
    return found["seed"], found["sequences"], found["steps"]


def _logged(log, result):
    log(_line(result))
    return result


def _line(result) -> str:
    if isinstance(result, Skipped):
        return f"skipped {result.name}: {result.reason}"
    return f"drew {result.name}: {result.summary}; wrote {', '.join(str(p) for p in result.paths)}"

