"""The proposal gate (Alg. 1) through `shield_step` under `jax.jit`: every rejection reason on purpose, the
cache and its latch, the gate ablation, and the stage-transition rules. Float32, and float64 under x64.

A rejected proposal must not be used: the candidate is RECOVERY, the applied schedule is R(theta_{k-1}),
the stage does not advance and nothing is cached.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from paco_jax.config import CandidateKind, GateReason, GovernorMode, ShieldConfig
from paco_jax.shield import default_dtype, missing_proposal, recovery, shield_init, shield_step
from paco_jax.types import Proposal, Schedule, ShieldInput
from tests.builders import previous_theta, proposed_theta, real

CONFIG = ShieldConfig()
NO_GATE = CONFIG.replace(enable_gate=False)
STEP = jax.jit(shield_step, static_argnums=0)
RECOVERY = jax.jit(recovery, static_argnums=0)

DT = 0.004
T0 = 10.0  # runtime clock at the first sample
CONTEXT = 7
NUM_BINDINGS = 3
SOURCE = 42


pytestmark = pytest.mark.usefixtures("x64")


def proposal(time_s, **changes) -> Proposal:
    """A well-formed proposal delivered at `time_s`: issued 20 ms earlier, received 10 ms earlier."""
    fields = dict(present=True, binding=0, stage=1, recovery_cue=False, theta=proposed_theta(),
                  issued_s=time_s - 0.02, received_s=time_s - 0.01, context_id=CONTEXT, binding_valid=True,
                  source_id=SOURCE)
    fields.update(changes)
    return Proposal(present=jnp.asarray(fields["present"]), binding=jnp.int32(fields["binding"]),
                    target_offset=real(fields.get("target_offset", (0.0, 0.0, 0.0))),
                    stage=jnp.int32(fields["stage"]), recovery_cue=jnp.asarray(fields["recovery_cue"]),
                    theta=fields["theta"], issued_s=real(fields["issued_s"]), received_s=real(fields["received_s"]),
                    context_id=jnp.int32(fields["context_id"]), binding_valid=jnp.asarray(fields["binding_valid"]),
                    source_id=jnp.int32(fields["source_id"]))


def shield_input(time_s, proposal=None, wrench=(0.0,) * 6, context_id=CONTEXT, **changes) -> ShieldInput:
    """A sample at `time_s` with a fresh zero wrench, a fresh state at rest and the nominal dt."""
    fields = dict(proposal=missing_proposal() if proposal is None else proposal, wrench=real(wrench),
                  wrench_stamp_s=real(time_s), position=jnp.zeros(6, default_dtype()),
                  velocity=jnp.zeros(6, default_dtype()), state_stamp_s=real(time_s), time_s=real(time_s),
                  dt_s=real(DT), context_id=jnp.int32(context_id), num_bindings=jnp.int32(NUM_BINDINGS))
    fields.update(changes)
    return ShieldInput(**fields)


def base_state():
    return shield_init(CONFIG)._replace(theta=previous_theta())


def time_at(k):
    return T0 + k * DT


def assert_schedule_close(got: Schedule, want: Schedule):
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6)


def assert_schedule_differs(got: Schedule, other: Schedule):
    assert any(not np.allclose(np.asarray(g), np.asarray(o), rtol=1e-3) for g, o in zip(got, other))


def assert_rejected(state, inputs, reason, exact=True, config=CONFIG):
    """The proposal was not used: recovery candidate, R(theta_prev) applied, stage and cache unchanged."""
    new_state, trace = STEP(config, state, inputs)
    reasons = int(trace.gate_reasons)
    assert reasons & reason, GateReason(reasons)
    if exact:
        assert reasons == reason, GateReason(reasons)
    assert not bool(trace.accepted)
    assert not bool(trace.latched)
    assert int(trace.candidate) == CandidateKind.RECOVERY
    assert int(trace.source_id) == -1
    assert bool(trace.recovery)
    assert int(trace.governor_mode) == GovernorMode.SAFE
    expected = RECOVERY(config, state.theta, jnp.asarray(False))
    assert_schedule_close(trace.theta, expected)
    assert_schedule_differs(trace.theta, inputs.proposal.theta)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in trace.theta)
    assert int(trace.stage) == int(state.stage) and int(new_state.stage) == int(state.stage)
    assert int(new_state.binding) == int(state.binding)
    for got, want in zip(jax.tree.leaves(new_state.cache), jax.tree.leaves(state.cache)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    return new_state, trace


# -------------------------------------------------------------------------------------- the control

def test_well_formed_proposal_is_accepted_used_as_fresh_cached_and_advances_the_stage():
    """The control for every rejection below: the same proposal, unmodified, passes."""
    state = base_state()
    new_state, trace = STEP(CONFIG, state, shield_input(T0, proposal(T0)))
    assert int(trace.gate_reasons) == GateReason.NONE
    assert bool(trace.accepted) and not bool(trace.latched)
    assert int(trace.candidate) == CandidateKind.FRESH
    assert int(trace.source_id) == SOURCE
    assert not bool(trace.recovery)
    assert bool(trace.context_ok) and bool(trace.binding_ok)
    assert float(trace.freshness_s) == pytest.approx(0.02, abs=1e-5)
    assert_schedule_close(trace.theta, proposed_theta())
    assert int(trace.stage) == 1 and int(new_state.stage) == 1
    assert int(new_state.binding) == 0
    cache = new_state.cache
    assert bool(cache.valid) and int(cache.source_id) == SOURCE and int(cache.context_id) == CONTEXT
    assert_schedule_close(cache.theta, proposed_theta())


# ---------------------------------------------------------------------------------------- rejections

def test_missing_proposal_with_nothing_cached_is_rejected_as_missing():
    assert_rejected(base_state(), shield_input(T0), GateReason.MISSING)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "+inf", "-inf"])
@pytest.mark.parametrize("field", ["mass", "damping", "stiffness"])
def test_non_finite_schedule_entry_is_rejected_as_nonfinite(field, bad):
    theta = proposed_theta()
    theta = theta._replace(**{field: getattr(theta, field).at[2].set(bad)})
    assert_rejected(base_state(), shield_input(T0, proposal(T0, theta=theta)), GateReason.NONFINITE)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "+inf", "-inf"])
@pytest.mark.parametrize("field", ["issued_s", "received_s"])
def test_non_finite_timestamp_is_rejected_as_nonfinite(field, bad):
    # A non-finite stamp also fails freshness or timing; NONFINITE must be among the reasons.
    assert_rejected(base_state(), shield_input(T0, proposal(T0, **{field: bad})), GateReason.NONFINITE,
                    exact=False)


def test_proposal_issued_more_than_the_stale_limit_ago_is_rejected_as_stale():
    inputs = shield_input(T0, proposal(T0, issued_s=T0 - 0.35, received_s=T0 - 0.20))
    assert_rejected(base_state(), inputs, GateReason.STALE)


def test_proposal_just_inside_the_stale_limit_is_accepted():
    _, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, issued_s=T0 - 0.28, received_s=T0 - 0.1)))
    assert bool(trace.accepted) and int(trace.candidate) == CandidateKind.FRESH


@pytest.mark.parametrize("issued, received", [
    (T0 - 0.02, T0 - 0.03),  # received before it was issued
    (T0 - 0.01, T0 + 0.01),  # received in the future
    (T0 - 0.25, T0 - 0.01),  # issue-to-receive latency 0.24 s > 0.20 s service timeout
], ids=["received_before_issued", "received_in_the_future", "latency_over_service_timeout"])
def test_non_causal_or_late_proposal_is_rejected_as_timing(issued, received):
    inputs = shield_input(T0, proposal(T0, issued_s=issued, received_s=received))
    assert_rejected(base_state(), inputs, GateReason.TIMING)


def test_binding_flagged_invalid_by_the_source_is_rejected_as_binding():
    assert_rejected(base_state(), shield_input(T0, proposal(T0, binding_valid=False)), GateReason.BINDING)


@pytest.mark.parametrize("binding", [-1, NUM_BINDINGS, 99])
def test_binding_out_of_range_is_rejected_as_binding(binding):
    assert_rejected(base_state(), shield_input(T0, proposal(T0, binding=binding)), GateReason.BINDING)


def test_switching_binding_after_the_lock_stage_is_rejected_as_binding():
    assert CONFIG.binding_lock_stage == 1
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, binding=0, stage=1)))
    assert bool(trace.accepted) and int(state.stage) == 1 and int(state.binding) == 0
    t = time_at(1)
    assert_rejected(state, shield_input(t, proposal(t, binding=1, stage=2)), GateReason.BINDING)
    # The committed binding itself is still accepted after the lock.
    _, trace = STEP(CONFIG, state, shield_input(t, proposal(t, binding=0, stage=2)))
    assert bool(trace.accepted) and int(trace.stage) == 2


def test_switching_binding_before_the_lock_stage_is_allowed():
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, binding=0, stage=0)))
    assert bool(trace.accepted) and int(state.stage) == 0 and int(state.binding) == 0
    t = time_at(1)
    state, trace = STEP(CONFIG, state, shield_input(t, proposal(t, binding=2, stage=0)))
    assert int(trace.gate_reasons) == GateReason.NONE and bool(trace.accepted)
    assert int(trace.binding) == 2 and int(state.binding) == 2


def test_context_id_mismatch_is_rejected_as_context():
    inputs = shield_input(T0, proposal(T0, context_id=CONTEXT + 1))
    assert_rejected(base_state(), inputs, GateReason.CONTEXT)


@pytest.mark.parametrize("stage", [-1, CONFIG.num_stages, 100])
def test_stage_out_of_range_is_rejected_as_context(stage):
    assert_rejected(base_state(), shield_input(T0, proposal(T0, stage=stage)), GateReason.CONTEXT)


# ---------------------------------------------------------------------------------------- cache/latch

# Issued 22 ms before the first sample: the cached proposal's age at sample k is 0.022 + 0.004 k, so it is
# fresh (<= 0.30 s) up to k = 69 and stale from k = 70, with 2 ms between each boundary sample and the limit.
LATCH_ISSUED = T0 - 0.022
LAST_LATCHED = 69


def accepted_state():
    p = proposal(T0, issued_s=LATCH_ISSUED, received_s=T0 - 0.01, stage=0)
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, p))
    assert bool(trace.accepted) and int(trace.candidate) == CandidateKind.FRESH
    assert int(trace.source_id) == SOURCE
    return state


def test_cached_proposal_is_reused_as_latched_never_fresh_until_older_than_the_stale_limit():
    state = accepted_state()
    for k in range(1, LAST_LATCHED + 6):
        state, trace = STEP(CONFIG, state, shield_input(time_at(k)))
        assert not bool(trace.accepted), k
        assert int(trace.candidate) != CandidateKind.FRESH, k
        if k <= LAST_LATCHED:
            assert bool(trace.latched), k
            assert int(trace.candidate) == CandidateKind.LATCHED, k
            assert int(trace.gate_reasons) == GateReason.MISSING, k
            assert int(trace.source_id) == SOURCE, k
            assert not bool(trace.recovery), k
            assert float(trace.freshness_s) == pytest.approx(0.022 + k * DT, abs=1e-4), k
            assert_schedule_close(trace.theta, proposed_theta())
        else:
            assert not bool(trace.latched), k
            assert int(trace.candidate) == CandidateKind.RECOVERY, k
            assert int(trace.gate_reasons) == GateReason.MISSING | GateReason.STALE, k
            assert int(trace.source_id) == -1, k
            assert bool(trace.recovery), k


def test_new_context_id_invalidates_the_latch():
    state = accepted_state()
    t = time_at(1)
    _, trace = STEP(CONFIG, state, shield_input(t, context_id=CONTEXT + 1))
    assert not bool(trace.latched)
    assert int(trace.candidate) == CandidateKind.RECOVERY
    assert int(trace.gate_reasons) & GateReason.MISSING
    assert int(trace.source_id) == -1
    assert_schedule_close(trace.theta, RECOVERY(CONFIG, state.theta, jnp.asarray(False)))


@pytest.mark.parametrize("defect", ["nonfinite", "stale", "context", "binding"])
def test_present_but_rejected_proposal_does_not_fall_back_to_the_latch(defect):
    state = accepted_state()
    t = time_at(1)
    theta = proposed_theta()
    changes = {"nonfinite": dict(theta=theta._replace(mass=theta.mass.at[0].set(jnp.nan))),
               "stale": dict(issued_s=t - 0.35, received_s=t - 0.2),
               "context": dict(context_id=CONTEXT + 1),
               "binding": dict(binding_valid=False)}[defect]
    new_state, trace = STEP(CONFIG, state, shield_input(t, proposal(t, stage=0, **changes)))
    assert not bool(trace.accepted) and not bool(trace.latched)
    assert int(trace.gate_reasons) not in (GateReason.NONE, GateReason.MISSING)
    assert int(trace.candidate) == CandidateKind.RECOVERY
    assert int(trace.source_id) == -1
    # R(theta_prev) raises the cached proposal's damping toward the recovery target: not the latch.
    expected = RECOVERY(CONFIG, state.theta, jnp.asarray(False))
    assert_schedule_close(trace.theta, expected)
    assert_schedule_differs(trace.theta, state.cache.theta)
    # The cache keeps the earlier accepted proposal.
    assert int(new_state.cache.source_id) == SOURCE and bool(new_state.cache.valid)


# ------------------------------------------------------------------------------------ gate ablation

@pytest.mark.parametrize("defect, reason", [
    ("nonfinite", GateReason.NONFINITE), ("stale", GateReason.STALE), ("context", GateReason.CONTEXT),
    ("binding", GateReason.BINDING),
], ids=["nonfinite", "stale", "context", "binding"])
def test_with_the_gate_disabled_a_defective_proposal_is_accepted_and_its_reasons_still_recorded(defect, reason):
    theta = proposed_theta()
    changes = {"nonfinite": dict(theta=theta._replace(damping=theta.damping.at[1].set(jnp.nan))),
               "stale": dict(issued_s=T0 - 0.35, received_s=T0 - 0.2),
               "context": dict(context_id=CONTEXT + 1),
               "binding": dict(binding_valid=False)}[defect]
    state, trace = STEP(NO_GATE, base_state(), shield_input(T0, proposal(T0, **changes)))
    assert bool(trace.accepted)
    assert int(trace.candidate) == CandidateKind.FRESH
    assert int(trace.source_id) == SOURCE
    assert int(trace.gate_reasons) == reason
    assert bool(state.cache.valid)
    # The same proposal with the gate on is rejected.
    _, gated = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, **changes)))
    assert not bool(gated.accepted) and int(gated.gate_reasons) == reason


# ---------------------------------------------------------------------------------- stage transitions

def test_forward_stage_transition_with_an_accepted_proposal_safe_governor_and_no_cue():
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, stage=2)))
    assert int(trace.governor_mode) == GovernorMode.SAFE
    assert bool(trace.accepted) and int(state.stage) == 2


def test_forward_stage_transition_is_frozen_by_a_recovery_cue():
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, stage=2, recovery_cue=True)))
    assert bool(trace.accepted) and int(trace.candidate) == CandidateKind.FRESH
    assert bool(trace.recovery)  # the accepted proposal carries the cue
    assert int(trace.stage) == 0 and int(state.stage) == 0


@pytest.mark.parametrize("wrench, stamp_offset, mode", [
    ((18.0, 0, 0, 0, 0, 0), 0.0, GovernorMode.SOFT),  # soft lateral force
    ((0.0,) * 6, -0.1, GovernorMode.HOLD),  # stale wrench
    ((30.0, 0, 0, 0, 0, 0), 0.0, GovernorMode.STOP),  # hard lateral force
], ids=["soft", "hold", "stop"])
def test_forward_stage_transition_is_frozen_unless_the_governor_is_safe(wrench, stamp_offset, mode):
    inputs = shield_input(T0, proposal(T0, stage=2), wrench=wrench, wrench_stamp_s=real(T0 + stamp_offset))
    state, trace = STEP(CONFIG, base_state(), inputs)
    assert int(trace.governor_mode) == mode
    assert bool(trace.accepted)
    assert int(trace.stage) == 0 and int(state.stage) == 0


def test_latched_samples_never_change_the_stage():
    state = accepted_state()  # stage 0, cached proposal of stage 0
    state = state._replace(cache=state.cache._replace(stage=jnp.int32(3)))
    for k in range(1, 5):
        state, trace = STEP(CONFIG, state, shield_input(time_at(k)))
        assert bool(trace.latched) and int(trace.stage) == 0


def stage_two_state():
    state, trace = STEP(CONFIG, base_state(), shield_input(T0, proposal(T0, stage=2)))
    assert int(state.stage) == 2
    return state


@pytest.mark.parametrize("cue, wrench", [
    (False, (0.0,) * 6), (True, (0.0,) * 6), (False, (18.0, 0, 0, 0, 0, 0)),
], ids=["plain", "with_recovery_cue", "governor_soft"])
def test_backward_stage_transition_from_an_accepted_proposal_is_allowed(cue, wrench):
    t = time_at(1)
    state, trace = STEP(CONFIG, stage_two_state(), shield_input(t, proposal(t, stage=1, recovery_cue=cue),
                                                               wrench=wrench))
    assert bool(trace.accepted)
    assert int(trace.stage) == 1 and int(state.stage) == 1


def test_backward_stage_from_a_rejected_proposal_is_not_taken():
    t = time_at(1)
    state, trace = STEP(CONFIG, stage_two_state(), shield_input(t, proposal(t, stage=0, binding_valid=False)))
    assert not bool(trace.accepted) and int(state.stage) == 2
