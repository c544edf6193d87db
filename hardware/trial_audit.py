"""Theorem 1 audited from a robot trial record, by the one auditor `paco_jax.audit` (numpy, no JAX).

Owns `record_config` (the shield config and supervisor a record was made with), `record_samples` (the
`paco_jax.audit.AuditSample`s of a record's rows) and `audit_record` (their `AuditCounts`, or None with the
reason where the record cannot be audited). `hardware.report` puts the counts in Table 4's Viol. and
Contract columns; the simulator's tables count the same checks (`envs.insertion`).

What the 250 Hz loop (`hardware.loop.control_sample`) records in row k, and how it maps onto the auditor's
sample k:

* `mass`, `damping`, `stiffness`: theta_k; row k-1's: theta_{k-1}. `tank_energy`, `beta`: E_k, beta_k;
  row k-1's tank: E_{k-1}.
* `admittance_offset`, `admittance_velocity`: x_k, v_k, the port's state the shield saw (the switching
  state); row k-1's: x_{k-1}, v_{k-1}, where the port's interval [k-1, k] began.
* `wrench`: the task-axes wrench of row k-1 is what the port integrated over [k-1, k] (zero where it was not
  finite: the port then holds); the interval exists only where row k-1's target was sent or superseded
  (`command_status` OK or RETRY: the loop kept the port's new state); a held sample leaves the port where it
  was, and row k is then audited without an interval.
* `loop_period_s`: dt_k, the measured length of [k-1, k], the dt the shield used at k (margin, damping
  credit). The port integrated [k-1, k] at k-1, before that length was known, with the period measured
  then (row k-1's `loop_period_s`; the nominal period for the first row): that is the sample's
  `port_dt_s`, so a tank credited for more dissipation than the port did shows in the storage check.
* applied: the governor did not stop (`governor_mode` != STOP) and dt_k is one the shield accepts
  (finite, in (0, stale_command_s]). Row 0 has no previous row and is not audited.

The shield supervisor claims Alg. 3's tank (with `enable_tank`); the energy-tank baseline's supervisor books
its own tank (bounds and Eq. 7 are audited, Alg. 3's booking is not).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from hardware.interfaces import CommandStatus
from hardware.recorder import Trial
from hardware.sources import METHODS
from paco_jax.audit import AuditCounts, AuditSample, AuditTolerances, audit_sample, count_violations, default_tolerances
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.types import Schedule

SUPERVISORS = ("shield", "energy_tank")
# The row fields the audit reads, with their shapes.
AUDIT_FIELDS = {"loop_period_s": [], "mass": [6], "damping": [6], "stiffness": [6], "tank_energy": [], "beta": [],
                "admittance_offset": [6], "admittance_velocity": [6], "wrench": [6], "governor_mode": [],
                "command_status": []}
_INTEGRATED = (int(CommandStatus.OK), int(CommandStatus.RETRY))


def record_config(trial: Trial) -> Tuple[Optional[ShieldConfig], Optional[str], str]:
    """(the shield config, the supervisor, "") the record was made with, or (None, None, why not)."""
    fields = trial.header.get("config")
    if not isinstance(fields, dict):
        return None, None, "no shield config in its header"
    try:
        config = ShieldConfig(**fields)
    except (TypeError, ValueError) as error:
        return None, None, f"its header's shield config is not valid: {error}"
    supervisor = trial.header.get("supervisor")
    if supervisor is None:  # records written before the header named it: the method registry that ran it
        known = {m.record_name: m.supervisor for m in METHODS.values()}
        supervisor = known.get(trial.header.get("method"))
    if supervisor not in SUPERVISORS:
        return None, None, f"its supervisor {supervisor!r} is not one of {SUPERVISORS}"
    schema = {name: shape for name, shape, *_ in trial.header["schema"]}
    missing = sorted(name for name, shape in AUDIT_FIELDS.items() if schema.get(name) != shape)
    if missing:
        return None, None, f"its schema lacks the fields {missing}"
    return config, supervisor, ""


def record_samples(trial: Trial, config: ShieldConfig, supervisor: str) -> AuditSample:
    """The auditor's samples of a record's rows (see the module docstring), float64, one per row."""
    rows = trial.samples
    n = trial.num_samples
    f64 = lambda name: np.asarray(rows[name], np.float64)  # noqa: E731
    previous = lambda values: np.concatenate([values[:1], values[:-1]])  # noqa: E731 (row 0: itself, unaudited)
    theta = Schedule(f64("mass"), f64("damping"), f64("stiffness"))
    period = f64("loop_period_s")
    dt = np.where(np.isfinite(period), period, config.dt_s)
    dt[0] = config.dt_s  # the loop's first sample uses the nominal period
    port_dt = previous(dt)
    wrench = f64("wrench")
    position, velocity = f64("admittance_offset"), f64("admittance_velocity")
    integrated = (np.all(np.isfinite(wrench), axis=-1) & np.all(np.isfinite(position), axis=-1)
                  & np.all(np.isfinite(velocity), axis=-1))
    force = np.where(integrated[:, None], wrench, 0.0)
    first = np.arange(n) == 0
    sent = np.isin(np.asarray(rows["command_status"]), _INTEGRATED)
    has_interval = ~first & previous(sent)
    dt_ok = np.isfinite(dt) & (dt > 0) & (dt <= config.stale_command_s)
    applied = ~first & (np.asarray(rows["governor_mode"]) != int(GovernorMode.STOP)) & dt_ok
    return AuditSample(
        theta_prev=Schedule(*(previous(part) for part in theta)), theta=theta, tank_prev=previous(f64("tank_energy")),
        tank=f64("tank_energy"), beta=f64("beta"), dt_s=dt, position_prev=previous(position),
        velocity_prev=previous(velocity), position=position, velocity=velocity, force=previous(force),
        has_interval=has_interval, applied=applied,
        shield_tank=np.full(n, supervisor == "shield" and config.enable_tank), port_dt_s=port_dt)


def audit_record(trial: Trial, tolerances: Optional[AuditTolerances] = None) -> Tuple[Optional[AuditCounts], str]:
    """(per-check counts of the record's audited rows, "") or (None, why it cannot be audited).

    `tolerances` default to `paco_jax.audit.default_tolerances(float64)` (the loop computes in float64).
    """
    config, supervisor, why = record_config(trial)
    if config is None:
        return None, why
    if trial.num_samples == 0:
        return None, "it has no rows"
    samples = record_samples(trial, config, supervisor)
    tolerances = default_tolerances(np.float64) if tolerances is None else tolerances
    counts = count_violations(audit_sample(config, samples, tolerances), samples)
    return AuditCounts(*(int(value) for value in counts)), ""


def violation_rows(trial: Trial, check: str = "contract") -> np.ndarray:
    """The row indices of a record whose audit flags `check` (an `AuditResult` field); empty if unauditable."""
    config, supervisor, _ = record_config(trial)
    if config is None or trial.num_samples == 0:
        return np.zeros(0, int)
    samples = record_samples(trial, config, supervisor)
    return np.flatnonzero(getattr(audit_sample(config, samples, default_tolerances(np.float64)), check))

