"""Table 4 (the real-robot connector study) from a folder of trial records.

Owns the per-method summary of recorded trials (`MethodSummary`), the paired lateral-error reduction of
the reference method against each baseline (`PairedReduction`), the table built from them
(`build_table4`, a `paco_jax.reporting.Table`), its files (`format_table4`: CSV, Markdown, LaTeX) and the
report command (`python -m hardware.report FOLDER`). It reads only what `hardware.recorder` writes and
imports no JAX.

Definitions (paper, Sec. Real-Robot Connector Insertion and Table "Balanced real-robot connector
insertion results"):

* Task succ.: the trial's outcome `task_success` (insertion depth reached, lateral error inside
  tolerance, no safety termination), as k/n with a Wilson 95% interval. Phys. succ.: `physical_success`
  (contact reached and held, the "Contact" column of the paper's brief table).
* Lat. err. and Depth: the outcome's final lateral error and insertion depth, mean +- sample sd, in mm.
* Proposal update: accepted proposals (`accepted`, the gate passed a proposal received that sample) per second
  of recorded trial, pooled over the method's trials (sum of accepted / sum of trial durations, a duration
  being last minus first finite `time_s`); also as a mean count per trial.
* Hard/soft viol.: samples whose governor event mask has a HARD_FORCE/HARD_TORQUE or a
  SOFT_FORCE/SOFT_TORQUE bit.
* Viol. / Contract: Theorem 1 audited from the records by the one auditor (`hardware.trial_audit`, which
  runs `paco_jax.audit` in numpy): samples breaking the parameter box or the Eq. 3 margin (Viol., as in the
  simulated tables) / any conclusion of Theorem 1 (Contract), of the audited samples. A record that cannot be
  audited (no shield config in its header) is named in the notes; the row then counts its audited records
  only ("-" where none is).
* Proposal accept: accepted / present proposals. Guarded recovery: samples whose candidate is RECOVERY or
  GOVERNOR / all samples.
* Paired reduction: over trials with the same header `pair_id`, baseline final lateral error minus the
  reference method's, in mm: mean with a Student-t 95% interval, and in how many pairs the reference was
  lower.

Cut trials (no footer: the recorder did not close) have no outcome. They are counted in the `Cut`
column, named in the notes, and left out of the outcome columns and of the pairs (which are then counted
as skipped); their samples still count in every sample column, so a violation in a cut trial is never
hidden.

Remote trials (header `proposal_service.transport == "remote"`: the proposals came from `paco serve proposal`
over the network, `hardware.remote_service`) get their own row, the method's label + " (remote)", after the
in-process one, paired by pair id like any other row; a note names the server and sums the link's counters.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from hardware.recorder import OUTCOME_FLAGS, OUTCOME_MEASURES, Trial, read_trial
from hardware.trial_audit import audit_record
from paco_jax.config import CandidateKind, GovernorEvent
from paco_jax.reporting import Table, git_revision, rate_with_interval, write_table

TRIAL_SUFFIX = ".trial"
# The paper's row order (nonsemantic, energy tank, PaCo-VLA); the oracle script stands where the paper's PaCo-VLA
# row is until a learned model's records exist ("paco-vla"); others follow, sorted.
METHOD_ORDER = ("nonsemantic_shield", "energy_tank", "oracle", "paco-vla")
METHOD_LABELS = {"nonsemantic_shield": "Nonsemantic shielded controller", "energy_tank": "Energy-tank baseline",
                 "oracle": "Oracle script (privileged)", "paco-vla": "PaCo-VLA"}
REFERENCE_METHOD = "oracle"
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "experiments" / "results"

_HARD = int(GovernorEvent.HARD_FORCE | GovernorEvent.HARD_TORQUE)
_SOFT = int(GovernorEvent.SOFT_FORCE | GovernorEvent.SOFT_TORQUE)
_GUARDED = (int(CandidateKind.RECOVERY), int(CandidateKind.GOVERNOR))
CONTRACT_CHECKS = ("nonfinite", "box", "margin", "tank_bounds", "beta", "alg3", "eq7", "residual", "storage")
# The sample fields the report reads, with the shape it needs.
_NEEDED_FIELDS = {"time_s": [], "accepted": [], "proposal_present": [], "candidate": [], "governor_events": [],
                  "deadline_overrun": []}


@dataclasses.dataclass(frozen=True)
class MethodSummary:
    method: str
    trials: int  # every record of the method, cut or not
    complete: int  # with an outcome
    cut_files: tuple  # names of the cut records
    task_successes: int  # of `complete`
    physical_successes: int  # of `complete`
    lateral_error_mean_mm: float  # over complete trials; NaN without any
    lateral_error_sd_mm: float  # sample sd (ddof 1); NaN below 2 trials
    depth_mean_mm: float
    samples: int  # rows over all trials, cut ones included
    duration_s: float  # summed trial durations
    proposals_accepted: int
    proposals_present: int
    proposal_update_rate_hz: float  # proposals_accepted / duration_s
    proposal_updates_per_trial: float  # proposals_accepted / trials
    proposal_accept_fraction: float  # proposals_accepted / proposals_present; NaN without proposals
    guarded_recovery_fraction: float  # RECOVERY or GOVERNOR candidates / samples
    hard_violation_samples: int
    soft_violation_samples: int
    deadline_overruns: int
    nonfinite_rows: int
    discarded_bytes: int
    audited_samples: int = 0  # rows audited for Theorem 1 (`hardware.trial_audit`), over the auditable records
    passivity_violation_samples: int = 0  # of them, breaking the box or the Eq. 3 margin (Viol.)
    contract_violation_samples: int = 0  # of them, breaking any conclusion of Theorem 1 (Contract)
    contract_checks: tuple = ()  # (check, samples) for every check that flagged a sample
    unaudited: tuple = ()  # (record name, why it could not be audited)

    @property
    def cut(self) -> int:
        return len(self.cut_files)


@dataclasses.dataclass(frozen=True)
class PairedReduction:
    reference: str
    baseline: str
    pairs: int  # pair ids with a complete trial of both methods
    reference_lower: int  # pairs where the reference's final lateral error is strictly lower
    mean_reduction_mm: float  # mean of (baseline - reference) final lateral error
    ci_low_mm: float  # Student-t 95% interval of the mean; NaN below 2 pairs
    ci_high_mm: float
    skipped_cut: int  # pair ids present in both methods where one of the two trials is cut


# --- loading ---------------------------------------------------------------------------------------------

def load_trials(folder) -> list:
    """Every `*.trial` record under `folder` (recursively), read with `read_trial`.

    Raises FileNotFoundError / NotADirectoryError for a bad folder, and ValueError naming the path when
    there are no records, a record lacks a method, its schema differs from the first record's or lacks a
    field the report reads, or a complete record's outcome lacks a key."""
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"{folder}: no such folder of trial records")
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder}: not a folder of trial records")
    paths = sorted(folder.rglob(f"*{TRIAL_SUFFIX}"))
    if not paths:
        raise ValueError(f"{folder}: no trial records (*{TRIAL_SUFFIX}) in it")
    trials = [read_trial(path) for path in paths]
    first = trials[0]
    for trial in trials:
        _check_trial(trial, first)
    return trials


def _check_trial(trial: Trial, first: Trial):
    if not (isinstance(trial.header.get("method"), str) and trial.header["method"]):
        raise ValueError(f"{trial.path}: header has no method")
    if trial.header["schema"] != first.header["schema"]:
        ours = {name: rest for name, *rest in trial.header["schema"]}
        theirs = {name: rest for name, *rest in first.header["schema"]}
        differing = sorted(name for name in set(ours) | set(theirs) if ours.get(name) != theirs.get(name))
        raise ValueError(f"{trial.path}: sample schema differs from {first.path} in fields {differing or '(order)'}")
    schema = {name: shape for name, shape, *_ in trial.header["schema"]}
    for name, shape in _NEEDED_FIELDS.items():
        if schema.get(name) != shape:
            raise ValueError(f"{trial.path}: schema field {name!r} missing or not of shape {tuple(shape)}")
    if trial.outcome is not None:
        for key in OUTCOME_FLAGS + OUTCOME_MEASURES:
            if key not in trial.outcome:
                raise ValueError(f"{trial.path}: outcome has no {key!r}")


# --- statistics ------------------------------------------------------------------------------------------

def _mean_sd(values) -> tuple:
    values = np.asarray(values, dtype=np.float64)
    mean = float(values.mean()) if len(values) else math.nan
    sd = float(values.std(ddof=1)) if len(values) >= 2 else math.nan
    return mean, sd


def _duration_s(time_s: np.ndarray) -> float:
    finite = time_s[np.isfinite(time_s)]
    return float(finite.max() - finite.min()) if len(finite) else 0.0


def _ratio(numerator, denominator) -> float:
    return numerator / denominator if denominator else math.nan


def summarise_method(method: str, trials: Sequence[Trial]) -> MethodSummary:
    """The Table 4 row of one method's trials (see the module docstring for each definition)."""
    complete = [trial for trial in trials if not trial.cut]
    errors_mm = [1e3 * trial.outcome["final_lateral_error_m"] for trial in complete]
    depths_mm = [1e3 * trial.outcome["final_depth_m"] for trial in complete]
    error_mean, error_sd = _mean_sd(errors_mm)
    depth_mean, _ = _mean_sd(depths_mm)
    samples = sum(trial.num_samples for trial in trials)
    duration = sum(_duration_s(trial.samples["time_s"]) for trial in trials)
    accepted = sum(int(np.count_nonzero(trial.samples["accepted"])) for trial in trials)
    present = sum(int(np.count_nonzero(trial.samples["proposal_present"])) for trial in trials)
    guarded = sum(int(np.count_nonzero(np.isin(trial.samples["candidate"], _GUARDED))) for trial in trials)
    events = [trial.samples["governor_events"] for trial in trials]
    audits = [(trial, *audit_record(trial)) for trial in trials]
    counted = [counts for _, counts, _ in audits if counts is not None]
    checks = {name: sum(getattr(c, name) for c in counted) for name in CONTRACT_CHECKS}
    return MethodSummary(
        method=method, trials=len(trials), complete=len(complete),
        cut_files=tuple(trial.path.name for trial in trials if trial.cut),
        task_successes=sum(bool(trial.outcome["task_success"]) for trial in complete),
        physical_successes=sum(bool(trial.outcome["physical_success"]) for trial in complete),
        lateral_error_mean_mm=error_mean, lateral_error_sd_mm=error_sd, depth_mean_mm=depth_mean,
        samples=samples, duration_s=duration, proposals_accepted=accepted, proposals_present=present,
        proposal_update_rate_hz=_ratio(accepted, duration), proposal_updates_per_trial=_ratio(accepted, len(trials)),
        proposal_accept_fraction=_ratio(accepted, present), guarded_recovery_fraction=_ratio(guarded, samples),
        hard_violation_samples=sum(int(np.count_nonzero(e & _HARD)) for e in events),
        soft_violation_samples=sum(int(np.count_nonzero(e & _SOFT)) for e in events),
        deadline_overruns=sum(int(np.count_nonzero(trial.samples["deadline_overrun"])) for trial in trials),
        nonfinite_rows=sum(int(np.count_nonzero(trial.samples["nonfinite_mask"])) for trial in trials),
        discarded_bytes=sum(trial.discarded_bytes for trial in trials),
        audited_samples=sum(c.audited for c in counted), passivity_violation_samples=sum(c.viol for c in counted),
        contract_violation_samples=sum(c.contract for c in counted),
        contract_checks=tuple((name, n) for name, n in checks.items() if n),
        unaudited=tuple((trial.path.name, why) for trial, counts, why in audits if counts is None),
    )


REMOTE_SUFFIX = " (remote)"  # the row of a method whose proposals came from a proposal server over the network


def row_key(trial: Trial) -> str:
    """The Table 4 row a record belongs to: its method, plus `REMOTE_SUFFIX` when its header says its
    proposals came from a proposal server (`proposal_service.transport == "remote"`, hardware.remote_service)."""
    service = trial.header.get("proposal_service")
    remote = isinstance(service, dict) and service.get("transport") == "remote"
    return trial.method + REMOTE_SUFFIX if remote else trial.method


def _base_method(key: str) -> str:
    return key[:-len(REMOTE_SUFFIX)] if key.endswith(REMOTE_SUFFIX) else key


def method_label(key: str) -> str:
    """A row key's label: the method's `METHOD_LABELS` entry, with its remote suffix kept."""
    base = _base_method(key)
    return METHOD_LABELS.get(base, base) + key[len(base):]


def group_by_method(trials: Sequence[Trial]) -> dict:
    """row key (`row_key`) -> its trials, methods in the paper's order first, then any others sorted; a
    method's remote row follows its in-process one."""
    def order(key):
        base = _base_method(key)
        return (METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER), base, key != base)

    keys = sorted({row_key(trial) for trial in trials}, key=order)
    return {key: [trial for trial in trials if row_key(trial) == key] for key in keys}


LINK_NOTE_COUNTERS = ("connects", "disconnects", "reconnect_attempts", "timeouts", "replies", "garbage_replies",
                      "nonfinite_replies", "oversized_replies", "error_replies", "unavailable", "unsendable")


def link_totals(trials: Sequence[Trial]) -> dict:
    """The remote proposal link's counters (`client_counters.link` of each complete trial's outcome) summed,
    the servers they name, and the link events (connected, lost, refused) counted by kind."""
    totals: dict = {}
    for trial in trials:
        link = ((trial.outcome or {}).get("client_counters") or {}).get("link") or {}
        for name, value in link.items():
            if isinstance(value, int) and not isinstance(value, bool):
                totals[name] = totals.get(name, 0) + value
    events: dict = {}
    for trial in trials:
        for event in trial.events:
            if event.kind.startswith("vla_"):
                events[event.kind] = events.get(event.kind, 0) + 1
    servers = sorted({f"{s.get('source')} at {s.get('url')}" for s in (t.header.get("proposal_service") for t in trials)
                      if isinstance(s, dict) and s.get("transport") == "remote"})
    return {"counters": totals, "events": events, "servers": servers}


def _by_pair_id(trials: Sequence[Trial]) -> dict:
    paired = {}
    for trial in trials:
        pair_id = trial.header.get("pair_id")
        if pair_id is None:
            continue
        if pair_id in paired:
            raise ValueError(f"{trial.path}: pair_id {pair_id!r} of method {trial.method!r} is also used by "
                             f"{paired[pair_id].path}")
        paired[pair_id] = trial
    return paired


def t_quantile_975(df: int) -> float:
    """The 97.5% quantile of Student's t with `df` degrees of freedom (bisection on the CDF)."""
    if not (isinstance(df, int) and df >= 1):
        raise ValueError(f"t_quantile_975: df must be an integer >= 1, got {df}")
    low, high = 0.0, 1000.0  # t_0.975 is 12.71 at df = 1 and falls with df
    for _ in range(200):
        middle = 0.5 * (low + high)
        if _t_cdf(middle, df) < 0.975:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def _t_cdf(t: float, df: int) -> float:
    """P(T <= t) for t >= 0: 1 - I_x(df/2, 1/2) / 2 with x = df / (df + t^2)."""
    x = df / (df + t * t)
    return 1.0 - 0.5 * _regularised_incomplete_beta(x, 0.5 * df, 0.5)


def _regularised_incomplete_beta(x: float, a: float, b: float) -> float:
    """I_x(a, b) by its continued fraction (modified Lentz), using the symmetry where it converges slowly."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _regularised_incomplete_beta(1.0 - x, b, a)
    log_front = a * math.log(x) + b * math.log1p(-x) - (math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b))
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    fraction = d
    for m in range(1, 500):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            fraction *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * fraction / a


def paired_reduction(reference: Sequence[Trial], baseline: Sequence[Trial]) -> PairedReduction:
    """Baseline minus reference final lateral error (mm) over trials matched by header `pair_id`."""
    ours, theirs = _by_pair_id(reference), _by_pair_id(baseline)
    shared = sorted(set(ours) & set(theirs), key=repr)
    complete = [pair_id for pair_id in shared if not ours[pair_id].cut and not theirs[pair_id].cut]
    reductions = np.array([1e3 * (theirs[p].outcome["final_lateral_error_m"] - ours[p].outcome["final_lateral_error_m"])
                           for p in complete], dtype=np.float64)
    mean, sd = _mean_sd(reductions)
    if len(reductions) >= 2:
        half = t_quantile_975(len(reductions) - 1) * sd / math.sqrt(len(reductions))
        low, high = mean - half, mean + half
    else:
        low = high = math.nan
    reference_method = reference[0].method if reference else REFERENCE_METHOD
    return PairedReduction(reference=reference_method, baseline=baseline[0].method if baseline else "",
                           pairs=len(reductions), reference_lower=int(np.count_nonzero(reductions > 0)),
                           mean_reduction_mm=mean, ci_low_mm=low, ci_high_mm=high,
                           skipped_cut=len(shared) - len(complete))


# --- the table -------------------------------------------------------------------------------------------

COLUMNS = ["Method", "Trials", "Cut", "Task succ.", "Phys. succ.", "Lat. err. (mm)", "Depth (mm)",
           "Proposal update (Hz)", "Proposal updates/trial", "Hard/soft viol. (samples)",
           "Viol. / Contract (samples audited)", "Proposal accept", "Guarded recovery",
           "Paired lat.-err. reduction (mm)"]


def _number(value: float, digits: int) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "n/a"


def _rate_cell(successes: int, trials: int) -> str:
    return f"{successes}/{trials} ({rate_with_interval(successes, trials)})" if trials else "0/0"


def _pair_cell(pair: Optional[PairedReduction], is_reference: bool) -> str:
    if is_reference:
        return "reference"
    if pair is None or pair.pairs == 0:
        return "no pairs" + (f" ({pair.skipped_cut} skipped: cut)" if pair and pair.skipped_cut else "")
    interval = (f" [{pair.ci_low_mm:.3f}, {pair.ci_high_mm:.3f}]" if math.isfinite(pair.ci_low_mm) else "")
    skipped = f", {pair.skipped_cut} skipped (cut)" if pair.skipped_cut else ""
    return (f"{pair.mean_reduction_mm:.3f}{interval}; lower in {pair.reference_lower}/{pair.pairs} pairs"
            f"{skipped}")


def _audit_cell(s: MethodSummary) -> str:
    if not s.audited_samples:
        return "-"
    return f"{s.passivity_violation_samples}/{s.contract_violation_samples} of {s.audited_samples}"


def table4_rows(summaries: Sequence[MethodSummary], pairs: dict, reference: str) -> list:
    """One row of cells per method, in `COLUMNS` order; `pairs` maps a baseline method to its reduction."""
    rows = []
    for s in summaries:
        rows.append([
            method_label(s.method), str(s.trials), str(s.cut),
            _rate_cell(s.task_successes, s.complete), _rate_cell(s.physical_successes, s.complete),
            f"{_number(s.lateral_error_mean_mm, 3)} ± {_number(s.lateral_error_sd_mm, 3)}",
            _number(s.depth_mean_mm, 3), _number(s.proposal_update_rate_hz, 1), _number(s.proposal_updates_per_trial, 1),
            f"{s.hard_violation_samples}/{s.soft_violation_samples}", _audit_cell(s), _number(s.proposal_accept_fraction, 3),
            _number(s.guarded_recovery_fraction, 3), _pair_cell(pairs.get(s.method), s.method == reference),
        ])
    return rows


def build_table4(folder, *, reference: str = REFERENCE_METHOD) -> Table:
    """Table 4 from the records under `folder`: one row per header `method` (two where some of its trials took
    their proposals from a proposal server: `row_key`), paired reductions of `reference` against every other
    row (the remote reference where the run has remote trials only; no pairs column values when `reference`
    has no trials), and a note per remote row with its server and the link's counters and events."""
    trials = load_trials(folder)
    groups = group_by_method(trials)
    if reference not in groups and reference + REMOTE_SUFFIX in groups:  # a run with remote proposals only
        reference = reference + REMOTE_SUFFIX
    summaries = [summarise_method(method, group) for method, group in groups.items()]
    pairs = ({method: paired_reduction(groups[reference], group) for method, group in groups.items()
              if method != reference} if reference in groups else {})
    notes = [f"{len(trials)} records under {folder}; outcome columns over complete trials, sample columns "
             f"over all (cut ones included)."]
    for s in summaries:
        if s.cut:
            notes.append(f"{method_label(s.method)}: {s.cut} cut (no outcome): "
                         f"{', '.join(s.cut_files)}.")
        if s.discarded_bytes or s.nonfinite_rows or s.deadline_overruns:
            notes.append(f"{method_label(s.method)}: {s.discarded_bytes} torn bytes discarded, "
                         f"{s.nonfinite_rows} rows with non-finite values, {s.deadline_overruns} deadline overruns.")
    for key, group in groups.items():
        if key.endswith(REMOTE_SUFFIX):
            link = link_totals(group)
            counts = link["counters"]
            notes.append(f"{method_label(key)}: proposals from {', '.join(link['servers'])}; link over complete trials: "
                         + ", ".join(f"{counts.get(n, 0)} {n.replace('_', ' ')}" for n in LINK_NOTE_COUNTERS)
                         + "; events " + (", ".join(f"{k} x{v}" for k, v in sorted(link["events"].items())) or "none")
                         + ".")
    for s in summaries:
        if s.unaudited:
            reasons = sorted({why for _, why in s.unaudited})
            notes.append(f"{method_label(s.method)}: {len(s.unaudited)} of {s.trials} records not audited for "
                         f"Theorem 1 ({'; '.join(reasons)}).")
        if s.contract_checks:
            notes.append(f"{method_label(s.method)}: Theorem 1 broken in "
                         + ", ".join(f"{n} samples ({name})" for name, n in s.contract_checks) + ".")
    notes.append("Viol. / Contract: samples breaking the box or the Eq. 3 margin / any conclusion of Theorem 1, "
                 "audited from the records by paco_jax.audit (hardware.trial_audit).")
    notes.append(f"Hard/soft force/torque threshold violations across all {len(trials)} trials: "
                 f"{sum(s.hard_violation_samples for s in summaries)}/{sum(s.soft_violation_samples for s in summaries)} "
                 f"samples.")
    if reference not in groups:
        notes.append(f"No trials of the reference method {reference!r}: no paired reductions.")
    trial_revisions = sorted({str(trial.header.get("git", "unknown")) for trial in trials})
    provenance = {"git": git_revision(), "trial_git": ", ".join(trial_revisions), "folder": str(folder),
                  "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
                  "utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    return Table(name="table4_real_robot", title="Table 4: real-robot connector insertion (recorded trials)",
                 columns=list(COLUMNS), rows=table4_rows(summaries, pairs, reference), provenance=provenance,
                 notes=notes)


def transfer_lines(folder, task: str) -> list:
    """The transfer run's lines, as the paper reports its EV charging-gun run ("PaCo-VLA succeeds in 8/15"):
    one per method that ran, named by the method that made the proposals (the oracle script is privileged:
    it read the task's truth), with the pairs' counts and why the others stopped."""
    trials = load_trials(folder)
    lines = [f"Transfer task {task} (twin, {len(trials)} records in {Path(folder).name}/):"]
    for key, group in group_by_method(trials).items():
        complete = [t for t in group if t.outcome is not None]
        wins = sum(bool(t.outcome["task_success"]) for t in complete)
        reasons: dict = {}
        for t in complete:
            if not t.outcome["task_success"]:
                reason = str(t.outcome["stop_reason"]).split(" (")[0].split(":")[0]
                reasons[reason] = reasons.get(reason, 0) + 1
        why = "; ".join(f"{r} {n}" for r, n in sorted(reasons.items()))
        cut = len(group) - len(complete)
        lines.append(f"- {method_label(key)} succeeds in {wins}/{len(group)} insertions"
                     + (f" ({cut} cut)" if cut else "") + (f"; the others: {why}" if why else ""))
    return lines


def format_table4(table: Table, out_dir) -> list:
    """Write the table as `<name>.csv`, `.md` and `.tex` into `out_dir`; return the paths."""
    return write_table(table, Path(out_dir))


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hardware.report", description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="folder of *.trial records (searched recursively)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    parser.add_argument("--reference", default=REFERENCE_METHOD, help="method the paired reductions are for")
    args = parser.parse_args(argv)
    table = build_table4(args.folder, reference=args.reference)
    print(table.markdown())
    for path in format_table4(table, args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
