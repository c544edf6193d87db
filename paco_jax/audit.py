"""Theorem 1 audited from what a runtime records: an independent check of the sampled-admittance contract.

Owns `AuditSample` (one control sample as any runtime can report it: schedules, tank, beta, dt and the port's
own states and integrated wrench), `PortRecord`, `AuditTolerances` with `default_tolerances`,
`AuditQuantities` with `audit_quantities` (everything the checks recompute), one public function per check
(`nonfinite_violated`, `box_violated`, `margin_violated`, `tank_bounds_violated`, `beta_violated`,
`alg3_violated`, `eq7_violated`, `residual_violated`, `storage_violated`), `audit_sample` (all of them, as
an `AuditResult`), `count_violations` (per-check counts as an `AuditCounts`), `samples_from_records`
(AuditSamples from a scanned `shield_step` + port sequence) and `array_namespace`.

Written from the paper alone (Eq. 3, Eq. 4, Alg. 3, Theorem 1 with Eq. 6 and Eq. 7), so that the shield never
checks itself: this module imports only numpy, `paco_jax.config` and `paco_jax.types`, and must never import the
shield, the admittance port or the energy helpers (`paco_jax.energy`). Nothing
the runtime reports about its own bookkeeping (its damping credit, tank charge, margin minimum, residual, storage
slack) is read; P_D, A_k, the margin, the tank update, every storage and the residual are recomputed here
from the applied schedules, the tank values and the port's states.

Timing convention (App. Runtime Contract Proof). theta_{k-1} is held over the interval [k-1, k] of length
dt_k; the port integrates that interval from (x_{k-1}, v_{k-1}) to (x_k, v_k) with the wrench it had at
k-1 (`AuditSample.force` is that wrench, named explicitly: pairing the wrench sampled at k with [k-1, k] is
wrong); the runtime then switches to theta_k at the sampled state (x_k, v_k). With

    V_j(M, K) = 1/2 v_j^T M v_j + 1/2 x_j^T K x_j,     P_D = dt_k v_k^T D_{k-1} v_k,
    A_k(theta, theta_{k-1}) = 1/2 sum_i [M_i - M_{k-1,i}]_+ v_bar_i^2 + 1/2 sum_i [K_i - K_{k-1,i}]_+ x_bar_i^2,
    x_bar = |x_k| + position_pad,  v_bar = |v_k| + velocity_pad      (the configured envelopes, A3),

a sample violates (True in `AuditResult`):

  nonfinite    a quantity the theorem needs is not finite (the schedules, E_{k-1}, E_k, dt, x_k, v_k, and
               where `has_interval` x_{k-1}, v_{k-1} and the force), or dt_k <= 0;
  box          theta_k outside Theta_box;
  margin       rho_i = 2 D_{k,i} - (M_{k,i} - M_{k-1,i}) / dt_k < 2 d_margin on some axis (Eq. 3);
  tank_bounds  E_k outside [E_min, E_max];
  beta         a reported beta outside [0, 1], or none (NaN) from a runtime that claims Alg. 3's tank;
  alg3         (only where `shield_tank`) E_k != min(E_max, E_{k-1} + P_D) - alpha A_k(theta_k, theta_{k-1}),
               or beta < 1 while the tank is not exhausted (E_k > E_min). The positive parts of A scale
               with beta, so A_k(theta_k, theta_{k-1}) = beta A_k(theta_pass, theta_{k-1}): Alg. 3's booking
               is recomputed from the applied schedule without knowing theta_pass;
  eq7          V_k(theta_k) - V_k(theta_{k-1}) + E_k - E_{k-1} > P_D (Eq. 7);
  residual     (only where `has_interval`) eps_k = V_k(theta_{k-1}) - V_{k-1}(theta_{k-1}) - F^T v_k dt_k + P_D
               > 0, the port's own fixed-parameter residual (Eq. 6): A4 says the port is passive with
               theta_{k-1} held;
  storage      (only where `has_interval`) S_k - S_{k-1} > F^T v_k dt_k, S = V(theta) + E (Theorem 1's
               storage inequality with eps_num = 0: what eq7 and residual give together);
  viol         box or margin: the paper's "Viol." (Table 1);
  contract     any conclusion of Theorem 1 broken: nonfinite, box, margin, tank_bounds, beta, eq7, residual,
               storage, and alg3 where `shield_tank`.

Every check is made only on `applied` samples (non-terminated samples that produced an applied schedule,
Theorem 1's scope). Each inequality holds to an explicit tolerance (`AuditTolerances`) for the rounding of
the runtime's arithmetic and of its re-evaluation here; `default_tolerances` gives them per dtype.

A runtime whose port integrates [k-1, k] with a step h other than dt_k (the robot loop integrates with the
period it measured at k-1, before it knows the length of [k-1, k]) gives h as `port_dt_s`: the residual
and the supplied work then use h (the port's own integration: its damping took h v_k^T D_{k-1} v_k), while
the margin and Alg. 3's credit P_D keep dt_k (what the runtime booked). Where h != dt_k the two credits
differ by (dt_k - h) v_k^T D_{k-1} v_k, which the storage inequality then shows.

This is the one definition of the contract check: the environment's per-trial counts (`envs.insertion`,
Viol. and Contract of every simulated table), Table 1 (top) (`experiments.contract`, both parts) and the
robot's trial records (`hardware.report`, Table 4) all call `audit_sample`, each with explicit
tolerances.

Every function works on one sample and on any leading batch axes alike (per-axis quantities on the last
axis), in JAX (under `jit` and `vmap`) and in numpy alike (`array_namespace`: the robot's records are
audited without JAX, which this module never imports), in float32 and float64 (the dtype of the sample's
schedules). No Python control flow touches a traced value.
"""

from __future__ import annotations

import math
import numbers
import sys
from typing import NamedTuple, Optional

import numpy as np

from paco_jax.config import ShieldConfig
from paco_jax.types import Array, Schedule, ShieldState, Trace


class AuditSample(NamedTuple):
    """One control sample k, as any runtime can report it (shapes for one sample; batches add leading axes)."""

    theta_prev: Schedule  # theta_{k-1}, held over the interval [k-1, k]
    theta: Schedule  # theta_k, applied from k
    tank_prev: Array  # E_{k-1}
    tank: Array  # E_k
    beta: Array  # reported beta_k (NaN: the runtime has none)
    dt_s: Array  # Delta t_k, the length of [k-1, k]
    position_prev: Array  # (6,) x_{k-1}, the port's state where the interval began
    velocity_prev: Array  # (6,) v_{k-1}
    position: Array  # (6,) x_k, the port's state at the switch (where the interval ended)
    velocity: Array  # (6,) v_k
    force: Array  # (6,) the wrench the port integrated over [k-1, k] (sampled at k-1)
    has_interval: Array  # bool: x_{k-1}, v_{k-1} and force describe a real integrated interval
    applied: Array  # bool: a non-terminated sample that produced an applied schedule
    shield_tank: Array  # bool: the runtime claims Alg. 3's tank (E_k and beta are then recomputed and compared)
    port_dt_s: Optional[Array] = None  # the step the port integrated [k-1, k] with; None: dt_s (see below)


class PortRecord(NamedTuple):
    """What the admittance port did over [k-1, k], from the port's own records (not the shield's)."""

    position_prev: Array  # (6,) x_{k-1}
    velocity_prev: Array  # (6,) v_{k-1}
    position: Array  # (6,) x_k
    velocity: Array  # (6,) v_k
    force: Array  # (6,) the wrench it integrated (zero where it held for a non-finite one)
    integrated: Array  # bool: the interval was integrated (False for the first sample of a run)
    dt_s: Optional[Array] = None  # the step it integrated with, where that is not the interval's dt_k


class AuditTolerances(NamedTuple):
    """How far each inequality may miss, for rounding only. All are >= 0; all 0 demands exact arithmetic.

    box_rel      theta in [lo - box_rel |lo|, hi + box_rel |hi|];
    margin_rel   rho_i >= 2 d_margin - margin_rel (2 |D_i| + |M_i - M_{k-1,i}| / dt), the size of the
                 margin's own terms (an evaluation in another order may round differently);
    tank_abs     E_k in [E_min - tank_abs, E_max + tank_abs] (J);
    beta_abs     beta in [-beta_abs, 1 + beta_abs];
    energy_rel   every energy balance (alg3, eq7, residual, storage) to energy_rel times the sum of the
                 magnitudes of its terms (`AuditQuantities.*_scale`), plus
    energy_abs   an absolute floor (J).
    """

    box_rel: float = 0.0
    margin_rel: float = 0.0
    tank_abs: float = 0.0
    beta_abs: float = 0.0
    energy_rel: float = 0.0
    energy_abs: float = 0.0


def default_tolerances(dtype) -> AuditTolerances:
    """The defaults for samples in `dtype` (eps = its machine epsilon: 1.19e-7 float32, 2.22e-16 float64).

    Boxes, tank bounds and beta are exact: a runtime clips into them in its working dtype, and a comparison
    does not round. The margin gets 4 eps of its terms: a runtime that guarantees it as it evaluates it may
    evaluate 2 D - dM/dt with another rounding (an FMA, a reciprocal) than this module. Energy balances get
    16 eps of the sum of their terms' magnitudes: each is a difference of sums of up to 12 rounded products
    (V), of a tank level rounded at every sample, of a backward-Euler step rounded in its division and its
    position update, and of A re-evaluated from theta_k = theta_{k-1} + beta (theta_pass - theta_{k-1}),
    whose positive parts lose about one ulp of theta_{k-1}. Over the dynamic sequences of
    `experiments/dynamic_contract.py` the worst seen was 1 eps (Alg. 3's booking) in both dtypes, so 16 eps
    leaves a factor 16; in float32 it is 1.9e-6 of the terms (4e-5 J at a 20 J tank), in float64 3.6e-15. The
    negative controls of `tests/test_audit.py` break each balance by 10^-4 J and more.
    """
    eps = float(np.finfo(np.dtype(dtype)).eps)
    return AuditTolerances(box_rel=0.0, margin_rel=4 * eps, tank_abs=0.0, beta_abs=0.0, energy_rel=16 * eps,
                           energy_abs=0.0)


class AuditQuantities(NamedTuple):
    """Everything the checks recompute for one sample (per sample unless marked (6,))."""

    margin: Array  # (6,) rho_i = 2 D_{k,i} - (M_{k,i} - M_{k-1,i}) / dt_k
    margin_scale: Array  # (6,) 2 |D_{k,i}| + |M_{k,i} - M_{k-1,i}| / dt_k
    damping_credit: Array  # P_D = dt_k v_k^T D_{k-1} v_k
    charge: Array  # A_k(theta_k, theta_{k-1}) at the envelopes
    tank_pre: Array  # E_k^- = min(E_max, E_{k-1} + P_D)
    tank_expected: Array  # E_k^- - alpha A_k(theta_k, theta_{k-1}): Alg. 3's E_k
    alg3_scale: Array  # |E_{k-1}| + P_D + alpha (A + 1/2 sum (M_k + M_{k-1}) v_bar^2 + (K_k + K_{k-1}) x_bar^2)
    switch_storage: Array  # V_k(theta_k) - V_k(theta_{k-1})
    eq7_excess: Array  # V_k(theta_k) - V_k(theta_{k-1}) + E_k - E_{k-1} - P_D (<= 0 by Eq. 7)
    eq7_scale: Array  # V_k(theta_k) + V_k(theta_{k-1}) + |E_k| + |E_{k-1}| + P_D
    supplied_work: Array  # F^T v_k dt_k (0 without an interval)
    residual: Array  # eps_k of Eq. 6 for the port's interval (0 without an interval)
    residual_scale: Array  # V_k(theta_{k-1}) + V_{k-1}(theta_{k-1}) + dt_k sum |F_i v_k,i| + P_D
    storage_excess: Array  # S_k - S_{k-1} - F^T v_k dt_k (0 without an interval)
    storage_scale: Array  # eq7_scale + residual_scale: the storage inequality is their sum


class AuditResult(NamedTuple):
    """True where the sample violates that conclusion (see the module docstring); False where not audited."""

    nonfinite: Array
    box: Array
    margin: Array
    tank_bounds: Array
    beta: Array
    alg3: Array
    eq7: Array
    residual: Array
    storage: Array
    viol: Array
    contract: Array


class AuditCounts(NamedTuple):
    """Per-check violation counts over a batch, with how many samples and intervals were audited."""

    audited: Array  # applied samples
    intervals: Array  # applied samples with an integrated interval (residual and storage audited)
    nonfinite: Array
    box: Array
    margin: Array
    tank_bounds: Array
    beta: Array
    alg3: Array
    eq7: Array
    residual: Array
    storage: Array
    viol: Array
    contract: Array


CHECKS = ("nonfinite", "box", "margin", "tank_bounds", "beta", "alg3", "eq7", "residual", "storage")


# ------------------------------------------------------------------------------------------ helpers

def array_namespace(sample: AuditSample):
    """`jax.numpy` where the sample's schedules are JAX arrays or tracers, else `numpy`.

    JAX is never imported here: where it is not loaded, nothing can be a JAX array, so the robot's records
    (`hardware.report`) are audited in numpy without it.
    """
    jax = sys.modules.get("jax")
    if jax is not None and isinstance(sample.theta.mass, jax.Array):
        return sys.modules["jax.numpy"]
    return np


def _dtype(sample: AuditSample):
    return array_namespace(sample).asarray(sample.theta.mass).dtype


def _const(xp, value, dtype):
    return xp.asarray(value, dtype)


def _all_finite(xp, value):
    return xp.all(xp.isfinite(value), axis=-1)


def _schedule_finite(xp, theta: Schedule):
    return _all_finite(xp, theta.mass) & _all_finite(xp, theta.damping) & _all_finite(xp, theta.stiffness)


def _stored(xp, mass, stiffness, position, velocity):
    """V(M, K) at (x, v): 1/2 v^T M v + 1/2 x^T K x, for diagonal M and K."""
    return 0.5 * xp.sum(mass * velocity**2, axis=-1) + 0.5 * xp.sum(stiffness * position**2, axis=-1)


def _interval(xp, sample: AuditSample):
    """x_{k-1}, v_{k-1}, F with zeros where there is no interval (so garbage there cannot leak)."""
    has = xp.asarray(sample.has_interval)[..., None]
    return (xp.where(has, sample.position_prev, 0), xp.where(has, sample.velocity_prev, 0),
            xp.where(has, sample.force, 0))


def _within(xp, excess, scale, tolerances: AuditTolerances, dtype):
    """excess <= energy_rel * scale + energy_abs (False for NaN)."""
    return excess <= _const(xp, tolerances.energy_rel, dtype) * scale + _const(xp, tolerances.energy_abs, dtype)


# --------------------------------------------------------------------------------------- quantities

def audit_quantities(config: ShieldConfig, sample: AuditSample) -> AuditQuantities:
    """Recompute, from the sample alone, every quantity of Eq. 3, Eq. 4, Alg. 3, Eq. 6 and Eq. 7."""
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    c = lambda v: _const(xp, v, dtype)  # noqa: E731
    theta, prev = sample.theta, sample.theta_prev
    dt = xp.asarray(sample.dt_s, dtype)
    step = dt if sample.port_dt_s is None else xp.asarray(sample.port_dt_s, dtype)  # the port's own step
    dt_axis = dt[..., None]
    x, v = sample.position, sample.velocity
    mass_change = theta.mass - prev.mass
    rho = 2 * theta.damping - mass_change / dt_axis
    rho_scale = 2 * xp.abs(theta.damping) + xp.abs(mass_change) / dt_axis

    dissipated = xp.sum(prev.damping * v**2, axis=-1)  # v_k^T D_{k-1} v_k
    credit = dt * dissipated
    x_bar = xp.abs(x) + c(config.position_pad)
    v_bar = xp.abs(v) + c(config.velocity_pad)
    charge = (0.5 * xp.sum(xp.maximum(mass_change, 0) * v_bar**2, axis=-1)
              + 0.5 * xp.sum(xp.maximum(theta.stiffness - prev.stiffness, 0) * x_bar**2, axis=-1))
    alpha = c(config.alpha)
    tank_prev, tank = xp.asarray(sample.tank_prev, dtype), xp.asarray(sample.tank, dtype)
    tank_pre = xp.minimum(c(config.tank_max), tank_prev + credit)
    tank_expected = tank_pre - alpha * charge
    envelope_storage = (0.5 * xp.sum((xp.abs(theta.mass) + xp.abs(prev.mass)) * v_bar**2, axis=-1)
                        + 0.5 * xp.sum((xp.abs(theta.stiffness) + xp.abs(prev.stiffness)) * x_bar**2, axis=-1))
    alg3_scale = xp.abs(tank_prev) + xp.abs(credit) + alpha * (xp.abs(charge) + envelope_storage)

    stored_new = _stored(xp, theta.mass, theta.stiffness, x, v)  # V_k(theta_k)
    stored_held = _stored(xp, prev.mass, prev.stiffness, x, v)  # V_k(theta_{k-1})
    switch = stored_new - stored_held
    eq7_excess = switch + tank - tank_prev - credit
    eq7_scale = (xp.abs(stored_new) + xp.abs(stored_held) + xp.abs(tank) + xp.abs(tank_prev)
                 + xp.abs(credit))

    x_prev, v_prev, force = _interval(xp, sample)
    has = xp.asarray(sample.has_interval)
    stored_start = _stored(xp, prev.mass, prev.stiffness, x_prev, v_prev)  # V_{k-1}(theta_{k-1})
    work = step * xp.sum(force * v, axis=-1)
    port_dissipation = step * dissipated  # what the port's damping took over its step
    residual = xp.where(has, stored_held - stored_start - work + port_dissipation, 0)
    residual_scale = (xp.abs(stored_held) + xp.abs(stored_start) + step * xp.sum(xp.abs(force * v), axis=-1)
                      + xp.abs(port_dissipation))
    storage_excess = xp.where(has, (stored_new + tank) - (stored_start + tank_prev) - work, 0)
    return AuditQuantities(
        margin=rho, margin_scale=rho_scale, damping_credit=credit, charge=charge, tank_pre=tank_pre,
        tank_expected=tank_expected, alg3_scale=alg3_scale, switch_storage=switch, eq7_excess=eq7_excess,
        eq7_scale=eq7_scale, supplied_work=xp.where(has, work, 0), residual=residual,
        residual_scale=residual_scale, storage_excess=storage_excess, storage_scale=eq7_scale + residual_scale)


# ----------------------------------------------------------------------------------------- the checks
# Each returns True where violated, before the `applied` / `has_interval` / `shield_tank` masks.
# Every inequality is written as "not ok" so that a NaN anywhere counts as a violation.

def nonfinite_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                       tolerances: AuditTolerances):
    """A quantity the theorem needs is not finite, or dt_k <= 0 (or the port's own step, where given)."""
    del config, quantities, tolerances
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    dt = xp.asarray(sample.dt_s, dtype)
    finite = (_schedule_finite(xp, sample.theta) & _schedule_finite(xp, sample.theta_prev)
              & xp.isfinite(xp.asarray(sample.tank, dtype)) & xp.isfinite(xp.asarray(sample.tank_prev, dtype))
              & xp.isfinite(dt) & (dt > 0) & _all_finite(xp, sample.position) & _all_finite(xp, sample.velocity))
    interval_finite = (_all_finite(xp, sample.position_prev) & _all_finite(xp, sample.velocity_prev)
                       & _all_finite(xp, sample.force))
    if sample.port_dt_s is not None:
        step = xp.asarray(sample.port_dt_s, dtype)
        interval_finite = interval_finite & xp.isfinite(step) & (step > 0)
    return ~(finite & (interval_finite | ~xp.asarray(sample.has_interval)))


def box_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                 tolerances: AuditTolerances):
    """theta_k outside Theta_box (A2, Theorem 1's first conclusion)."""
    del quantities
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    rel = _const(xp, tolerances.box_rel, dtype)

    def inside(values, low, high):
        low, high = _const(xp, low, dtype), _const(xp, high, dtype)
        return xp.all((values >= low - rel * xp.abs(low)) & (values <= high + rel * xp.abs(high)), axis=-1)

    theta = sample.theta
    return ~(inside(theta.mass, config.mass_min, config.mass_max)
             & inside(theta.damping, config.damping_min, config.damping_max)
             & inside(theta.stiffness, config.stiffness_min, config.stiffness_max))


def margin_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                    tolerances: AuditTolerances):
    """rho_i(theta_k; theta_{k-1}) < 2 d_margin on some axis (Eq. 3)."""
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    floor = (2 * _const(xp, config.d_margin, dtype)
             - _const(xp, tolerances.margin_rel, dtype) * quantities.margin_scale)
    return ~xp.all(quantities.margin >= floor, axis=-1)


def tank_bounds_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                         tolerances: AuditTolerances):
    """E_k outside [E_min, E_max] (the tank invariant)."""
    del quantities
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    tank, pad = xp.asarray(sample.tank, dtype), _const(xp, tolerances.tank_abs, dtype)
    return ~((tank >= _const(xp, config.tank_min, dtype) - pad) & (tank <= _const(xp, config.tank_max, dtype) + pad))


def beta_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                  tolerances: AuditTolerances):
    """A reported beta outside [0, 1]; none (NaN) from a runtime that claims Alg. 3's tank."""
    del config, quantities
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    beta, pad = xp.asarray(sample.beta, dtype), _const(xp, tolerances.beta_abs, dtype)
    missing = xp.isnan(beta)
    in_unit = (beta >= -pad) & (beta <= 1 + pad)
    return xp.where(missing, xp.asarray(sample.shield_tank), ~in_unit)


def alg3_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                  tolerances: AuditTolerances):
    """E_k is not Alg. 3's min(E_max, E_{k-1} + P_D) - alpha A_k(theta_k, theta_{k-1}), or beta < 1 with
    the tank not exhausted (for a runtime that claims Alg. 3; masked by `shield_tank` in `audit_sample`)."""
    xp = array_namespace(sample)
    dtype = _dtype(sample)
    tank = xp.asarray(sample.tank, dtype)
    error = xp.abs(tank - quantities.tank_expected)
    booked = _within(xp, error, quantities.alg3_scale, tolerances, dtype)
    exhausted = _within(xp, tank - _const(xp, config.tank_min, dtype), quantities.alg3_scale, tolerances, dtype)
    beta = xp.asarray(sample.beta, dtype)
    scaled_without_need = (beta < 1) & ~exhausted  # NaN beta: False (beta_violated reports it)
    return ~booked | scaled_without_need


def eq7_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                 tolerances: AuditTolerances):
    """V_k(theta_k) - V_k(theta_{k-1}) + E_k - E_{k-1} > P_D (Eq. 7, the tank-charge bound)."""
    del config
    return ~_within(array_namespace(sample), quantities.eq7_excess, quantities.eq7_scale, tolerances,
                    _dtype(sample))


def residual_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                      tolerances: AuditTolerances):
    """eps_k > 0: the port was not passive over its interval with theta_{k-1} held (A4, Eq. 6)."""
    del config
    return ~_within(array_namespace(sample), quantities.residual, quantities.residual_scale, tolerances,
                    _dtype(sample))


def storage_violated(config: ShieldConfig, sample: AuditSample, quantities: AuditQuantities,
                     tolerances: AuditTolerances):
    """S_k - S_{k-1} > F^T v_k dt_k (Theorem 1's storage inequality)."""
    del config
    return ~_within(array_namespace(sample), quantities.storage_excess, quantities.storage_scale, tolerances,
                    _dtype(sample))


def audit_sample(config: ShieldConfig, sample: AuditSample,
                 tolerances: Optional[AuditTolerances] = None) -> AuditResult:
    """Every check of Theorem 1 on one sample (or a batch); `tolerances` default to `default_tolerances`.

    Tolerances are static Python numbers (close over them under `jit`); a negative or non-finite one is a
    `ValueError` naming the field.
    """
    tolerances = default_tolerances(_dtype(sample)) if tolerances is None else tolerances
    for name, value in tolerances._asdict().items():
        if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
                and value >= 0):
            raise ValueError(f"AuditTolerances.{name} must be a finite number >= 0, got {value!r}")
    xp = array_namespace(sample)
    q = audit_quantities(config, sample)
    applied = xp.asarray(sample.applied)
    interval = applied & xp.asarray(sample.has_interval)
    claims_tank = applied & xp.asarray(sample.shield_tank)
    args = (config, sample, q, tolerances)
    nonfinite = applied & nonfinite_violated(*args)
    box = applied & box_violated(*args)
    margin = applied & margin_violated(*args)
    tank_bounds = applied & tank_bounds_violated(*args)
    beta = applied & beta_violated(*args)
    alg3 = claims_tank & alg3_violated(*args)
    eq7 = applied & eq7_violated(*args)
    residual = interval & residual_violated(*args)
    storage = interval & storage_violated(*args)
    viol = box | margin
    contract = nonfinite | box | margin | tank_bounds | beta | alg3 | eq7 | residual | storage
    return AuditResult(nonfinite=nonfinite, box=box, margin=margin, tank_bounds=tank_bounds, beta=beta,
                       alg3=alg3, eq7=eq7, residual=residual, storage=storage, viol=viol, contract=contract)


def count_violations(result: AuditResult, sample: AuditSample) -> AuditCounts:
    """Per-check counts over every axis of a batch (int32: count at most 2^31 - 1 samples at a time)."""
    xp = array_namespace(sample)
    total = lambda flags: xp.sum(xp.asarray(flags), dtype=xp.int32)  # noqa: E731 (int32 under x64 too)
    applied = xp.asarray(sample.applied)
    return AuditCounts(audited=total(applied), intervals=total(applied & xp.asarray(sample.has_interval)),
                       **{name: total(value) for name, value in result._asdict().items()})


# ---------------------------------------------------------------------------------------------- records

def samples_from_records(config: ShieldConfig, prev: ShieldState, trace: Trace, dt_s, port: PortRecord,
                         shield_tank=None) -> AuditSample:
    """AuditSamples from a run of `shield_step` and an admittance port, sample by sample (any batch axes).

    `prev` is the shield state before sample k (theta_{k-1} and E_{k-1}), `trace` the sample's record
    (theta_k, E_k, beta_k, terminated), `dt_s` the interval's length as the runtime measured it, and `port`
    the port's own states and integrated wrench. A sample is audited unless the shield terminated (a safety
    stop). `shield_tank` defaults to what the config says: Alg. 3's tank is on (`enable_tank`).
    """
    if shield_tank is None:
        shield_tank = config.enable_tank
    xp = array_namespace(trace)
    dtype = xp.asarray(trace.theta.mass).dtype
    applied = ~xp.asarray(trace.terminated)
    return AuditSample(
        theta_prev=prev.theta, theta=trace.theta, tank_prev=prev.tank_energy, tank=trace.tank_energy,
        beta=xp.asarray(trace.beta, dtype), dt_s=xp.asarray(dt_s, dtype), position_prev=port.position_prev,
        velocity_prev=port.velocity_prev, position=port.position, velocity=port.velocity, force=port.force,
        has_interval=xp.asarray(port.integrated), applied=applied,
        shield_tank=xp.broadcast_to(xp.asarray(shield_tank), applied.shape),
        port_dt_s=None if port.dt_s is None else xp.asarray(port.dt_s, dtype))
