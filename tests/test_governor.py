"""The force/torque governor (Sec. Guarded Execution, App. Runtime Gate) through `shield_step` under
`jax.jit`: every event on purpose, with its bit, the mode it latches and the velocity scale it commands;
dwell and escalation; the governor's recovery candidate; and invalid-dt handling. Float32, and float64 under
x64. Every sample carries a valid, fresh proposal unless a test says otherwise, so a candidate other than
FRESH is the governor's doing.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from paco_jax.config import CandidateKind, GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.shield import missing_proposal, recovery, shield_init, shield_step
from paco_jax.types import Proposal, ShieldInput
from tests.builders import previous_theta, proposed_theta, real

CONFIG = ShieldConfig()
STEP = jax.jit(shield_step, static_argnums=0)
RECOVERY = jax.jit(recovery, static_argnums=0)

DT = CONFIG.dt_s  # 0.004 s
T0 = 10.0
CONTEXT = 7
SOURCE = 42
ZERO = (0.0,) * 6
Ev, Mode = GovernorEvent, GovernorMode
SCALE = {Mode.SAFE: 1.0, Mode.SOFT: CONFIG.soft_velocity_scale, Mode.IMPACT: CONFIG.impact_velocity_scale,
         Mode.RETREAT: CONFIG.retreat_velocity_scale, Mode.HOLD: 0.0, Mode.STOP: 0.0}


pytestmark = pytest.mark.usefixtures("x64")


def proposal(time_s, theta=None) -> Proposal:
    return Proposal(present=jnp.asarray(True), binding=jnp.int32(0), target_offset=real((0.0, 0.0, 0.0)),
                    stage=jnp.int32(0),
                    recovery_cue=jnp.asarray(False), theta=proposed_theta() if theta is None else theta,
                    issued_s=real(time_s - 0.02), received_s=real(time_s - 0.01), context_id=jnp.int32(CONTEXT),
                    binding_valid=jnp.asarray(True), source_id=jnp.int32(SOURCE))


def shield_input(time_s, wrench=ZERO, wrench_age=0.0, position=ZERO, velocity=ZERO, state_age=0.0, dt=DT,
                 with_proposal=True) -> ShieldInput:
    return ShieldInput(proposal=proposal(time_s) if with_proposal else missing_proposal(), wrench=real(wrench),
                       wrench_stamp_s=real(time_s - wrench_age), position=real(position), velocity=real(velocity),
                       state_stamp_s=real(time_s - state_age), time_s=real(time_s), dt_s=real(dt),
                       context_id=jnp.int32(CONTEXT), num_bindings=jnp.int32(3))


def base_state():
    return shield_init(CONFIG)._replace(theta=previous_theta())


def time_at(k):
    return T0 + k * DT


def run(samples, state=None, start=0):
    """Step the shield over `samples` (dicts of `shield_input` keywords) at consecutive times; return the
    final state and the list of traces."""
    state = base_state() if state is None else state
    traces = []
    for k, sample in enumerate(samples):
        state, trace = STEP(CONFIG, state, shield_input(time_at(start + k), **sample))
        traces.append(trace)
    return state, traces


def check(trace, events, mode):
    assert int(trace.governor_events) == events, (Ev(int(trace.governor_events)), Ev(events))
    assert int(trace.governor_mode) == mode, (Mode(int(trace.governor_mode)), mode)
    assert float(trace.velocity_scale) == pytest.approx(SCALE[mode])


def assert_finite_schedule(trace):
    for x in trace.theta:
        assert np.all(np.isfinite(np.asarray(x)))


def first_index(traces, predicate):
    return next(i for i, trace in enumerate(traces) if predicate(trace))


# -------------------------------------------------------------------------------- soft and hard levels

@pytest.mark.parametrize("wrench, events, mode", [
    ((12.0, 12.0, 0, 0, 0, 0), Ev.SOFT_FORCE, Mode.SOFT),  # |(Fx, Fy)| = 16.97 N > 15 N
    ((0, -15.5, 0, 0, 0, 0), Ev.SOFT_FORCE, Mode.SOFT),
    ((0, 0, 0, 0.8, 0.8, 0), Ev.SOFT_TORQUE, Mode.SOFT),  # |T| = 1.13 N m > 1 N m
    ((0, 0, 0, 0, 0, -1.1), Ev.SOFT_TORQUE, Mode.SOFT),  # Tz counts toward the torque
    ((14.0, 0, 0, 0, 0, 0), Ev.NONE, Mode.SAFE),  # below the soft lateral threshold
    ((0, 0, 0, 0.9, 0, 0), Ev.NONE, Mode.SAFE),  # below the soft torque threshold
    ((0, 0, 40.0, 0, 0, 0), Ev.NONE, Mode.SAFE),  # axial force (z, insertion) is not lateral force
], ids=["lateral_xy", "lateral_y", "torque_xy", "torque_z", "below_force", "below_torque", "axial_force"])
def test_soft_force_or_torque_latches_soft_with_velocity_scale_040(wrench, events, mode):
    _, (trace,) = run([dict(wrench=wrench)])
    check(trace, events, mode)
    assert int(trace.candidate) == CandidateKind.FRESH  # SOFT only slows the port; the proposal is used
    assert not bool(trace.terminated)


@pytest.mark.parametrize("wrench, events", [
    ((26.0, 0, 0, 0, 0, 0), Ev.SOFT_FORCE | Ev.HARD_FORCE),
    ((18.0, 18.0, 0, 0, 0, 0), Ev.SOFT_FORCE | Ev.HARD_FORCE),  # 25.46 N
    ((0, 0, 0, 0, 0, 2.5), Ev.SOFT_TORQUE | Ev.HARD_TORQUE),
    ((0, 0, 0, 1.5, -1.5, 0), Ev.SOFT_TORQUE | Ev.HARD_TORQUE),  # 2.12 N m
], ids=["force_x", "force_xy", "torque_z", "torque_xy"])
def test_hard_force_or_torque_stops_with_scale_zero_terminates_and_is_absorbing(wrench, events):
    state, traces = run([dict(wrench=wrench)] + [dict()] * 30)
    check(traces[0], events, Mode.STOP)
    assert bool(traces[0].terminated) and bool(state.terminated)
    # Benign input afterwards: still stopped. (The release of the load itself is a fast force change.)
    for trace in traces[1:]:
        assert int(trace.governor_mode) == Mode.STOP and float(trace.velocity_scale) == 0.0
        assert bool(trace.terminated)
        assert int(trace.candidate) == CandidateKind.GOVERNOR
    for trace in traces[2:]:
        check(trace, Ev.NONE, Mode.STOP)


# ---------------------------------------------------------------------------------------- impulses

def predicted_impulse_sample(load, limit, window=CONFIG.impulse_window_s, dt=DT):
    """First loaded sample n (1-based) with J_n > limit, for J_k = exp(-dt/T) J_{k-1} + load dt, J_0 = 0:
    J_n = load dt (1 - a^n) / (1 - a), a = exp(-dt/T)."""
    a = math.exp(-dt / window)
    return math.floor(math.log(1 - limit * (1 - a) / (load * dt)) / math.log(a)) + 1


def test_sustained_lateral_force_below_soft_fires_lateral_impulse_and_retreats_when_predicted():
    load = 8.0  # N, below the 15 N soft threshold; J tends to about 8 N s > 6 N s
    predicted = predicted_impulse_sample(load, CONFIG.lateral_impulse_ns)
    assert 300 < predicted < 400  # about 1.38 s at 250 Hz
    _, traces = run([dict(wrench=(0, load, 0, 0, 0, 0))] * (predicted + 10))
    fired = first_index(traces, lambda t: int(t.governor_events) & Ev.FORCE_IMPULSE) + 1
    assert abs(fired - predicted) <= 2, (fired, predicted)
    for trace in traces[:fired - 1]:
        check(trace, Ev.NONE, Mode.SAFE)
    for trace in traces[fired - 1:]:
        check(trace, Ev.FORCE_IMPULSE, Mode.RETREAT)
        assert int(trace.candidate) == CandidateKind.GOVERNOR


def test_sustained_torque_fires_torque_impulse_and_retreats_when_predicted():
    # With T = 1 s the leaky integral tends to |T| T, so firing 1.2 N m s needs a torque above 1.2 N m, which
    # is past the 1 N m soft threshold: the governor is SOFT first, then escalates to RETREAT.
    load = 1.5
    predicted = predicted_impulse_sample(load, CONFIG.torque_impulse_nms)
    _, traces = run([dict(wrench=(0, 0, 0, 0, 0, load))] * (predicted + 10))
    fired = first_index(traces, lambda t: int(t.governor_events) & Ev.TORQUE_IMPULSE) + 1
    assert abs(fired - predicted) <= 2, (fired, predicted)
    for trace in traces[:fired - 1]:
        check(trace, Ev.SOFT_TORQUE, Mode.SOFT)
    for trace in traces[fired - 1:]:
        check(trace, Ev.SOFT_TORQUE | Ev.TORQUE_IMPULSE, Mode.RETREAT)
        assert int(trace.candidate) == CandidateKind.GOVERNOR


# ------------------------------------------------------------------------------------------ impact

def test_force_jump_faster_than_the_impact_rate_fires_impact_with_scale_030():
    # 30 N in one 4 ms sample is 7500 N/s > 6000 N/s; axial, so no soft or hard lateral event.
    _, traces = run([dict(), dict(wrench=(0, 0, 30.0, 0, 0, 0))])
    check(traces[0], Ev.NONE, Mode.SAFE)
    check(traces[1], Ev.IMPACT, Mode.IMPACT)
    assert int(traces[1].candidate) == CandidateKind.FRESH  # IMPACT slows the port, the proposal is used


def test_force_jump_below_the_impact_rate_does_not_fire():
    _, traces = run([dict(), dict(wrench=(0, 0, 20.0, 0, 0, 0))])  # 5000 N/s
    check(traces[1], Ev.NONE, Mode.SAFE)


def test_impact_rate_is_measured_over_the_sample_dt():
    # The same 30 N jump over a 10 ms sample is 3000 N/s.
    _, traces = run([dict(dt=0.01), dict(wrench=(0, 0, 30.0, 0, 0, 0), dt=0.01)])
    check(traces[1], Ev.NONE, Mode.SAFE)


def test_first_valid_wrench_sample_does_not_fire_impact():
    _, (trace,) = run([dict(wrench=(0, 0, 30.0, 0, 0, 0))])
    check(trace, Ev.NONE, Mode.SAFE)


def test_first_valid_wrench_sample_after_invalid_ones_does_not_fire_impact():
    stale = dict(wrench_age=0.1)
    _, traces = run([dict(), stale, stale, stale, dict(wrench=(0, 0, 30.0, 0, 0, 0)), dict()])
    for trace in traces[1:4]:
        check(trace, Ev.WRENCH_STALE, Mode.HOLD)
    check(traces[4], Ev.NONE, Mode.SAFE)  # no reference sample: no rate
    check(traces[5], Ev.IMPACT, Mode.IMPACT)  # 30 N -> 0 N between consecutive valid samples


# ------------------------------------------------------------------------------------ wrench validity

@pytest.mark.parametrize("wrench_age", [0.06, 0.5, -0.01, np.nan, np.inf],
                         ids=["stale_60ms", "stale_500ms", "future_dated", "nan_stamp", "inf_age"])
def test_stale_or_future_dated_wrench_holds_with_scale_zero(wrench_age):
    _, (trace,) = run([dict(wrench=(20.0, 0, 0, 0, 0, 0), wrench_age=wrench_age)])
    check(trace, Ev.WRENCH_STALE, Mode.HOLD)  # the stale 20 N is not read as a soft force
    assert int(trace.candidate) == CandidateKind.GOVERNOR
    assert not bool(trace.terminated)


def test_wrench_just_inside_the_stale_limit_is_used():
    _, (trace,) = run([dict(wrench_age=0.04)])
    check(trace, Ev.NONE, Mode.SAFE)


@pytest.mark.parametrize("axis, bad", [(0, np.nan), (5, np.inf), (1, -np.inf), (2, np.nan)])
def test_non_finite_wrench_holds_and_never_yields_a_non_finite_applied_schedule(axis, bad):
    wrench = np.zeros(6)
    wrench[axis] = bad
    state, traces = run([dict(velocity=(0.05, 0, 0, 0, 0, 0)), dict(wrench=tuple(wrench)), dict()])
    trace = traces[1]
    check(trace, Ev.WRENCH_NONFINITE, Mode.HOLD)
    assert int(trace.candidate) == CandidateKind.GOVERNOR
    assert_finite_schedule(trace)
    for value in (trace.tank_energy, trace.beta, trace.residual, trace.storage_slack, trace.margin_min):
        assert np.isfinite(float(value))
    # The governor's memory is not poisoned: the next good sample is safe again.
    check(traces[2], Ev.NONE, Mode.SAFE)
    assert np.isfinite(float(state.governor.lateral_impulse)) and np.isfinite(float(state.governor.torque_impulse))
    assert np.all(np.isfinite(np.asarray(state.governor.last_force)))


def test_hold_longer_than_the_stale_command_limit_stops_with_hold_timeout():
    count = int(CONFIG.stale_command_s / DT) + 10
    state, traces = run([dict(wrench_age=0.1)] * count)
    stopped = first_index(traces, lambda t: int(t.governor_mode) == Mode.STOP) + 1  # held samples so far
    assert abs(stopped * DT - CONFIG.stale_command_s) <= 1.01 * DT, stopped
    for trace in traces[:stopped - 1]:
        check(trace, Ev.WRENCH_STALE, Mode.HOLD)
        assert not bool(trace.terminated)
    check(traces[stopped - 1], Ev.WRENCH_STALE | Ev.HOLD_TIMEOUT, Mode.STOP)
    assert bool(traces[stopped - 1].terminated) and bool(state.terminated)
    _, after = run([dict()] * 5, state=state, start=count)
    for trace in after:
        check(trace, Ev.NONE, Mode.STOP)


# ---------------------------------------------------------------------------------- state and dt

@pytest.mark.parametrize("sample", [
    dict(position=(np.nan, 0, 0, 0, 0, 0)),
    dict(velocity=(0, 0, 0, 0, np.inf, 0)),
    dict(velocity=(0, 0, np.nan, 0, 0, 0)),
    dict(velocity=(1.5, 0, 0, 0, 0, 0)),  # translational limit 1 m/s
    dict(velocity=(0, 0, 0, 0, 0, -3.5)),  # rotational limit 3 rad/s
    dict(position=(0, 0.2, 0, 0, 0, 0)),  # translational limit 0.1 m
    dict(state_age=0.06),  # older than 0.05 s
    dict(state_age=-0.01),  # future-dated estimate
    dict(state_age=np.nan),
], ids=["nan_position", "inf_velocity", "nan_velocity", "fast_translation", "fast_rotation",
        "far_position", "stale_stamp", "future_stamp", "nan_stamp"])
def test_invalid_state_stops(sample):
    state, (trace,) = run([sample])
    check(trace, Ev.STATE_INVALID, Mode.STOP)
    assert bool(trace.terminated) and bool(state.terminated)
    assert int(trace.candidate) == CandidateKind.GOVERNOR
    assert_finite_schedule(trace)


def moving_state():
    """A state with a previous sample, a half-full tank and the port moving: a valid dt would change the
    tank (damping credit) and the schedule (the proposal)."""
    state, (trace,) = run([dict(velocity=(0.05, 0, 0, 0, 0, 0), with_proposal=False)])
    assert int(trace.governor_mode) == Mode.SAFE
    return state._replace(tank_energy=real(7.5))


@pytest.mark.parametrize("dt", [0.0, -0.0, -DT, np.nan, np.inf, -np.inf, 0.31],
                         ids=["zero", "neg_zero", "negative", "nan", "inf", "-inf", "over_stale_command"])
def test_invalid_dt_stops_and_holds_the_previous_schedule_and_tank_exactly(dt):
    state = moving_state()
    velocity = (0.05, 0, 0, 0, 0, 0)
    new_state, trace = STEP(CONFIG, state, shield_input(time_at(1), velocity=velocity, dt=dt))
    check(trace, Ev.DT_INVALID, Mode.STOP)
    assert not bool(trace.dt_ok)
    assert bool(trace.terminated) and bool(new_state.terminated)
    assert int(trace.candidate) == CandidateKind.GOVERNOR
    for got, held, applied in zip(trace.theta, state.theta, new_state.theta):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(held))
        np.testing.assert_array_equal(np.asarray(applied), np.asarray(held))
    assert float(trace.tank_energy) == float(state.tank_energy) == float(new_state.tank_energy)
    assert float(trace.beta) == 1.0 and float(trace.damping_credit) == 0.0 and float(trace.tank_charge) == 0.0
    # The control: the same sample with the nominal dt changes both.
    _, valid = STEP(CONFIG, state, shield_input(time_at(1), velocity=velocity))
    assert bool(valid.dt_ok) and int(valid.governor_mode) == Mode.SAFE
    assert float(valid.tank_energy) != float(state.tank_energy)
    assert not np.array_equal(np.asarray(valid.theta.mass), np.asarray(state.theta.mass))


# ------------------------------------------------------------------------------- dwell, escalation

def soft_then_released(released):
    return [dict(wrench=(18.0, 0, 0, 0, 0, 0))] * 5 + [dict()] * released


def test_soft_stays_latched_for_the_dwell_after_the_force_drops_then_returns_to_safe():
    released = int(CONFIG.soft_dwell_s / DT) + 10
    _, traces = run(soft_then_released(released))
    for trace in traces[:5]:
        check(trace, Ev.SOFT_FORCE, Mode.SOFT)
    after = traces[5:]
    safe = first_index(after, lambda t: int(t.governor_mode) == Mode.SAFE) + 1  # samples since the drop
    assert abs(safe * DT - CONFIG.soft_dwell_s) <= 1.01 * DT, safe
    for trace in after[:safe - 1]:
        check(trace, Ev.NONE, Mode.SOFT)  # latched: no event, still slowed to 0.40
    for trace in after[safe - 1:]:
        check(trace, Ev.NONE, Mode.SAFE)


def test_impact_is_not_lowered_to_soft_during_its_dwell():
    samples = [dict(), dict(wrench=(0, 0, 30.0, 0, 0, 0)), dict(wrench=(18.0, 0, 30.0, 0, 0, 0))]
    _, traces = run(samples)
    check(traces[1], Ev.IMPACT, Mode.IMPACT)
    check(traces[2], Ev.SOFT_FORCE, Mode.IMPACT)


@pytest.mark.parametrize("sample, events, mode", [
    (dict(wrench=(0, 0, 30.0, 0, 0, 0)), Ev.IMPACT, Mode.IMPACT),
    (dict(wrench_age=0.1), Ev.WRENCH_STALE, Mode.HOLD),
    (dict(wrench=(30.0, 0, 0, 0, 0, 0)), Ev.SOFT_FORCE | Ev.HARD_FORCE | Ev.IMPACT, Mode.STOP),
    (dict(velocity=(2.0, 0, 0, 0, 0, 0)), Ev.STATE_INVALID, Mode.STOP),
], ids=["impact", "hold", "hard_stop", "state_stop"])
def test_escalation_from_a_latched_soft_mode_is_immediate(sample, events, mode):
    state, traces = run(soft_then_released(3))
    check(traces[-1], Ev.NONE, Mode.SOFT)  # inside the soft dwell
    _, (trace,) = run([sample], state=state, start=len(traces))
    check(trace, events, mode)


def test_escalation_to_retreat_from_a_latched_soft_mode_is_immediate():
    state, traces = run(soft_then_released(3))
    state = state._replace(governor=state.governor._replace(lateral_impulse=real(6.5)))
    _, (trace,) = run([dict()], state=state, start=len(traces))
    check(trace, Ev.FORCE_IMPULSE, Mode.RETREAT)


# ------------------------------------------------------------------------------ governor candidate

def retreat_state():
    state = base_state()
    return state._replace(governor=state.governor._replace(lateral_impulse=real(6.5)))


@pytest.mark.parametrize("make_state, sample, mode", [
    (base_state, dict(wrench_age=0.1), Mode.HOLD),
    (retreat_state, dict(wrench=(1.0, 0, 0, 0, 0, 0)), Mode.RETREAT),
    (base_state, dict(wrench=(30.0, 0, 0, 0, 0, 0)), Mode.STOP),
], ids=["hold", "retreat", "stop"])
def test_hold_retreat_and_stop_use_the_governor_recovery_even_with_a_valid_proposal(make_state, sample, mode):
    state = make_state()
    _, (trace,) = run([sample], state=state)
    assert int(trace.governor_mode) == mode
    assert bool(trace.accepted) and int(trace.gate_reasons) == GateReason.NONE  # the proposal itself is fine
    assert int(trace.candidate) == CandidateKind.GOVERNOR
    assert int(trace.source_id) == -1 and not bool(trace.latched) and bool(trace.recovery)
    # hold_rate = 1: the hold schedule (keep/reduce M to 1, raise D to 300, lower K) is reached at once.
    expected = RECOVERY(CONFIG, state.theta, jnp.asarray(True))
    for got, want in zip(trace.theta, expected):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(trace.theta.damping), np.asarray(CONFIG.hold_damping), rtol=1e-6)
    assert not np.allclose(np.asarray(trace.theta.damping), np.asarray(proposed_theta().damping))


def test_soft_uses_the_fresh_proposal_unchanged():
    _, (trace,) = run([dict(wrench=(18.0, 0, 0, 0, 0, 0))])
    assert int(trace.governor_mode) == Mode.SOFT
    assert int(trace.candidate) == CandidateKind.FRESH and int(trace.source_id) == SOURCE
    for got, want in zip(trace.theta, proposed_theta()):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
