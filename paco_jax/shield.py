"""The PaCo shield as pure JAX functions: gate, governor, recovery, projection, tank, and `shield_step`.

One 250 Hz sample is `shield_step(config, state, inputs) -> (state, trace)` (Algorithms 1-3 of the paper,
composed as in Sec. Guarded Execution). Every function works on one sample and under `vmap`/`jit`, in
float32 or with `jax_enable_x64`; no Python control flow touches a traced value (only the static
`ShieldConfig` switches). The numpy port `hardware/shield_np.py` mirrors this file name for name.

Definitions the paper leaves open, fixed here:

* Lateral force is |(Fx, Fy)| (z is the insertion axis); torque is |(Tx, Ty, Tz)|.
* Impulse is a leaky integral with time constant T = `impulse_window_s` (1 s):
  J_k = exp(-dt/T) J_{k-1} + |f_k| dt, integrated over valid wrench samples only. A constant |f| drives J
  to about |f| T, so 6 N s fires on a lateral load held near 6 N for a second or more (below the 15 N soft
  threshold: a slow jam); 1.2 N m s needs a torque held above 1.2 N m, already past the 1 N m soft one.
* Impact rate is |F_k - F_{k-1}| / dt over the three force axes, between consecutive samples that are both
  valid: the first valid sample after an invalid one has no reference and fires no impact.
* Switching envelopes (A3) are x_bar = |x_k| + position_pad and v_bar = |v_k| + velocity_pad, so A3 holds
  by construction for every finite state; a state beyond the configured limits stops the governor.

This module must not import MuJoCo or do any I/O.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from paco_jax.config import CandidateKind, GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.energy import (active_storage, clip_to_box, damping_credit, fixed_parameter_residual, margin,
                             schedule_finite, storage, where_schedule)
from paco_jax.types import GovernorState, Proposal, ProposalCache, Schedule, ShieldInput, ShieldState, Trace

Array = jax.Array


def _const(value, dtype):
    return jnp.asarray(value, dtype=dtype)




def default_dtype():
    """float32, or float64 under `jax_enable_x64`."""
    return jnp.zeros(()).dtype


# ----------------------------------------------------------------------------------------------- init

def shield_init(config: ShieldConfig, dtype=None) -> ShieldState:
    """Initial state: the recovery schedule applied, tank at E_0, no proposal cached, governor safe."""
    dtype = dtype or default_dtype()
    zeros6 = jnp.zeros(6, dtype)
    theta = Schedule(_const(config.recovery_mass, dtype), _const(config.recovery_damping, dtype),
                     _const(config.recovery_stiffness, dtype))
    cache = ProposalCache(valid=jnp.asarray(False), theta=theta, binding=jnp.int32(-1), target_offset=jnp.zeros(3, dtype),
                          stage=jnp.int32(0),
                          recovery_cue=jnp.asarray(False), issued_s=_const(-jnp.inf, dtype),
                          context_id=jnp.int32(-1), source_id=jnp.int32(-1))
    governor = GovernorState(mode=jnp.int32(GovernorMode.SAFE), latch_remaining_s=_const(0, dtype),
                             hold_elapsed_s=_const(0, dtype), lateral_impulse=_const(0, dtype),
                             torque_impulse=_const(0, dtype), last_force=jnp.zeros(3, dtype),
                             has_last_force=jnp.asarray(False))
    return ShieldState(theta=theta, tank_energy=_const(config.tank_initial, dtype), stage=jnp.int32(0),
                       binding=jnp.int32(-1), target_offset=jnp.zeros(3, dtype), cache=cache, governor=governor,
                       prev_position=zeros6, prev_wrench=zeros6,
                       prev_velocity=zeros6, has_prev=jnp.asarray(False), terminated=jnp.asarray(False))


def missing_proposal(dtype=None) -> Proposal:
    """The proposal value for "nothing arrived this sample"."""
    dtype = dtype or default_dtype()
    nan6 = jnp.full(6, jnp.nan, dtype)
    return Proposal(present=jnp.asarray(False), binding=jnp.int32(-1), target_offset=jnp.full(3, jnp.nan, dtype),
                    stage=jnp.int32(0),
                    recovery_cue=jnp.asarray(False), theta=Schedule(nan6, nan6, nan6),
                    issued_s=_const(jnp.nan, dtype), received_s=_const(jnp.nan, dtype),
                    context_id=jnp.int32(-1), binding_valid=jnp.asarray(False), source_id=jnp.int32(-1))


# --------------------------------------------------------------------------------------- projection



def drop_short_mass_jumps(config: ShieldConfig, theta: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Where the margin, evaluated in floating point, is short, keep the previous mass (no jump).

    Then rho = 2 D >= 2 d_margin holds exactly for any D in the box, so rounding never yields a violation.
    """
    short = margin(theta.mass, theta.damping, theta_prev.mass, dt_s) < 2 * _const(config.d_margin, theta.mass.dtype)
    return theta._replace(mass=jnp.where(short, theta_prev.mass, theta.mass))


def fit_mass_to_margin(config: ShieldConfig, theta: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Where the margin is short, cut the positive mass jump to what the damping backs (Alg. 2, line 10).

    The largest jump D backs is 2 dt (D - d_margin); the cut stays a few ulp of the terms inside it, so that
    the margin as evaluated in floating point holds too. Where rounding still leaves it short, the jump is
    dropped (`drop_short_mass_jumps`), which holds exactly.
    """
    dtype = theta.mass.dtype
    d_margin = _const(config.d_margin, dtype)
    eps = _const(jnp.finfo(dtype).eps, dtype)
    supported = 2 * dt_s * (theta.damping - d_margin)
    allowance = 2 * eps * (jnp.abs(theta_prev.mass) + jnp.abs(supported) + 2 * dt_s * theta.damping)
    cut = theta_prev.mass + jnp.maximum(supported - allowance, 0)
    short = margin(theta.mass, theta.damping, theta_prev.mass, dt_s) < 2 * d_margin
    mass = jnp.where(short, jnp.minimum(theta.mass, cut), theta.mass)
    return drop_short_mass_jumps(config, theta._replace(mass=mass), theta_prev, dt_s)


def project(config: ShieldConfig, theta0: Schedule, theta_prev: Schedule, dt_s) -> Schedule:
    """Alg. 2: clip into the boxes, then per axis raise damping, then cut the positive mass jump.

    `dt_s` must be positive and finite (the caller substitutes the nominal period for an invalid dt).
    """
    theta = clip_to_box(config, theta0) if config.enable_box else theta0
    if not config.enable_margin:
        return theta
    dtype = theta_prev.mass.dtype
    d_margin = _const(config.d_margin, dtype)
    eps = _const(jnp.finfo(dtype).eps, dtype)
    mass, damping = theta.mass, theta.damping
    jump = mass - theta_prev.mass
    short = margin(mass, damping, theta_prev.mass, dt_s) < 2 * d_margin
    # Raise damping to d_margin + jump / (2 dt), within the box, plus a few ulp of the terms of the margin so
    # that the margin also holds as evaluated in floating point.
    needed = d_margin + jump / (2 * dt_s)
    needed = needed + 4 * eps * (jnp.abs(needed) + jnp.abs(mass) / (2 * dt_s))
    raised = jnp.minimum(_const(config.damping_max, dtype), jnp.maximum(damping, needed))
    damping = jnp.where(short, raised, damping)
    # Then cut the positive mass jump to what the damping supports.
    return fit_mass_to_margin(config, Schedule(mass, damping, theta.stiffness), theta_prev, dt_s)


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
    dtype = tank_energy.dtype
    tank_min, tank_max = _const(config.tank_min, dtype), _const(config.tank_max, dtype)
    alpha = _const(config.alpha, dtype)
    energy_pre = jnp.minimum(tank_max, tank_energy + credit)
    charge = active_storage(theta_pass, theta_prev, position_envelope, velocity_envelope)
    if config.enable_tank:
        available = jnp.maximum(energy_pre - tank_min, 0)
        safe_charge = jnp.where(charge > 0, charge, 1)
        beta = jnp.where(charge > 0, jnp.minimum(1, available / (alpha * safe_charge)), 1).astype(dtype)
        # Clamp only absorbs rounding: alpha beta A <= E^- - E_min holds in exact arithmetic.
        energy = jnp.clip(energy_pre - alpha * beta * charge, tank_min, tank_max)
    elif config.enable_tank_accounting:
        beta = jnp.ones((), dtype)
        energy = energy_pre - alpha * charge
    else:
        beta = jnp.ones((), dtype)
        energy = tank_energy
    # beta = 1 applies theta_pass as it is (re-rounding it through the interpolation could undo the margin).
    theta = jax.tree.map(lambda new, old: jnp.where(beta == 1, new, old + beta * (new - old)), theta_pass,
                         theta_prev)
    return TankResult(theta, energy, beta, charge, credit)


# ----------------------------------------------------------------------------------------- recovery

def recovery(config: ShieldConfig, theta_prev: Schedule, intervention) -> Schedule:
    """Recovery map R (Sec. Guarded Execution): move toward a safe schedule without adding storage.

    Mass is kept or reduced, damping kept or raised, stiffness kept or lowered, each toward its target by
    a fraction per sample. `intervention` (hold/retreat/stop) uses the hold targets at `hold_rate`;
    otherwise (a gate rejection) the recovery targets at `recovery_rate`.
    """
    dtype = theta_prev.mass.dtype

    def pick(hold_value, recovery_value):
        return jnp.where(intervention, _const(hold_value, dtype), _const(recovery_value, dtype))

    rate = pick(config.hold_rate, config.recovery_rate)
    mass_target = pick(config.hold_mass, config.recovery_mass)
    damping_target = pick(config.hold_damping, config.recovery_damping)
    stiffness_target = pick(config.hold_stiffness, config.recovery_stiffness)
    return Schedule(
        mass=theta_prev.mass - rate * jnp.maximum(theta_prev.mass - mass_target, 0),
        damping=theta_prev.damping + rate * jnp.maximum(damping_target - theta_prev.damping, 0),
        stiffness=theta_prev.stiffness - rate * jnp.maximum(theta_prev.stiffness - stiffness_target, 0),
    )


# ----------------------------------------------------------------------------------------- governor

class GovernorResult(NamedTuple):
    state: GovernorState
    mode: Array  # int32 GovernorMode h_k
    events: Array  # int32 GovernorEvent mask
    velocity_scale: Array


def _mode_table(config: ShieldConfig, field: str, dtype):
    """Per-mode constant, indexed by GovernorMode (SAFE, SOFT, IMPACT, RETREAT, HOLD, STOP)."""
    if field == "scale":
        values = (1.0, config.soft_velocity_scale, config.impact_velocity_scale, config.retreat_velocity_scale,
                  0.0, 0.0)
    else:
        values = (0.0, config.soft_dwell_s, config.impact_dwell_s, config.retreat_dwell_s, 0.0, 0.0)
    return jnp.asarray(values, dtype)


def governor_step(config: ShieldConfig, governor: GovernorState, wrench, wrench_stamp_s, state_ok, dt_ok,
                  time_s, dt_s) -> GovernorResult:
    """Force/torque governor: events from the wrench, then the latched mode and its velocity scale.

    Instantaneous level (highest wins): STOP for a hard force/torque, an invalid state or dt, or a hold
    longer than `stale_command_s`; HOLD for a stale, future-dated or non-finite wrench; RETREAT for an
    impulse over its limit; IMPACT for an impact rate over its limit; SOFT for a soft force/torque.
    A mode stays latched for its dwell after its last triggering sample; STOP is absorbing.
    `dt_s` must be valid here (the caller substitutes the nominal period when `dt_ok` is False).
    """
    dtype = governor.lateral_impulse.dtype
    c = lambda v: _const(v, dtype)  # noqa: E731
    age = time_s - wrench_stamp_s
    wrench_finite = jnp.all(jnp.isfinite(wrench))
    wrench_fresh = jnp.isfinite(age) & (age >= 0) & (age <= c(config.stale_wrench_s))
    wrench_ok = wrench_finite & wrench_fresh
    w = jnp.where(wrench_ok, wrench, 0)
    lateral = jnp.sqrt(w[0] ** 2 + w[1] ** 2)
    torque = jnp.sqrt(jnp.sum(w[3:] ** 2))
    decay = jnp.exp(-dt_s / c(config.impulse_window_s))
    lateral_impulse = jnp.where(wrench_ok, decay * governor.lateral_impulse + lateral * dt_s,
                                governor.lateral_impulse)
    torque_impulse = jnp.where(wrench_ok, decay * governor.torque_impulse + torque * dt_s,
                               governor.torque_impulse)
    force = w[:3]
    rate_valid = wrench_ok & governor.has_last_force
    impact_rate = jnp.where(rate_valid, jnp.sqrt(jnp.sum((force - governor.last_force) ** 2)) / dt_s, 0)

    def bit(condition, flag):
        return jnp.where(condition, jnp.int32(flag), jnp.int32(0))

    hard = (lateral > c(config.hard_lateral_force_n)) | (torque > c(config.hard_torque_nm))
    impulse = (lateral_impulse > c(config.lateral_impulse_ns)) | (torque_impulse > c(config.torque_impulse_nms))
    impact = impact_rate > c(config.impact_rate_n_per_s)
    soft = (lateral > c(config.soft_lateral_force_n)) | (torque > c(config.soft_torque_nm))
    stale = ~wrench_fresh
    held = stale | ~wrench_finite
    hold_elapsed = jnp.where(held, governor.hold_elapsed_s + dt_s, 0).astype(dtype)
    hold_timeout = hold_elapsed > c(config.stale_command_s)
    events = (bit(lateral > c(config.soft_lateral_force_n), GovernorEvent.SOFT_FORCE)
              | bit(torque > c(config.soft_torque_nm), GovernorEvent.SOFT_TORQUE)
              | bit(lateral > c(config.hard_lateral_force_n), GovernorEvent.HARD_FORCE)
              | bit(torque > c(config.hard_torque_nm), GovernorEvent.HARD_TORQUE)
              | bit(lateral_impulse > c(config.lateral_impulse_ns), GovernorEvent.FORCE_IMPULSE)
              | bit(torque_impulse > c(config.torque_impulse_nms), GovernorEvent.TORQUE_IMPULSE)
              | bit(impact, GovernorEvent.IMPACT)
              | bit(stale, GovernorEvent.WRENCH_STALE)
              | bit(~wrench_finite, GovernorEvent.WRENCH_NONFINITE)
              | bit(~state_ok, GovernorEvent.STATE_INVALID)
              | bit(~dt_ok, GovernorEvent.DT_INVALID)
              | bit(hold_timeout, GovernorEvent.HOLD_TIMEOUT))
    level = jnp.select(
        [hard | ~state_ok | ~dt_ok | hold_timeout, held, impulse, impact, soft],
        [jnp.int32(m) for m in (GovernorMode.STOP, GovernorMode.HOLD, GovernorMode.RETREAT, GovernorMode.IMPACT,
                                GovernorMode.SOFT)],
        jnp.int32(GovernorMode.SAFE))
    dwell = _mode_table(config, "dwell", dtype)
    remaining = governor.latch_remaining_s - dt_s
    escalate = level >= governor.mode
    keep = ~escalate & (remaining > 0)
    mode = jnp.where(keep, governor.mode, level)
    mode = jnp.where(governor.mode == GovernorMode.STOP, jnp.int32(GovernorMode.STOP), mode)
    latch_remaining = jnp.where(keep, remaining, dwell[level]).astype(dtype)
    new_state = GovernorState(mode=mode, latch_remaining_s=latch_remaining, hold_elapsed_s=hold_elapsed,
                              lateral_impulse=lateral_impulse.astype(dtype),
                              torque_impulse=torque_impulse.astype(dtype),
                              last_force=jnp.where(wrench_ok, force, governor.last_force),
                              has_last_force=wrench_ok)
    return GovernorResult(new_state, mode, events, _mode_table(config, "scale", dtype)[mode])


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
    p, now = inputs.proposal, inputs.time_s
    dtype = now.dtype if hasattr(now, "dtype") else default_dtype()
    c = lambda v: _const(v, dtype)  # noqa: E731
    finite = (schedule_finite(p.theta) & jnp.all(jnp.isfinite(p.target_offset)) & jnp.isfinite(p.issued_s)
              & jnp.isfinite(p.received_s))
    age = now - p.issued_s
    fresh = age <= c(config.stale_proposal_s)
    latency = p.received_s - p.issued_s
    timing = (latency >= 0) & (latency <= c(config.service_timeout_s)) & (p.received_s <= now)
    binding_in_range = (p.binding >= 0) & (p.binding < inputs.num_bindings)
    binding_unlocked = (state.binding < 0) | (state.stage < config.binding_lock_stage)
    offset_ok = jnp.all(jnp.abs(p.target_offset) <= c(config.max_target_offset_m))  # False for NaN
    binding_ok = (p.binding_valid & binding_in_range & offset_ok
                  & (binding_unlocked | (p.binding == state.binding)))
    context_ok = (p.context_id == inputs.context_id) & (p.stage >= 0) & (p.stage < config.num_stages)

    def bit(condition, flag):
        return jnp.where(condition, jnp.int32(flag), jnp.int32(0))

    checked = (bit(~finite, GateReason.NONFINITE) | bit(~fresh, GateReason.STALE) | bit(~timing, GateReason.TIMING)
               | bit(~binding_ok, GateReason.BINDING) | bit(~context_ok, GateReason.CONTEXT))
    cache = state.cache
    cache_age = now - cache.issued_s
    cache_fresh = cache.valid & (cache_age <= c(config.stale_proposal_s)) & (cache.context_id == inputs.context_id)
    missing_reasons = GateReason.MISSING | bit(cache.valid & ~cache_fresh, GateReason.STALE)
    reasons = jnp.where(p.present, checked, missing_reasons)
    accepted = p.present & ((reasons == 0) | (not config.enable_gate))
    latched = ~p.present & cache_fresh
    new_cache = ProposalCache(valid=cache.valid | accepted,
                              theta=where_schedule(accepted, p.theta, cache.theta),
                              binding=jnp.where(accepted, p.binding, cache.binding),
                              target_offset=jnp.where(accepted, p.target_offset, cache.target_offset),
                              stage=jnp.where(accepted, p.stage, cache.stage),
                              recovery_cue=jnp.where(accepted, p.recovery_cue, cache.recovery_cue),
                              issued_s=jnp.where(accepted, p.issued_s, cache.issued_s),
                              context_id=jnp.where(accepted, p.context_id, cache.context_id),
                              source_id=jnp.where(accepted, p.source_id, cache.source_id))
    return GateResult(accepted, latched, reasons.astype(jnp.int32), context_ok, binding_ok, new_cache,
                      jnp.where(p.present, age, cache_age))


# --------------------------------------------------------------------------------------- shield step

def state_valid(config: ShieldConfig, position, velocity, state_stamp_s, time_s):
    """A3 and freshness: finite pose/velocity inside the configured limits, estimated recently."""
    dtype = position.dtype
    age = time_s - state_stamp_s
    return (jnp.all(jnp.isfinite(position)) & jnp.all(jnp.isfinite(velocity))
            & jnp.all(jnp.abs(position) <= _const(config.position_limit, dtype))
            & jnp.all(jnp.abs(velocity) <= _const(config.velocity_limit, dtype))
            & jnp.isfinite(age) & (age >= 0) & (age <= _const(config.stale_state_s, dtype)))




def checked_sample(config: ShieldConfig, inputs: ShieldInput, dtype):
    """The sample's clock, dt and port state as a runtime may use them: `(time_s, dt_ok, dt_s, state_ok,
    position, velocity)`; an invalid dt is replaced by the nominal period, an invalid state by zeros."""
    time_s = jnp.asarray(inputs.time_s, dtype)
    dt_raw = jnp.asarray(inputs.dt_s, dtype)
    dt_ok = (jnp.isfinite(dt_raw) & (dt_raw > 0) & (dt_raw <= _const(config.stale_command_s, dtype))
             & jnp.isfinite(time_s))
    dt_s = jnp.where(dt_ok, dt_raw, _const(config.dt_s, dtype))
    state_ok = state_valid(config, inputs.position, inputs.velocity, inputs.state_stamp_s, time_s)
    return (time_s, dt_ok, dt_s, state_ok, jnp.where(state_ok, inputs.position, 0),
            jnp.where(state_ok, inputs.velocity, 0))


def shield_step(config: ShieldConfig, state: ShieldState, inputs: ShieldInput):
    """One control sample: gate -> governor/recovery -> project -> tank. Returns `(state, trace)`.

    The applied schedule `trace.theta` is the only thing that may reach the admittance port; with
    `velocity_scale` it is all the port needs. On an invalid dt (<= 0, non-finite, or longer than the
    stale-command limit) the governor stops and the previous schedule is held unchanged.
    """
    dtype = state.tank_energy.dtype
    c = lambda v: _const(v, dtype)  # noqa: E731
    time_s, dt_ok, dt_s, state_ok, position, velocity = checked_sample(config, inputs, dtype)
    theta_prev = state.theta

    # Alg. 1: gate, then the governor, then the candidate.
    gated = gate(config, state, inputs._replace(time_s=time_s))
    governed = governor_step(config, state.governor, inputs.wrench, inputs.wrench_stamp_s, state_ok, dt_ok,
                             time_s, dt_s)
    mode = governed.mode
    intervention = mode >= GovernorMode.RETREAT
    proposal = inputs.proposal
    use_proposal = ~intervention & gated.accepted
    use_latch = ~intervention & ~gated.accepted & gated.latched
    recovered = recovery(config, theta_prev, intervention)
    theta0 = where_schedule(use_proposal, proposal.theta,
                             where_schedule(use_latch, state.cache.theta, recovered))
    candidate = jnp.select([intervention, use_proposal, use_latch],
                           [jnp.int32(CandidateKind.GOVERNOR), jnp.int32(CandidateKind.FRESH),
                            jnp.int32(CandidateKind.LATCHED)], jnp.int32(CandidateKind.RECOVERY))
    cue = jnp.where(use_proposal, proposal.recovery_cue, use_latch & state.cache.recovery_cue)
    # Forward stage transitions only from a fresh accepted proposal with the governor safe and no cue.
    proposed_stage = jnp.where(gated.accepted, proposal.stage, state.stage)
    advance_ok = gated.accepted & (mode == GovernorMode.SAFE) & ~proposal.recovery_cue
    stage = jnp.where((proposed_stage > state.stage) & ~advance_ok, state.stage, proposed_stage).astype(jnp.int32)
    binding = jnp.where(gated.accepted, proposal.binding, state.binding).astype(jnp.int32)
    target_offset = jnp.where(gated.accepted, proposal.target_offset, state.target_offset).astype(dtype)

    # Alg. 2 and 3.
    theta_pass = project(config, theta0, theta_prev, dt_s)
    position_envelope = jnp.abs(position) + c(config.position_pad)
    velocity_envelope = jnp.abs(velocity) + c(config.velocity_pad)
    credit = damping_credit(theta_prev, velocity, dt_s)
    tank = tank_update(config, theta_pass, theta_prev, state.tank_energy, credit, position_envelope,
                       velocity_envelope)
    theta = tank.theta
    # The convex interpolation keeps the boxes and the (affine) margin; these two lines absorb rounding only.
    if config.enable_box:
        theta = clip_to_box(config, theta)
    if config.enable_margin:
        theta = fit_mass_to_margin(config, theta, theta_prev, dt_s)
    theta = where_schedule(dt_ok, theta, theta_prev)
    energy = jnp.where(dt_ok, tank.tank_energy, state.tank_energy)
    credit = jnp.where(dt_ok, credit, 0)
    charge = jnp.where(dt_ok, tank.tank_charge, 0)
    beta = jnp.where(dt_ok, tank.beta, 1).astype(dtype)

    switch_storage = storage(theta, position, velocity) - storage(theta_prev, position, velocity)
    storage_slack = credit - (switch_storage + energy - state.tank_energy)
    # Eq. 6 over the interval [k-1, k] with the wrench the port integrated it with: F_{k-1}, this shield's input
    # at the previous sample (a non-finite one held the port, booked as 0).
    residual_valid = state.has_prev & state_ok & dt_ok
    residual = jnp.where(
        residual_valid,
        fixed_parameter_residual(theta_prev, state.prev_position, state.prev_velocity, position, velocity,
                                 state.prev_wrench, dt_s), 0)
    wrench_now = jnp.where(jnp.all(jnp.isfinite(inputs.wrench)), inputs.wrench, 0).astype(dtype)
    terminated = state.terminated | (mode == GovernorMode.STOP)
    source_id = jnp.select([use_proposal, use_latch], [proposal.source_id, state.cache.source_id], jnp.int32(-1))

    new_state = ShieldState(theta=theta, tank_energy=energy, stage=stage, binding=binding,
                            target_offset=target_offset, cache=gated.cache,
                            governor=governed.state, prev_position=position, prev_velocity=velocity,
                            prev_wrench=wrench_now, has_prev=state_ok & dt_ok, terminated=terminated)
    trace = Trace(source_id=source_id.astype(jnp.int32), candidate=candidate, accepted=gated.accepted,
                  latched=use_latch, gate_reasons=gated.reasons, freshness_s=gated.age_s.astype(dtype),
                  context_ok=gated.context_ok, binding_ok=gated.binding_ok,
                  recovery=(candidate >= CandidateKind.RECOVERY) | cue, residual=residual.astype(dtype),
                  beta=beta, tank_energy=energy, tank_charge=charge, damping_credit=credit,
                  storage_slack=storage_slack, theta=theta,
                  margin_min=jnp.min(margin(theta.mass, theta.damping, theta_prev.mass, dt_s)),
                  governor_mode=mode, governor_events=governed.events, velocity_scale=governed.velocity_scale,
                  stage=stage, binding=binding, target_offset=target_offset, dt_ok=dt_ok, terminated=terminated)
    return new_state, trace
