"""The PaCo shield in numpy, for the robot: `paco_jax/shield.py` name for name, imports no JAX.

Owns the numpy port of the shield (`shield_init`, `missing_proposal`, `margin`, `clip_to_box`,
`drop_short_mass_jumps`, `fit_mass_to_margin`, `project`, `active_storage`, `damping_credit`, `tank_update`,
`recovery`, `governor_step`, `gate`, `state_valid`, `storage`, `fixed_parameter_residual`, `shield_step`). Each function
has the semantics and, as far as numpy allows, the order of floating-point operations of its JAX twin, so
that `tests/test_parity.py` and `tests/test_golden.py` can hold the two together field by field. It shares
`paco_jax.config` and `paco_jax.types` (neither imports JAX) and must never import `jax`, not even through
`paco_jax/__init__.py` (`tests/test_hardware_imports.py` checks). It does no I/O.

Shapes and dtypes. Every function works on one sample, with per-axis quantities of shape (6,) and
per-sample scalars as numpy scalars or 0-d arrays, and broadcasts over leading batch axes exactly as
`jax.vmap` over axis 0 sees them: a per-sample scalar has the batch shape `(...)`, a per-axis vector
`(..., 6)`. Float inputs must share the state's dtype; float32 in gives float32 out (numpy 2, NEP 50), int
fields are int32 and bool fields bool, as `shield_init` and `missing_proposal` build them. On one sample a
result may be a numpy scalar where JAX gives a 0-d array, and on a batch a field that does not depend on
the batch (a constant) may come back unbroadcast; the values are the same.

Differences from `paco_jax.shield`, all deliberate:

* `default_dtype()` is float64 (numpy's), not float32: there is no `jax_enable_x64` here.
* `shield_step(..., strict=True)` raises `ValueError` naming `ShieldInput.dt_s` and the limit when dt is
  non-finite or <= 0 (the robot boundary of DESIGN.md). The default `strict=False` mirrors JAX exactly:
  the governor stops (DT_INVALID) and the previous schedule is held. A dt longer than `stale_command_s`
  and a non-finite `time_s` stop the governor in both modes, as in JAX.
* `shield_step` evaluates under `np.errstate(all="ignore")`: non-finite arithmetic on adversarial inputs
  gives IEEE results silently, as in JAX, whatever the caller's `np.seterr`. The other functions follow
  the caller's `np.errstate`.
* A governor state whose mode is not a `GovernorMode` (0..5; unreachable from `shield_init`) raises
  `IndexError` on the per-mode tables, where JAX would clamp the index.

Results agree with JAX to rounding, not bit for bit: XLA on CPU fuses a + b * c into one FMA, orders its
sums differently, evaluates `exp` with its own polynomial and flushes subnormals to zero.

Speed (one 250 Hz sample, one core; about 63 us a `shield_step` in float64 on the adversarial stream of
`benchmarks/shield_throughput.py`, 50 us on a steady robot-like one, 2-core KVM Xeon). Constants live in a
per-(config, dtype) cache; on one sample, per-sample selects pick a branch instead of calling `np.where`,
bool logic stays in numpy bools (mixed numpy/Python operands take numpy's slow path), sums of products are
one `np.vecdot` (`np.dot` on one sample), bit masks are one `bit_mask` call, and work whose result is not used
or cannot change is skipped: the recovery map when the candidate is a proposal, the checks of a proposal
that did not arrive, the cache update when nothing was accepted, the raise/cut/drop when no axis is
margin-short, the beta multiply at beta = 1, the second clip and mass fit when beta = 1 applies a
candidate the projection only clipped (its margin is reused), the residual's terms when it is invalid.
Every shortcut gives the value the full computation gives;
`tests/test_parity.py::test_one_sample_matches_the_batch` holds one sample to the batched path (which takes
a shortcut only where it holds for the whole batch) bit for bit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from hardware.energy_np import active_storage, clip_to_box, margin, schedule_finite, storage, where_schedule
from hardware.numerics_np import (Constants, all_axes, axis_value, bit_mask, cast, column, constants, dot, flag_bit,
                                  is_finite, logical_not, maximum, minimum, where, where_axes)
from paco_jax.config import CandidateKind, GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.types import GovernorState, Proposal, ProposalCache, Schedule, ShieldInput, ShieldState, Trace

Array = np.ndarray

_INF = math.inf
_BOOLS = (bool, np.bool_)
_FLOATS = (np.float32, np.float64)
_TRUE, _FALSE = np.True_, np.False_
_INT32 = np.int32
_ZERO32 = _INT32(0)
_STOP, _HOLD, _RETREAT, _IMPACT, _SOFT, _SAFE = (
    _INT32(m) for m in (GovernorMode.STOP, GovernorMode.HOLD, GovernorMode.RETREAT, GovernorMode.IMPACT,
                        GovernorMode.SOFT, GovernorMode.SAFE))
_CANDIDATE_GOVERNOR, _CANDIDATE_FRESH, _CANDIDATE_LATCHED, _CANDIDATE_RECOVERY = (
    _INT32(k) for k in (CandidateKind.GOVERNOR, CandidateKind.FRESH, CandidateKind.LATCHED,
                        CandidateKind.RECOVERY))
_MINUS_ONE = _INT32(-1)
# Trace bits as int32 scalars (an IntFlag times a numpy bool would take numpy's slow mixed-type path).
_EVENT = {flag.name: _INT32(flag) for flag in GovernorEvent if flag}
_REASON = {flag.name: _INT32(flag) for flag in GateReason if flag}


def default_dtype():
    """float64: numpy's default (the JAX twin gives float32 unless `jax_enable_x64`)."""
    return np.dtype(np.float64)


# ----------------------------------------------------------------------------------------------- init

def shield_init(config: ShieldConfig, dtype=None) -> ShieldState:
    """Initial state: the recovery schedule applied, tank at E_0, no proposal cached, governor safe."""
    dtype = np.dtype(dtype or default_dtype())
    k = constants(config, dtype)
    theta = Schedule(k.recovery_mass.copy(), k.recovery_damping.copy(), k.recovery_stiffness.copy())
    cache = ProposalCache(valid=np.False_, theta=theta, binding=_INT32(-1), target_offset=np.zeros(3, dtype),
                          stage=_INT32(0),
                          recovery_cue=np.False_, issued_s=dtype.type(-np.inf), context_id=_INT32(-1),
                          source_id=_INT32(-1))
    governor = GovernorState(mode=_INT32(GovernorMode.SAFE), latch_remaining_s=k.zero, hold_elapsed_s=k.zero,
                             lateral_impulse=k.zero, torque_impulse=k.zero, last_force=np.zeros(3, dtype),
                             has_last_force=np.False_)
    return ShieldState(theta=theta, tank_energy=dtype.type(config.tank_initial), stage=_INT32(0),
                       binding=_INT32(-1), target_offset=np.zeros(3, dtype), cache=cache, governor=governor,
                       prev_position=np.zeros(6, dtype),
                       prev_velocity=np.zeros(6, dtype), prev_wrench=np.zeros(6, dtype), has_prev=np.False_,
                       terminated=np.False_)


def missing_proposal(dtype=None) -> Proposal:
    """The proposal value for "nothing arrived this sample"."""
    dtype = np.dtype(dtype or default_dtype())
    nan6 = np.full(6, np.nan, dtype)
    return Proposal(present=np.False_, binding=_INT32(-1), target_offset=np.full(3, np.nan, dtype), stage=_INT32(0),
                    recovery_cue=np.False_,
                    theta=Schedule(nan6, nan6.copy(), nan6.copy()), issued_s=dtype.type(np.nan),
                    received_s=dtype.type(np.nan), context_id=_INT32(-1), binding_valid=np.False_,
                    source_id=_INT32(-1))


# --------------------------------------------------------------------------------------- projection


def _margin(mass, damping, prev_mass, dt):
    """`margin` with dt already a column (`_column`)."""
    return 2 * damping - (mass - prev_mass) / dt



def drop_short_mass_jumps(config: ShieldConfig, theta: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Where the margin, evaluated in floating point, is short, keep the previous mass (no jump).

    Then rho = 2 D >= 2 d_margin holds exactly for any D in the box, so rounding never yields a violation.
    """
    return _drop_short_mass_jumps(constants(config, theta.mass.dtype), theta, theta_prev, column(dt_s))


def _drop_short_mass_jumps(k: Constants, theta: Schedule, theta_prev: Schedule, dt) -> Schedule:
    """`drop_short_mass_jumps` with the constants and dt as a column."""
    return _drop_short_mass_jumps_and_margin(k, theta, theta_prev, dt)[0]


def _drop_short_mass_jumps_and_margin(k: Constants, theta: Schedule, theta_prev: Schedule, dt):
    """(`drop_short_mass_jumps`, the margin of its result, or None where a jump was dropped)."""
    rho = _margin(theta.mass, theta.damping, theta_prev.mass, dt)
    short = rho < k.two_d_margin
    if not np.count_nonzero(short):  # nothing to drop (the common case; same result, one `where` less)
        return theta, rho
    return Schedule(np.where(short, theta_prev.mass, theta.mass), theta.damping, theta.stiffness), None


def fit_mass_to_margin(config: ShieldConfig, theta: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Where the margin is short, cut the positive mass jump to what the damping backs (Alg. 2, line 10).

    The largest jump D backs is 2 dt (D - d_margin); the cut stays a few ulp of the terms inside it, so that
    the margin as evaluated in floating point holds too. Where rounding still leaves it short, the jump is
    dropped (`drop_short_mass_jumps`), which holds exactly.
    """
    return _fit_mass_to_margin_and_margin(constants(config, theta.mass.dtype), theta, theta_prev,
                                          column(dt_s))[0]


def _fit_mass_to_margin_and_margin(k: Constants, theta: Schedule, theta_prev: Schedule, dt):
    """(`fit_mass_to_margin` with dt as a column, the margin of its result or None where a jump was dropped)."""
    rho = _margin(theta.mass, theta.damping, theta_prev.mass, dt)
    short = rho < k.two_d_margin
    if not np.count_nonzero(short):  # nothing to cut (the common case; same result, fewer operations)
        return theta, rho
    supported = 2 * dt * (theta.damping - k.d_margin)
    allowance = 2 * k.eps * (np.abs(theta_prev.mass) + np.abs(supported) + 2 * dt * theta.damping)
    cut = theta_prev.mass + np.maximum(supported - allowance, k.zero)
    mass = np.where(short, np.minimum(theta.mass, cut), theta.mass)
    return _drop_short_mass_jumps_and_margin(k, theta._replace(mass=mass), theta_prev, dt)


def project(config: ShieldConfig, theta0: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Alg. 2: clip into the boxes, then per axis raise damping, then cut the positive mass jump.

    `dt_s` must be positive and finite (the caller substitutes the nominal period for an invalid dt).
    """
    return _project_and_margin(config, constants(config, theta_prev.mass.dtype), theta0, theta_prev,
                               column(dt_s))[0]


def _project_and_margin(config: ShieldConfig, k: Constants, theta0: Schedule, theta_prev: Schedule, dt):
    """(`project` with dt as a column, its margin where it only clipped (no axis short), else None)."""
    theta = clip_to_box(config, theta0) if config.enable_box else theta0
    if not config.enable_margin:
        return theta, None
    d_margin = k.d_margin
    mass, damping = theta.mass, theta.damping
    rho = _margin(mass, damping, theta_prev.mass, dt)
    short = rho < k.two_d_margin
    if not np.count_nonzero(short):  # no axis short: the raise and the cut below change nothing
        return theta, rho
    jump = mass - theta_prev.mass
    # Raise damping to d_margin + jump / (2 dt), within the box, plus a few ulp of the terms of the margin so
    # that the margin also holds as evaluated in floating point.
    needed = d_margin + jump / (2 * dt)
    needed = needed + 4 * k.eps * (np.abs(needed) + np.abs(mass) / (2 * dt))
    raised = np.minimum(k.damping_max, np.maximum(damping, needed))
    damping = np.where(short, raised, damping)
    # Then cut the positive mass jump to what the damping supports.
    return _fit_mass_to_margin_and_margin(k, Schedule(mass, damping, theta.stiffness), theta_prev, dt)[0], None


# --------------------------------------------------------------------------------------------- tank

class TankResult(NamedTuple):
    theta: Schedule  # theta_k = theta_{k-1} + beta (theta_pass - theta_{k-1})
    tank_energy: Array  # E_k
    beta: Array
    tank_charge: Array  # A_k
    damping_credit: Array  # P_{D,k}




def tank_update(config: ShieldConfig, theta_pass: Schedule, theta_prev: Schedule, tank_energy, credit,
                position_envelope, velocity_envelope) -> TankResult:
    """Alg. 3: credit damping, charge active storage, scale the change by beta, update E.

    With `enable_tank=False` the change is applied in full (beta = 1) and E is still booked, unclamped,
    so the ablation shows how far the tank invariant would be broken; with `enable_tank_accounting=False`
    as well there is no tank at all: beta = 1 and E stays E_{k-1} (the ablation that breaks Eq. 7).
    """
    k = constants(config, tank_energy.dtype)
    energy_pre = minimum(k.tank_max, tank_energy + credit)
    charge = active_storage(theta_pass, theta_prev, position_envelope, velocity_envelope)
    if config.enable_tank:
        available = maximum(energy_pre - k.tank_min, k.zero)
        positive = charge > 0
        safe_charge = where(positive, charge, k.one)
        beta = where(positive, minimum(k.one, available / (k.alpha * safe_charge)), k.one)
        # Clamp only absorbs rounding: alpha beta A <= E^- - E_min holds in exact arithmetic.
        energy = minimum(k.tank_max, maximum(k.tank_min, energy_pre - k.alpha * beta * charge))
    elif config.enable_tank_accounting:
        beta = k.one
        energy = energy_pre - k.alpha * charge
    else:
        beta = k.one
        energy = tank_energy
    # beta = 1 applies theta_pass as it is (re-rounding it through the interpolation could undo the margin).
    if type(beta) in _FLOATS:  # one sample
        if beta == 1:
            theta = theta_pass
        else:
            theta = Schedule(theta_prev.mass + beta * (theta_pass.mass - theta_prev.mass),
                             theta_prev.damping + beta * (theta_pass.damping - theta_prev.damping),
                             theta_prev.stiffness + beta * (theta_pass.stiffness - theta_prev.stiffness))
    else:
        b = column(beta)
        full = b == 1
        theta = Schedule(*(np.where(full, new, old + b * (new - old)) for new, old in zip(theta_pass, theta_prev)))
    return TankResult(theta, energy, beta, charge, credit)


# ----------------------------------------------------------------------------------------- recovery

def recovery(config: ShieldConfig, theta_prev: Schedule, intervention) -> Schedule:
    """Recovery map R (Sec. Guarded Execution): move toward a safe schedule without adding storage.

    Mass is kept or reduced, damping kept or raised, stiffness kept or lowered, each toward its target by
    a fraction per sample. `intervention` (hold/retreat/stop) uses the hold targets at `hold_rate`;
    otherwise (a gate rejection) the recovery targets at `recovery_rate`.
    """
    k = constants(config, theta_prev.mass.dtype)
    rate = column(where(intervention, k.hold_rate, k.recovery_rate))
    mass_target = where_axes(intervention, k.hold_mass, k.recovery_mass)
    damping_target = where_axes(intervention, k.hold_damping, k.recovery_damping)
    stiffness_target = where_axes(intervention, k.hold_stiffness, k.recovery_stiffness)
    zero = k.zero
    return Schedule(
        mass=theta_prev.mass - rate * np.maximum(theta_prev.mass - mass_target, zero),
        damping=theta_prev.damping + rate * np.maximum(damping_target - theta_prev.damping, zero),
        stiffness=theta_prev.stiffness - rate * np.maximum(theta_prev.stiffness - stiffness_target, zero),
    )


# ----------------------------------------------------------------------------------------- governor

class GovernorResult(NamedTuple):
    state: GovernorState
    mode: Array  # int32 GovernorMode h_k
    events: Array  # int32 GovernorEvent mask
    velocity_scale: Array


def governor_step(config: ShieldConfig, governor: GovernorState, wrench, wrench_stamp_s, state_ok, dt_ok,
                  time_s, dt_s) -> GovernorResult:
    """Force/torque governor: events from the wrench, then the latched mode and its velocity scale.

    Instantaneous level (highest wins): STOP for a hard force/torque, an invalid state or dt, or a hold
    longer than `stale_command_s`; HOLD for a stale, future-dated or non-finite wrench; RETREAT for an
    impulse over its limit; IMPACT for an impact rate over its limit; SOFT for a soft force/torque.
    A mode stays latched for its dwell after its last triggering sample; STOP is absorbing.
    `dt_s` must be valid here (the caller substitutes the nominal period when `dt_ok` is False).
    """
    k = constants(config, governor.lateral_impulse.dtype)
    age = time_s - wrench_stamp_s
    wrench_finite = all_axes(np.isfinite(wrench))
    wrench_fresh = is_finite(age) & (age >= 0) & (age <= k.stale_wrench_s)
    wrench_ok = wrench_finite & wrench_fresh
    w = where_axes(wrench_ok, wrench, k.zeros6)
    lateral = np.sqrt(axis_value(w, 0) ** 2 + axis_value(w, 1) ** 2)
    moment = w[..., 3:]
    torque = np.sqrt(dot(moment, moment))
    decay = np.exp(-dt_s / k.impulse_window_s)
    lateral_impulse = where(wrench_ok, decay * governor.lateral_impulse + lateral * dt_s,
                             governor.lateral_impulse)
    torque_impulse = where(wrench_ok, decay * governor.torque_impulse + torque * dt_s,
                            governor.torque_impulse)
    force = w[..., :3]
    rate_valid = wrench_ok & governor.has_last_force
    change = force - governor.last_force
    impact_rate = where(rate_valid, np.sqrt(dot(change, change)) / dt_s, k.zero)

    soft_force, soft_torque = lateral > k.soft_lateral_force_n, torque > k.soft_torque_nm
    hard_force, hard_torque = lateral > k.hard_lateral_force_n, torque > k.hard_torque_nm
    force_impulse, torque_impulse_over = (lateral_impulse > k.lateral_impulse_ns,
                                          torque_impulse > k.torque_impulse_nms)
    hard = hard_force | hard_torque
    impulse = force_impulse | torque_impulse_over
    impact = impact_rate > k.impact_rate_n_per_s
    soft = soft_force | soft_torque
    stale = logical_not(wrench_fresh)
    nonfinite = logical_not(wrench_finite)
    held = stale | nonfinite
    state_invalid, dt_invalid = logical_not(state_ok), logical_not(dt_ok)
    hold_elapsed = where(held, governor.hold_elapsed_s + dt_s, k.zero)
    hold_timeout = hold_elapsed > k.stale_command_s
    events = bit_mask((soft_force, _EVENT["SOFT_FORCE"]),
                   (soft_torque, _EVENT["SOFT_TORQUE"]),
                   (hard_force, _EVENT["HARD_FORCE"]),
                   (hard_torque, _EVENT["HARD_TORQUE"]),
                   (force_impulse, _EVENT["FORCE_IMPULSE"]),
                   (torque_impulse_over, _EVENT["TORQUE_IMPULSE"]),
                   (impact, _EVENT["IMPACT"]),
                   (stale, _EVENT["WRENCH_STALE"]),
                   (nonfinite, _EVENT["WRENCH_NONFINITE"]),
                   (state_invalid, _EVENT["STATE_INVALID"]),
                   (dt_invalid, _EVENT["DT_INVALID"]),
                   (hold_timeout, _EVENT["HOLD_TIMEOUT"]))
    # jnp.select: the first true condition wins.
    level = where(hard | state_invalid | dt_invalid | hold_timeout, _STOP,
                   where(held, _HOLD, where(impulse, _RETREAT, where(impact, _IMPACT,
                                                                        where(soft, _SOFT, _SAFE)))))
    remaining = governor.latch_remaining_s - dt_s
    escalate = level >= governor.mode
    keep = logical_not(escalate) & (remaining > 0)
    mode = where(keep, governor.mode, level)
    mode = where(governor.mode == _STOP, _STOP, mode)
    latch_remaining = where(keep, remaining, k.dwell_table[level])
    new_state = GovernorState(mode=mode, latch_remaining_s=latch_remaining, hold_elapsed_s=hold_elapsed,
                              lateral_impulse=lateral_impulse, torque_impulse=torque_impulse,
                              last_force=where_axes(wrench_ok, force, governor.last_force),
                              has_last_force=wrench_ok)
    return GovernorResult(new_state, mode, events, k.scale_table[mode])


# --------------------------------------------------------------------------------------------- gate

class GateResult(NamedTuple):
    accepted: Array  # bool g_k for the proposal received this sample
    latched: Array  # bool: no proposal arrived, the cached one is still fresh and in context
    reasons: Array  # int32 GateReason mask
    context_ok: Array
    binding_ok: Array
    cache: ProposalCache  # updated cache
    age_s: Array  # age of the proposal received, or of the cached one when none arrived


def gate(config: ShieldConfig, state: ShieldState, inputs: ShieldInput) -> GateResult:
    """Alg. 1 lines 1-5: finite, fresh, timing, binding and context checks; cache what passes.

    With `enable_gate=False` every delivered proposal is accepted (the ablation); the reasons the gate
    would have given are still recorded.
    """
    now = inputs.time_s
    return _gate(config, constants(config, now.dtype if hasattr(now, "dtype") else default_dtype()), state,
                 inputs, now)


def _gate(config: ShieldConfig, k: Constants, state: ShieldState, inputs: ShieldInput, now) -> GateResult:
    """`gate` with the constants and the clock passed in (`shield_step` casts the clock first)."""
    p = inputs.proposal
    binding_in_range = (p.binding >= 0) & (p.binding < inputs.num_bindings)
    binding_unlocked = (state.binding < 0) | (state.stage < config.binding_lock_stage)
    offset_ok = all_axes(np.abs(p.target_offset) <= k.max_target_offset_m)  # False for NaN
    binding_ok = (p.binding_valid & binding_in_range & offset_ok
                  & (binding_unlocked | (p.binding == state.binding)))
    context_ok = (p.context_id == inputs.context_id) & (p.stage >= 0) & (p.stage < config.num_stages)
    cache = state.cache
    cache_age = now - cache.issued_s
    cache_fresh = cache.valid & (cache_age <= k.stale_proposal_s) & (cache.context_id == inputs.context_id)
    missing_reasons = _REASON["MISSING"] | flag_bit(cache.valid & logical_not(cache_fresh), _REASON["STALE"])
    if type(p.present) is np.bool_ and not p.present:  # one sample, nothing arrived: `checked`, `age` unused
        reasons, age = missing_reasons, None
    else:
        finite = (schedule_finite(p.theta) & all_axes(np.isfinite(p.target_offset)) & is_finite(p.issued_s)
                  & is_finite(p.received_s))
        age = now - p.issued_s
        fresh = age <= k.stale_proposal_s
        latency = p.received_s - p.issued_s
        timing = (latency >= 0) & (latency <= k.service_timeout_s) & (p.received_s <= now)
        checked = bit_mask((logical_not(finite), _REASON["NONFINITE"]), (logical_not(fresh), _REASON["STALE"]),
                        (logical_not(timing), _REASON["TIMING"]), (logical_not(binding_ok), _REASON["BINDING"]),
                        (logical_not(context_ok), _REASON["CONTEXT"]))
        reasons = where(p.present, checked, missing_reasons)
    accepted = p.present & ((reasons == 0) | k.gate_off)
    latched = logical_not(p.present) & cache_fresh
    if accepted is _FALSE and type(cache.valid) is np.bool_:  # one sample, nothing accepted: the cache stays
        new_cache = cache
    else:
        new_cache = ProposalCache(valid=cache.valid | accepted,
                                  theta=where_schedule(accepted, p.theta, cache.theta),
                                  binding=where(accepted, p.binding, cache.binding),
                                  target_offset=where_axes(accepted, p.target_offset, cache.target_offset),
                                  stage=where(accepted, p.stage, cache.stage),
                                  recovery_cue=where(accepted, p.recovery_cue, cache.recovery_cue),
                                  issued_s=where(accepted, p.issued_s, cache.issued_s),
                                  context_id=where(accepted, p.context_id, cache.context_id),
                                  source_id=where(accepted, p.source_id, cache.source_id))
    return GateResult(accepted, latched, reasons, context_ok, binding_ok, new_cache,
                      where(p.present, age, cache_age))


# --------------------------------------------------------------------------------------- shield step

def state_valid(config: ShieldConfig, position, velocity, state_stamp_s, time_s):
    """A3 and freshness: finite pose/velocity inside the configured limits, estimated recently.

    |x| <= limit is False for NaN and +-inf (the limits are finite), so it also checks finiteness.
    """
    k = constants(config, position.dtype)
    age = time_s - state_stamp_s
    return (all_axes(np.abs(position) <= k.position_limit) & all_axes(np.abs(velocity) <= k.velocity_limit)
            & is_finite(age) & (age >= 0) & (age <= k.stale_state_s))



def _storage(theta: Schedule, position_squared, velocity_squared):
    """`storage` from x**2 and v**2 (`shield_step` evaluates three storages at the same x and v)."""
    return 0.5 * dot(theta.mass, velocity_squared) + 0.5 * dot(theta.stiffness, position_squared)



def _check_dt(dt_s):
    """The robot boundary (strict=True): dt must be finite and > 0."""
    bad = ~(np.isfinite(dt_s) & (dt_s > 0))
    if np.any(bad):
        value = np.asarray(dt_s)[bad] if np.ndim(dt_s) else dt_s
        raise ValueError(f"ShieldInput.dt_s must be finite and > 0, got {value}")


def shield_step(config: ShieldConfig, state: ShieldState, inputs: ShieldInput, *, strict: bool = False):
    """One control sample: gate -> governor/recovery -> project -> tank. Returns `(state, trace)`.

    The applied schedule `trace.theta` is the only thing that may reach the admittance port; with
    `velocity_scale` it is all the port needs. On an invalid dt (<= 0, non-finite, or longer than the
    stale-command limit) the governor stops and the previous schedule is held unchanged. With
    `strict=True` a non-finite or non-positive dt (after the cast to the state's dtype) raises
    `ValueError` naming `ShieldInput.dt_s` and the limit instead; a dt over `stale_command_s` still stops.
    """
    with np.errstate(all="ignore"):
        return _shield_step(config, state, inputs, strict)


def _shield_step(config: ShieldConfig, state: ShieldState, inputs: ShieldInput, strict: bool):
    dtype = state.tank_energy.dtype
    k = constants(config, dtype)
    time_s = cast(inputs.time_s, dtype)
    dt_raw = cast(inputs.dt_s, dtype)
    if strict:
        _check_dt(dt_raw)
    dt_ok = is_finite(dt_raw) & (dt_raw > 0) & (dt_raw <= k.stale_command_s) & is_finite(time_s)
    dt_s = where(dt_ok, dt_raw, k.dt_s)
    state_ok = state_valid(config, inputs.position, inputs.velocity, inputs.state_stamp_s, time_s)
    position = where_axes(state_ok, inputs.position, k.zeros6)
    velocity = where_axes(state_ok, inputs.velocity, k.zeros6)
    theta_prev = state.theta

    # Alg. 1: gate, then the governor, then the candidate.
    gated = _gate(config, k, state, inputs, time_s)
    governed = governor_step(config, state.governor, inputs.wrench, inputs.wrench_stamp_s, state_ok, dt_ok,
                             time_s, dt_s)
    mode = governed.mode
    intervention = mode >= _RETREAT
    proposal = inputs.proposal
    use_proposal = logical_not(intervention) & gated.accepted
    use_latch = logical_not(intervention) & logical_not(gated.accepted) & gated.latched
    if type(use_proposal) is np.bool_ and (use_proposal or use_latch):  # one sample, R not needed
        theta0 = proposal.theta if use_proposal else state.cache.theta
    else:
        recovered = recovery(config, theta_prev, intervention)
        theta0 = where_schedule(use_proposal, proposal.theta,
                                 where_schedule(use_latch, state.cache.theta, recovered))
    candidate = where(intervention, _CANDIDATE_GOVERNOR,
                       where(use_proposal, _CANDIDATE_FRESH,
                              where(use_latch, _CANDIDATE_LATCHED, _CANDIDATE_RECOVERY)))
    cue = where(use_proposal, proposal.recovery_cue, use_latch & state.cache.recovery_cue)
    # Forward stage transitions only from a fresh accepted proposal with the governor safe and no cue.
    proposed_stage = where(gated.accepted, proposal.stage, state.stage)
    advance_ok = gated.accepted & (mode == _SAFE) & logical_not(proposal.recovery_cue)
    stage = where((proposed_stage > state.stage) & logical_not(advance_ok), state.stage, proposed_stage)
    binding = where(gated.accepted, proposal.binding, state.binding)
    target_offset = where_axes(gated.accepted, proposal.target_offset, state.target_offset)

    # Alg. 2 and 3.
    theta_pass, rho_pass = _project_and_margin(config, k, theta0, theta_prev, column(dt_s))
    position_envelope = np.abs(position) + k.position_pad
    velocity_envelope = np.abs(velocity) + k.velocity_pad
    velocity_squared = velocity**2
    credit = dt_s * dot(theta_prev.damping, velocity_squared)  # damping_credit(theta_prev, velocity, dt_s)
    tank = tank_update(config, theta_pass, theta_prev, state.tank_energy, credit, position_envelope,
                       velocity_envelope)
    theta = tank.theta
    rho = None  # the margin of theta, where it is known already
    if theta is theta_pass and rho_pass is not None:
        # beta = 1 on a candidate that the projection only clipped: clipping it again and fitting its mass
        # (no axis short) would hand back theta_pass and rho_pass unchanged.
        rho = rho_pass
    else:
        # The convex interpolation keeps the boxes and the (affine) margin; these lines absorb rounding only.
        if config.enable_box:
            theta = clip_to_box(config, theta)
        if config.enable_margin:
            theta, rho = _fit_mass_to_margin_and_margin(k, theta, theta_prev, column(dt_s))
    theta = where_schedule(dt_ok, theta, theta_prev)
    if rho is None or dt_ok is not _TRUE:
        rho = margin(theta.mass, theta.damping, theta_prev.mass, dt_s)
    energy = where(dt_ok, tank.tank_energy, state.tank_energy)
    credit = where(dt_ok, credit, k.zero)
    charge = where(dt_ok, tank.tank_charge, k.zero)
    beta = where(dt_ok, tank.beta, k.one)

    # V_k(theta_{k-1}) appears in the switch storage and in the residual, and P_{D,k} before its dt mask:
    # evaluated once each, the same operations as JAX's separate calls give the same values.
    position_squared = position**2
    stored_prev = _storage(theta_prev, position_squared, velocity_squared)
    switch_storage = _storage(theta, position_squared, velocity_squared) - stored_prev
    storage_slack = credit - (switch_storage + energy - state.tank_energy)
    # all(isfinite(wrench)), as the governor's WRENCH_NONFINITE bit says
    wrench_finite = (governed.events & _EVENT["WRENCH_NONFINITE"]) == 0
    # Eq. 6 over [k-1, k] with the wrench the port integrated it with (F_{k-1}, booked 0 where it held):
    residual_valid = state.has_prev & state_ok & dt_ok
    # fixed_parameter_residual(theta_prev, prev_position, prev_velocity, position, velocity, prev_wrench, dt_s):
    if residual_valid is _FALSE:  # one sample: the residual is 0 and its terms are unused
        residual = k.zero
    else:
        residual = where(
            residual_valid,
            stored_prev - storage(theta_prev, state.prev_position, state.prev_velocity)
            - dt_s * dot(state.prev_wrench, velocity) + tank.damping_credit,
            k.zero)
    wrench_now = where_axes(wrench_finite, inputs.wrench, k.zeros6)
    terminated = state.terminated | (mode == _STOP)
    source_id = where(use_proposal, proposal.source_id, where(use_latch, state.cache.source_id, _MINUS_ONE))

    new_state = ShieldState(theta=theta, tank_energy=energy, stage=stage, binding=binding,
                            target_offset=target_offset, cache=gated.cache,
                            governor=governed.state, prev_position=position, prev_velocity=velocity,
                            prev_wrench=wrench_now, has_prev=state_ok & dt_ok, terminated=terminated)
    trace = Trace(source_id=source_id, candidate=candidate, accepted=gated.accepted,
                  latched=use_latch, gate_reasons=gated.reasons, freshness_s=gated.age_s,
                  context_ok=gated.context_ok, binding_ok=gated.binding_ok,
                  recovery=(candidate >= _CANDIDATE_RECOVERY) | cue, residual=residual,
                  beta=beta, tank_energy=energy, tank_charge=charge, damping_credit=credit,
                  storage_slack=storage_slack, theta=theta,
                  margin_min=np.minimum.reduce(rho, axis=-1),
                  governor_mode=mode, governor_events=governed.events, velocity_scale=governed.velocity_scale,
                  stage=stage, binding=binding, target_offset=target_offset, dt_ok=dt_ok, terminated=terminated)
    return new_state, trace
