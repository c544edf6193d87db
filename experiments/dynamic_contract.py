"""Theorem 1 on dynamics: the admittance port integrating Eq. 1 against a contact, under adversarial proposals.

Owns the dynamic sequences that `paco_jax.audit` checks sample by sample: the contact (`SequenceParams`,
`sample_sequence_params`, `contact_force`), the adversarial proposal streams (`proposal_at`), the ports
(`backward_euler_port`, which is `paco_jax.admittance.admittance_step`; the non-passive `forward_euler_port`
and `late_schedule_port`, negative controls of the residual check), one scanned run (`run_sequence`), the
batched counts (`dynamic_counts`) and the conditions of Table 1 (top), dynamic part (`DYNAMIC_CONDITIONS`).

One sample k of a run (`run_sequence`), in the timing convention of the paper's proof:

1. the port is at (x_k, v_k), reached by integrating [k-1, k] (length dt_k) with theta_{k-1} and the
   wrench of k-1; the contact force F_k at (x_k, v_k) is computed;
2. the shield sees the measured F_k (possibly corrupted), x_k, v_k, dt_k and the proposal of k, and
   applies theta_k (`shield_step`);
3. the sample is audited (`paco_jax.audit.samples_from_records`, then `audit_sample`) with the port's own
   interval record (x_{k-1}, v_{k-1}, the wrench it integrated);
4. dt_{k+1} is drawn and the port integrates [k, k+1] with theta_k, the measured F_k and the governor's
   velocity scale.

The environment, per sequence (all ranges uniform unless log-uniform, "lu"):

* a unilateral wall on z at z_w in [-0.01, 0.01] m: F_z = max(k_w (z_w - z) - c_w v_z, 0) while penetrating,
  k_w lu [300, 3e4] N/m, c_w in [0, 40] N s/m; in 60 % of the sequences it vanishes (a release) at a
  random step between 20 % and 80 % of the run;
* stick-slip (Coulomb) friction on x and y while in contact: a stick spring k_t lu [1e3, 2e4] N/m to an
  anchor, saturated at mu F_z (mu in [0.05, 0.9]), the anchor dragged along while slipping;
* an operator's hand, a spring-damper to a moving target: k_h lu [30, 300] N/m (0.3-3 N m/rad), damping
  0-5 N s/m (0-0.05 N m s/rad), the target oscillating (amplitude up to 3 cm / 0.15 rad, 0.2-6 Hz) about a
  point below the wall (it presses into it), so forces stay finite and the port inside its limits;
* per 0.5 s segment one measurement event: none (50 %), a NaN wrench burst (10 %), a stale wrench burst
  (10 %: HOLD), a soft lateral force spike of 16-22 N (15 %: SOFT, and impulse RETREATs where it lasts),
  a z impact of 30-70 N (15 %: IMPACT), each 1-10 samples long; the spikes are real forces on the port;
* in 4 % of the sequences a 30 N lateral blow (a hard event: the governor stops, the rest is terminated);
* dt_k = 4 ms x U(0.95, 1.05), a missed deadline (8 ms) in 1 %.

Proposal streams, one kind per 0.5 s segment: mass steps and stiffness steps (low <-> high at every new
proposal, 50 Hz), oscillating M and K (every sample, 0.5-60 Hz, through twice the port's natural
frequency), a state-feedback pump (every sample: M high while x v > 0, K high while x v < 0, the
worst-case energy injection of a parameter switch), random schedules far outside the box (negative,
x1e6), a proposal latched for the whole segment (latched, then stale: recovery), stale proposals (0.35-2 s
old), and NaN entries or a wrong context. Damping is low (5-40) in 80 % of the segments, so mass steps
are margin-short and the tank binds.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from paco_jax.admittance import admittance_step
from paco_jax.audit import (AuditCounts, PortRecord, audit_sample, count_violations,
                            samples_from_records)
from paco_jax.config import CandidateKind, GovernorMode, ShieldConfig
from paco_jax.shield import missing_proposal, shield_init, shield_step
from paco_jax.types import Proposal, Schedule, ShieldInput

CONTEXT_ID = 7
NUM_BINDINGS = 3
SEGMENT = 125  # samples per proposal-stream / measurement-event segment (0.5 s)
NUM_KINDS = 8
(MASS_STEPS, STIFFNESS_STEPS, OSCILLATING, PUMP, OUT_OF_BOX, LATCHED, STALE, NONFINITE) = range(NUM_KINDS)
KIND_NAMES = ("mass steps", "stiffness steps", "oscillating", "pump", "out of box", "latched", "stale",
              "NaN or wrong context")


# ------------------------------------------------------------------------------------ environment

class SequenceParams(NamedTuple):
    """One sequence's contact, hand and event parameters (see the module docstring)."""

    key: jax.Array  # the sequence's key (segments and steps fold into it)
    wall_z: jax.Array
    wall_stiffness: jax.Array
    wall_damping: jax.Array
    friction: jax.Array  # mu
    stick_stiffness: jax.Array
    release_step: jax.Array  # int32: the wall vanishes from here (beyond the run: never)
    blow_step: jax.Array  # int32: the hard 30 N lateral blow (beyond the run: never)
    hand_stiffness: jax.Array  # (6,)
    hand_damping: jax.Array  # (6,)
    hand_center: jax.Array  # (6,)
    hand_amplitude: jax.Array  # (6,)
    hand_frequency: jax.Array  # (6,) Hz
    hand_phase: jax.Array  # (6,)
    position0: jax.Array  # (6,) the port's initial offset


def _lerp(u, low, high):
    return low + u * (high - low)


def _log_lerp(u, low, high):
    return jnp.exp(_lerp(u, jnp.log(low), jnp.log(high)))


def _split6(u, translation, rotation):
    """A (6,) vector: the first three entries from `translation(u)`, the last three from `rotation(u)`."""
    return jnp.concatenate([translation(u[:3]), rotation(u[3:])])


def sample_sequence_params(key, steps: int, dtype) -> SequenceParams:
    """A sequence's environment, drawn from `key` (see the module docstring for the ranges)."""
    u = jax.random.uniform(jax.random.fold_in(key, 0), (64,), dtype)
    wall_z = _lerp(u[0], -0.01, 0.01)
    release = jnp.where(u[5] < 0.6, (_lerp(u[6], 0.2, 0.8) * steps).astype(jnp.int32), jnp.int32(steps + 1))
    blow = jnp.where(u[7] < 0.04, (_lerp(u[8], 0.3, 0.95) * steps).astype(jnp.int32), jnp.int32(steps + 1))
    center = _split6(u[21:27], lambda w: _lerp(w, -0.02, 0.02), lambda w: _lerp(w, -0.1, 0.1))
    center = center.at[2].set(wall_z - _lerp(u[27], 0.003, 0.03))
    return SequenceParams(
        key=key, wall_z=wall_z, wall_stiffness=_log_lerp(u[1], 300.0, 3e4), wall_damping=_lerp(u[2], 0.0, 40.0),
        friction=_lerp(u[3], 0.05, 0.9), stick_stiffness=_log_lerp(u[4], 1e3, 2e4), release_step=release,
        blow_step=blow,
        hand_stiffness=_split6(u[9:15], lambda w: _log_lerp(w, 30.0, 300.0), lambda w: _log_lerp(w, 0.3, 3.0)),
        hand_damping=_split6(u[15:21], lambda w: _lerp(w, 0.0, 5.0), lambda w: _lerp(w, 0.0, 0.05)),
        hand_center=center,
        hand_amplitude=_split6(u[28:34], lambda w: _lerp(w, 0.0, 0.03), lambda w: _lerp(w, 0.0, 0.15)),
        hand_frequency=_lerp(u[34:40], 0.2, 6.0), hand_phase=_lerp(u[40:46], 0.0, 2 * jnp.pi),
        position0=_split6(u[46:52], lambda w: _lerp(w, -0.01, 0.01), lambda w: _lerp(w, -0.05, 0.05)))


class ContactState(NamedTuple):
    anchor: jax.Array  # (2,) stick anchor of the lateral friction
    in_contact: jax.Array  # bool: the wall pushed at the last evaluation
    slipping: jax.Array  # bool: the friction saturated at the last evaluation


def contact_force(params: SequenceParams, contact: ContactState, position, velocity, time_s, step, external):
    """The wrench on the port at (x, v): wall, friction, hand and `external` (the events' spikes)."""
    dtype = position.dtype
    wall_on = step < params.release_step
    penetration = params.wall_z - position[2]
    normal = jnp.where(wall_on & (penetration > 0),
                       jnp.maximum(params.wall_stiffness * penetration - params.wall_damping * velocity[2], 0), 0)
    lateral = position[:2]
    trial = -params.stick_stiffness * (lateral - contact.anchor)
    limit = params.friction * normal
    size = jnp.sqrt(jnp.sum(trial**2))
    slipping = size > limit
    scale = jnp.where(slipping, limit / jnp.where(size > 0, size, 1), 1)
    friction = trial * scale
    # Slipping drags the anchor so that the stick spring carries exactly the friction limit; out of contact
    # the anchor follows the port (the next touch sticks where it lands).
    anchor = jnp.where(normal > 0, lateral + friction / (-params.stick_stiffness), lateral)
    target = params.hand_center + params.hand_amplitude * jnp.sin(
        2 * jnp.pi * params.hand_frequency * time_s + params.hand_phase)
    hand = params.hand_stiffness * (target - position) - params.hand_damping * velocity
    wall = jnp.zeros(6, dtype).at[2].set(normal).at[:2].set(friction)
    return hand + wall + external, ContactState(anchor, normal > 0, slipping & (normal > 0))


# -------------------------------------------------------------------------------------- proposals

class Segment(NamedTuple):
    """One segment's proposal-stream and measurement-event parameters."""

    kind: jax.Array  # int32 proposal-stream kind
    event: jax.Array  # int32: 0 none, 1 NaN wrench, 2 stale wrench, 3 soft lateral spike, 4 z impact
    event_start: jax.Array  # int32 sample in the segment
    event_length: jax.Array  # int32
    spike: jax.Array  # (6,) the spike force
    mass_low: jax.Array  # (6,)
    mass_high: jax.Array
    damping: jax.Array
    stiffness_high: jax.Array
    stiffness_low: jax.Array
    frequency: jax.Array  # Hz, of the oscillating kind
    phase: jax.Array


def segment_at(params: SequenceParams, step, dtype) -> Segment:
    """The parameters of the segment that holds `step`."""
    u = jax.random.uniform(jax.random.fold_in(jax.random.fold_in(params.key, 1), step // SEGMENT), (48,), dtype)
    event = jnp.searchsorted(jnp.asarray([0.5, 0.6, 0.7, 0.85], dtype), u[1], side="right").astype(jnp.int32)
    angle = _lerp(u[4], 0.0, 2 * jnp.pi)
    soft = _lerp(u[5], 16.0, 22.0)
    impact = _lerp(u[5], 30.0, 70.0) * jnp.where(u[39] < 0.5, 1, -1)
    spike = jnp.where(event == 3, jnp.zeros(6, dtype).at[0].set(soft * jnp.cos(angle)).at[1].set(soft * jnp.sin(angle)),
                      jnp.zeros(6, dtype).at[2].set(impact))
    damping = jnp.where(u[38] < 0.2, _log_lerp(u[18:24], 40.0, 500.0), _log_lerp(u[18:24], 5.0, 40.0))
    return Segment(kind=jnp.minimum((u[0] * NUM_KINDS).astype(jnp.int32), NUM_KINDS - 1), event=event,
                   event_start=(u[2] * (SEGMENT - 12)).astype(jnp.int32),
                   event_length=1 + (u[3] * 10).astype(jnp.int32), spike=spike,
                   mass_low=_log_lerp(u[6:12], 0.1, 1.0), mass_high=_log_lerp(u[12:18], 2.0, 10.0),
                   damping=damping, stiffness_high=_lerp(u[24:30], 800.0, 2000.0),
                   stiffness_low=_lerp(u[30:36], 0.0, 200.0), frequency=_log_lerp(u[36], 0.5, 60.0),
                   phase=_lerp(u[37], 0.0, 2 * jnp.pi))


def proposal_at(segment: Segment, step, time_s, position, velocity, u, dtype) -> Proposal:
    """The proposal of sample `step` (or a missing one), from the segment's kind; `u` is (24,) uniforms."""
    kind = segment.kind
    toggle = (step // 5) % 2 == 1
    every_fifth = step % 5 == 0
    first = step % SEGMENT == 0
    steps_mass = jnp.where(toggle, segment.mass_high, segment.mass_low)
    steps_stiffness = jnp.where(toggle, segment.stiffness_high, segment.stiffness_low)
    wave = jnp.sin(2 * jnp.pi * segment.frequency * time_s)
    wave_k = jnp.sin(2 * jnp.pi * segment.frequency * time_s + segment.phase)
    power = position * velocity
    out_of_box = Schedule(_log_lerp(u[0:6], 0.03, 30.0), _log_lerp(u[6:12], 1.0, 1500.0),
                          _lerp(u[12:18], -300.0, 3000.0))
    outlier = jnp.where(u[18] < 0.1, -1.0, jnp.where(u[18] < 0.2, 1e6, 1.0))
    out_of_box = out_of_box._replace(mass=out_of_box.mass * jnp.where(u[19] < 0.33, outlier, 1),
                                     damping=out_of_box.damping * jnp.where((u[19] >= 0.33) & (u[19] < 0.66),
                                                                            outlier, 1),
                                     stiffness=out_of_box.stiffness * jnp.where(u[19] >= 0.66, outlier, 1))
    options = [
        Schedule(steps_mass, segment.damping, segment.stiffness_low),  # mass steps
        Schedule(segment.mass_low, segment.damping, steps_stiffness),  # stiffness steps
        Schedule(segment.mass_low + (segment.mass_high - segment.mass_low) * (0.5 + 0.5 * wave), segment.damping,
                 segment.stiffness_low + (segment.stiffness_high - segment.stiffness_low) * (0.5 + 0.5 * wave_k)),
        Schedule(jnp.where(power > 0, segment.mass_high, segment.mass_low), segment.damping,
                 jnp.where(power < 0, segment.stiffness_high, segment.stiffness_low)),  # pump
        out_of_box,
        Schedule(segment.mass_high, segment.damping, segment.stiffness_high),  # latched
        Schedule(jnp.where(power > 0, segment.mass_high, segment.mass_low), segment.damping,
                 jnp.where(power < 0, segment.stiffness_high, segment.stiffness_low)),  # stale pump
        Schedule(steps_mass, segment.damping, steps_stiffness),  # NaN entries / wrong context
    ]
    theta = jax.tree.map(lambda *leaves: jnp.stack(leaves)[kind], *options)
    nan_entries = (kind == NONFINITE) & (u[20] < 0.5)
    nan_mask = jnp.arange(6) == (u[21] * 6).astype(jnp.int32)
    theta = theta._replace(mass=jnp.where(nan_entries & nan_mask, jnp.nan, theta.mass),
                           stiffness=jnp.where(nan_entries & (u[22] < 0.5), jnp.nan, theta.stiffness))
    present = jnp.select([(kind == OSCILLATING) | (kind == PUMP), kind == LATCHED], [True, first], every_fifth)
    age = jnp.where(kind == STALE, _lerp(u[23], 0.35, 2.0), _lerp(u[23], 0.0, 0.04))
    issued = time_s - age
    context = jnp.where((kind == NONFINITE) & ~nan_entries, jnp.int32(CONTEXT_ID + 1), jnp.int32(CONTEXT_ID))
    proposal = Proposal(present=jnp.asarray(present), binding=jnp.int32(0), target_offset=jnp.zeros(3, dtype),
                        stage=jnp.int32(0),
                        recovery_cue=jnp.asarray(False), theta=jax.tree.map(lambda a: a.astype(dtype), theta),
                        issued_s=issued.astype(dtype), received_s=jnp.minimum(issued + 0.01, time_s).astype(dtype),
                        context_id=context, binding_valid=jnp.asarray(True), source_id=kind)
    missing = missing_proposal(dtype)
    return jax.tree.map(lambda a, b: jnp.where(present, a, b), proposal, missing)


# ------------------------------------------------------------------------------------------- ports

class PortStep(NamedTuple):
    position: jax.Array
    velocity: jax.Array
    force: jax.Array  # the wrench actually integrated (zero where the port held for a non-finite one)


Port = Callable[..., PortStep]  # (theta_k, theta_{k-1}, x_k, v_k, wrench, dt, velocity_scale) -> PortStep


def _integrated_force(wrench):
    return jnp.where(jnp.all(jnp.isfinite(wrench)), wrench, 0)


def backward_euler_port(theta, theta_prev, position, velocity, wrench, dt_s, velocity_scale) -> PortStep:
    """The project's port, `paco_jax.admittance.admittance_step`, with theta_k held over [k, k+1]."""
    del theta_prev
    result = admittance_step(theta, position, velocity, wrench, dt_s, velocity_scale)
    return PortStep(result.position, result.velocity, _integrated_force(wrench))


def forward_euler_port(theta, theta_prev, position, velocity, wrench, dt_s, velocity_scale) -> PortStep:
    """A non-passive port (negative control of the residual): explicit Euler, v+ = v + dt (F - D v - K x) / M,
    x+ = x + dt v. With theta held its residual is about +1/2 dt^2 (K^2 x^2 / M + K v^2) > 0."""
    del theta_prev
    force = _integrated_force(wrench)
    mass, damping, stiffness = theta
    new_velocity = velocity_scale * (velocity + dt_s * (force - damping * velocity - stiffness * position) / mass)
    return PortStep(position + dt_s * velocity, new_velocity, force)


def late_schedule_port(theta, theta_prev, position, velocity, wrench, dt_s, velocity_scale) -> PortStep:
    """A port that applies the schedule one sample late (negative control of the residual): it integrates
    [k, k+1] with theta_{k-1} while theta_k is the schedule reported as held there."""
    del theta
    result = admittance_step(theta_prev, position, velocity, wrench, dt_s, velocity_scale)
    return PortStep(result.position, result.velocity, _integrated_force(wrench))


PORTS = {"backward_euler": backward_euler_port, "forward_euler": forward_euler_port,
         "late_schedule": late_schedule_port}


# ------------------------------------------------------------------------------------------- a run

class Coverage(NamedTuple):
    """How often a run met each hard case (counts over the samples; all int32)."""

    soft: jax.Array
    impact: jax.Array
    retreat: jax.Array
    hold: jax.Array
    stop: jax.Array
    fresh: jax.Array
    latched: jax.Array
    recovery: jax.Array
    governor: jax.Array
    tank_limited: jax.Array  # beta < 1
    tank_empty: jax.Array  # E_k within 1e-3 J of E_min
    damping_raised: jax.Array  # an accepted proposal whose damping the projection raised
    mass_cut: jax.Array  # an accepted proposal whose mass jump the projection cut (beta = 1)
    in_contact: jax.Array
    slipping: jax.Array
    released: jax.Array
    kinds: jax.Array  # (NUM_KINDS,) samples per proposal-stream kind


COVERAGE_ZERO = Coverage(*([jnp.int32(0)] * 16), kinds=jnp.zeros(NUM_KINDS, jnp.int32))


def _coverage(config, trace, proposal, contact, step, params, kind) -> Coverage:
    dtype = trace.tank_energy.dtype
    one = lambda flag: jnp.asarray(flag).astype(jnp.int32)  # noqa: E731
    mode = trace.governor_mode
    used = trace.candidate == CandidateKind.FRESH
    clip = lambda v, lo, hi: jnp.clip(v, jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))  # noqa: E731
    wanted_damping = clip(proposal.theta.damping, config.damping_min, config.damping_max)
    wanted_mass = clip(proposal.theta.mass, config.mass_min, config.mass_max)
    return Coverage(
        soft=one(mode == GovernorMode.SOFT), impact=one(mode == GovernorMode.IMPACT),
        retreat=one(mode == GovernorMode.RETREAT), hold=one(mode == GovernorMode.HOLD),
        stop=one(mode == GovernorMode.STOP), fresh=one(used), latched=one(trace.candidate == CandidateKind.LATCHED),
        recovery=one(trace.candidate == CandidateKind.RECOVERY),
        governor=one(trace.candidate == CandidateKind.GOVERNOR), tank_limited=one(trace.beta < 1),
        tank_empty=one(trace.tank_energy < config.tank_min + 1e-3),
        damping_raised=one(used & jnp.any(trace.theta.damping > wanted_damping)),
        mass_cut=one(used & (trace.beta == 1) & jnp.any(trace.theta.mass < wanted_mass)),
        in_contact=one(contact.in_contact), slipping=one(contact.slipping), released=one(step >= params.release_step),
        kinds=(jnp.arange(NUM_KINDS) == kind).astype(jnp.int32))


class Carry(NamedTuple):
    shield: object  # ShieldState
    position: jax.Array  # x_k
    velocity: jax.Array  # v_k
    interval: PortRecord  # the port's record of [k-1, k] (x_{k-1}, v_{k-1}, wrench; position/velocity unused)
    contact: ContactState
    time_s: jax.Array
    dt_s: jax.Array  # dt_k, the length of [k-1, k]
    counts: AuditCounts
    coverage: Coverage


class Events(NamedTuple):
    """What happens to the measurement at one sample."""

    external: jax.Array  # (6,) a real force on the port (spikes, blows)
    nan_wrench: jax.Array  # bool: the measured wrench is NaN
    wrench_age_s: jax.Array  # how old the wrench sample is (stale beyond 0.05 s)


def _zero_counts():
    return AuditCounts(*([jnp.int32(0)] * len(AuditCounts._fields)))


def adversarial_stream(params: SequenceParams, dtype):
    """(propose, events) of the adversarial sequences: proposal kinds and measurement events per segment."""
    def propose(step, time_s, position, velocity, u):
        return proposal_at(segment_at(params, step, dtype), step, time_s, position, velocity, u[:24], dtype)

    def events(step, u):
        segment = segment_at(params, step, dtype)
        in_segment = step % SEGMENT
        on = (in_segment >= segment.event_start) & (in_segment < segment.event_start + segment.event_length)
        spike = jnp.where(on & (segment.event >= 3), segment.spike, 0)
        blow = jnp.where(step == params.blow_step, jnp.zeros(6, dtype).at[0].set(30.0), 0)
        return Events(external=spike + blow, nan_wrench=on & (segment.event == 1),
                      wrench_age_s=jnp.where(on & (segment.event == 2), _lerp(u[24], 0.06, 0.2), 0).astype(dtype))

    return propose, events, lambda step: segment_at(params, step, dtype).kind


def fresh_proposal(theta: Schedule, time_s, dtype) -> Proposal:
    """A proposal received now, in context, carrying `theta` (a source at the control rate)."""
    return Proposal(present=jnp.asarray(True), binding=jnp.int32(0), target_offset=jnp.zeros(3, dtype),
                    stage=jnp.int32(0),
                    recovery_cue=jnp.asarray(False), theta=jax.tree.map(lambda a: jnp.asarray(a, dtype), theta),
                    issued_s=jnp.asarray(time_s, dtype), received_s=jnp.asarray(time_s, dtype),
                    context_id=jnp.int32(CONTEXT_ID), binding_valid=jnp.asarray(True), source_id=jnp.int32(0))


def _run(config: ShieldConfig, params: SequenceParams, steps: int, dtype, port: str, propose, events, kind_of,
         record: bool):
    """The loop of the module docstring; `propose(step, time, x, v, u)` and `events(step, u)` drive it."""
    port_step = PORTS[port]
    state = shield_init(config, dtype)
    zeros6 = jnp.zeros(6, dtype)
    nominal = jnp.asarray(config.dt_s, dtype)
    carry = Carry(shield=state, position=params.position0.astype(dtype), velocity=zeros6,
                  interval=PortRecord(zeros6, zeros6, zeros6, zeros6, zeros6, jnp.asarray(False)),
                  contact=ContactState(params.position0[:2].astype(dtype), jnp.asarray(False), jnp.asarray(False)),
                  time_s=jnp.asarray(1.0, dtype), dt_s=nominal, counts=_zero_counts(), coverage=COVERAGE_ZERO)

    def body(carry: Carry, step):
        u = jax.random.uniform(jax.random.fold_in(jax.random.fold_in(params.key, 2), step), (26,), dtype)
        event = events(step, u)
        force, contact = contact_force(params, carry.contact, carry.position, carry.velocity, carry.time_s, step,
                                       event.external)
        measured = jnp.where(event.nan_wrench, jnp.nan, force)
        proposal = propose(step, carry.time_s, carry.position, carry.velocity, u)
        inputs = ShieldInput(proposal=proposal, wrench=measured, wrench_stamp_s=carry.time_s - event.wrench_age_s,
                             position=carry.position, velocity=carry.velocity, state_stamp_s=carry.time_s,
                             time_s=carry.time_s, dt_s=carry.dt_s, context_id=jnp.int32(CONTEXT_ID),
                             num_bindings=jnp.int32(NUM_BINDINGS))
        shield, trace = shield_step(config, carry.shield, inputs)
        record_k = carry.interval._replace(position=carry.position, velocity=carry.velocity)
        sample = samples_from_records(config, carry.shield, trace, carry.dt_s, record_k)
        if record:  # the caller audits the records
            counts, coverage = carry.counts, carry.coverage
        else:
            counts = jax.tree.map(jnp.add, carry.counts, count_violations(audit_sample(config, sample), sample))
            coverage = jax.tree.map(jnp.add, carry.coverage,
                                    _coverage(config, trace, proposal, contact, step, params, kind_of(step)))
        # The next interval [k, k+1]: its length, then the port integrates it with theta_k and the wrench of k.
        dt_next = (nominal * jnp.where(u[25] < 0.01, 2.0, _lerp(u[24], 0.95, 1.05))).astype(dtype)
        moved = port_step(trace.theta, carry.shield.theta, carry.position, carry.velocity, measured, dt_next,
                          trace.velocity_scale)
        interval = PortRecord(carry.position, carry.velocity, zeros6, zeros6, moved.force, jnp.asarray(True))
        new = Carry(shield=shield, position=moved.position.astype(dtype), velocity=moved.velocity.astype(dtype),
                    interval=interval, contact=contact, time_s=carry.time_s + dt_next, dt_s=dt_next,
                    counts=counts, coverage=coverage)
        return new, ((sample, trace) if record else None)

    final, records = jax.lax.scan(body, carry, jnp.arange(steps))
    return records if record else (final.counts, final.coverage)


def run_sequence(config: ShieldConfig, key, steps: int, dtype, port: str = "backward_euler",
                 record: bool = False):
    """One adversarial dynamic run of `steps` samples: (AuditCounts, Coverage) of the audit made inside the
    scan, or with `record` the per-sample (AuditSample, Trace) (leading axis `steps`) and no audit."""
    dtype = jnp.dtype(dtype)
    params = sample_sequence_params(key, steps, dtype)
    propose, events, kind_of = adversarial_stream(params, dtype)
    return _run(config, params, steps, dtype, port, propose, events, kind_of, record)


def pressing_contact(key, dtype) -> SequenceParams:
    """A fixed, plausible scene for scripted runs: a hand presses the port 2 cm into a 3000 N/m wall (10 N s/m,
    mu 0.4) and sways it by 1 cm at 1.5 Hz on x, y and z; no release, no blow."""
    f = lambda *v: jnp.asarray(v if len(v) > 1 else v[0], dtype)  # noqa: E731
    return SequenceParams(key=key, wall_z=f(0.005), wall_stiffness=f(3000.0), wall_damping=f(10.0), friction=f(0.4),
                          stick_stiffness=f(5000.0), release_step=jnp.int32(2**30), blow_step=jnp.int32(2**30),
                          hand_stiffness=f(200.0, 200.0, 200.0, 1.0, 1.0, 1.0),
                          hand_damping=f(2.0, 2.0, 2.0, 0.01, 0.01, 0.01),
                          hand_center=f(0.0, 0.0, -0.015, 0.0, 0.0, 0.0),
                          hand_amplitude=f(0.01, 0.01, 0.01, 0.05, 0.05, 0.05),
                          hand_frequency=f(1.5, 1.1, 1.3, 0.7, 0.9, 1.2), hand_phase=f(0.0, 1.0, 2.0, 0.5, 1.5, 2.5),
                          position0=f(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def scripted_run(config: ShieldConfig, schedule: Callable, steps: int, dtype, port: str = "backward_euler",
                 key=None):
    """A run in the `pressing_contact` scene whose source proposes `schedule(step, x, v)` fresh every sample,
    with valid measurements. Returns (AuditSample, Trace) per sample (leading axis `steps`)."""
    dtype = jnp.dtype(dtype)
    params = pressing_contact(jax.random.key(0) if key is None else key, dtype)

    def propose(step, time_s, position, velocity, u):
        del u
        return fresh_proposal(schedule(step, position, velocity), time_s, dtype)

    def events(step, u):
        del step, u
        return Events(jnp.zeros(6, dtype), jnp.asarray(False), jnp.zeros((), dtype))

    return _run(config, params, steps, dtype, port, propose, events, lambda step: jnp.int32(0), True)


BLOCK = 1024  # sequences per compiled block (memory and compile size stay bounded at any total)


@functools.lru_cache(maxsize=32)
def _block_counter(config: ShieldConfig, block: int, steps: int, dtype_name: str, port: str):
    @jax.jit
    def run(keys, valid):
        counts, coverage = jax.vmap(lambda k: run_sequence(config, k, steps, dtype_name, port))(keys)
        used = jnp.arange(block) < valid

        def total(x):
            mask = used.reshape((block,) + (1,) * (x.ndim - 1))
            return jnp.sum(jnp.where(mask, x, 0), axis=0, dtype=jnp.int32)

        return jax.tree.map(total, counts), jax.tree.map(total, coverage)
    return run


def dynamic_counts(config: ShieldConfig, key, sequences: int, steps: int, dtype, port: str = "backward_euler"):
    """(AuditCounts, Coverage) summed over `sequences` runs of `steps` samples, as Python ints / int arrays.

    Sequence i runs from `jax.random.split(key, sequences)[i]`, vmapped in blocks of at most `BLOCK` (one
    compile per configuration, block size, length, dtype and port; a short last block is padded and its
    padding masked out).
    """
    keys = jax.random.split(key, sequences)
    block = min(sequences, BLOCK)
    run = _block_counter(config, block, steps, jnp.dtype(dtype).name, port)
    counts, coverage = None, None
    for start in range(0, sequences, block):
        chunk = keys[start:start + block]
        valid = chunk.shape[0]
        if valid < block:
            chunk = jnp.concatenate([chunk, jnp.broadcast_to(keys[:1], (block - valid,) + keys.shape[1:])])
        result = jax.device_get(run(chunk, valid))
        counts = result[0] if counts is None else jax.tree.map(np.add, counts, result[0])
        coverage = result[1] if coverage is None else jax.tree.map(np.add, coverage, result[1])
    return AuditCounts(*(int(v) for v in counts)), coverage
