"""The unshielded runtime the classical baselines run under: `direct_step`, a drop-in for `shield_step`.

A classical controller (fixed or rule admittance, a passivity observer, an energy-tank controller, force
scheduling) is compared as published: no PaCo gate, projection, tank or recovery map. What every controller
on the same workcell still has is kept, with the shield's own numbers:

- the parameter box (actuator limits): the proposed schedule is clipped into it;
- the force/torque governor as a monitor with the same thresholds: its events are recorded, and only the
  workcell's safety rules act on them (hard force/torque, an invalid state or dt, or a hold longer than the
  stale-command limit -> safety stop; a stale or non-finite wrench -> hold, velocity 0). There is no soft
  slow-down, impact scaling or retreat.

A present proposal with a finite schedule is used whatever its age, timing, binding flag or context; one
that is missing or non-finite keeps the previous schedule (never a non-finite command). Stage and binding
are taken from a usable proposal when they are in range (the binding's target offset when it is within the
shield's `max_target_offset_m` too).

The trace has the shield's layout, so the same audit runs on every controller: `margin_min` (Eq. 3) and
`storage_slack` (Eq. 7). A controller with its own energy tank reports the level after the sample
(`tank_energy`, finite) and the audit books it as E_k; without one (NaN) E stays constant, so any storage a
schedule switch injects beyond the damping credit shows as a negative slack. This is the JAX twin of
`hardware.loop.EnergyTankSupervisor` without the tank, which there lives in the supervisor.
"""

from __future__ import annotations

import jax.numpy as jnp

from paco_jax.config import CandidateKind, GateReason, GovernorMode, ShieldConfig
from paco_jax.energy import clip_to_box, damping_credit, margin, schedule_finite, storage, where_schedule
from paco_jax.shield import checked_sample, governor_step
from paco_jax.types import ShieldInput, ShieldState, Trace


def direct_step(config: ShieldConfig, state: ShieldState, inputs: ShieldInput, tank_energy=jnp.nan):
    """One control sample without the shield (see the module docstring). Returns `(state, trace)`."""
    dtype = state.tank_energy.dtype
    time_s, dt_ok, dt_s, state_ok, position, velocity = checked_sample(config, inputs, dtype)
    theta_prev = state.theta

    governed = governor_step(config, state.governor, inputs.wrench, inputs.wrench_stamp_s, state_ok, dt_ok,
                             time_s, dt_s)
    mode = governed.mode
    stop = state.terminated | (mode == GovernorMode.STOP)
    proposal = inputs.proposal
    usable = proposal.present & schedule_finite(proposal.theta)
    theta = where_schedule(usable & dt_ok & ~stop, clip_to_box(config, proposal.theta), theta_prev)
    stage_ok = usable & (proposal.stage >= 0) & (proposal.stage < config.num_stages)
    binding_ok = usable & (proposal.binding >= 0) & (proposal.binding < inputs.num_bindings)
    stage = jnp.where(stage_ok, proposal.stage, state.stage).astype(jnp.int32)
    binding = jnp.where(binding_ok, proposal.binding, state.binding).astype(jnp.int32)
    offset_ok = binding_ok & jnp.all(jnp.abs(proposal.target_offset) <= config.max_target_offset_m)
    target_offset = jnp.where(offset_ok, proposal.target_offset, state.target_offset).astype(dtype)
    velocity_scale = jnp.where(stop | (mode == GovernorMode.HOLD), 0, 1).astype(dtype)

    reported = jnp.asarray(tank_energy, dtype)
    energy = jnp.where(jnp.isfinite(reported) & dt_ok, reported, state.tank_energy)
    credit = jnp.where(dt_ok, damping_credit(theta_prev, velocity, dt_s), 0)
    switch_storage = storage(theta, position, velocity) - storage(theta_prev, position, velocity)
    storage_slack = credit - (switch_storage + energy - state.tank_energy)
    reasons = jnp.where(proposal.present, jnp.where(usable, 0, GateReason.NONFINITE), GateReason.MISSING)

    new_state = state._replace(theta=theta, tank_energy=energy, stage=stage, binding=binding, target_offset=target_offset,
                               governor=governed.state, prev_position=position, prev_velocity=velocity,
                               prev_wrench=jnp.where(jnp.all(jnp.isfinite(inputs.wrench)), inputs.wrench, 0).astype(dtype),
                               has_prev=state_ok & dt_ok, terminated=stop)
    trace = Trace(source_id=jnp.where(usable, proposal.source_id, -1).astype(jnp.int32),
                  candidate=jnp.where(usable, CandidateKind.FRESH, CandidateKind.LATCHED).astype(jnp.int32),
                  accepted=usable, latched=~usable, gate_reasons=reasons.astype(jnp.int32),
                  freshness_s=jnp.where(proposal.present, time_s - proposal.issued_s, jnp.nan).astype(dtype),
                  context_ok=jnp.asarray(True), binding_ok=binding_ok, recovery=jnp.asarray(False),
                  residual=jnp.zeros((), dtype), beta=jnp.ones((), dtype), tank_energy=energy,
                  tank_charge=jnp.maximum(switch_storage, 0).astype(dtype), damping_credit=credit.astype(dtype),
                  storage_slack=storage_slack.astype(dtype), theta=theta,
                  margin_min=jnp.min(margin(theta.mass, theta.damping, theta_prev.mass, dt_s)),
                  governor_mode=mode, governor_events=governed.events, velocity_scale=velocity_scale,
                  stage=stage, binding=binding, target_offset=target_offset, dt_ok=dt_ok, terminated=stop)
    return new_state, trace
