"""End to end: real MJX rollouts of the insertion environment under the shield, with real outcomes.

One compiled batch (a two-port scene under the paper's default shield) holds the nominal easy trials, a
too-large clearance, a dead proposal service and a wrong-port binding, each with its expected failure; a
second (a shield box wide enough for a stiff schedule) holds a 2 mm misalignment under a compliant and a
stiff schedule. Every trial must be free of applied passivity violations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.nominal import nominal_source, scripted_settings
from envs.rollout import rollout
from envs.scene import MATERIAL_NAMES, SceneConfig
from envs.tasks import nominal_task, sample_task
from tests.builders import offline_audit
from paco_jax.audit import CHECKS
from paco_jax.config import GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.constants import COMPLIANT
from paco_jax.types import Schedule

EASY = 4


def _stack(items):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


@pytest.fixture(scope="module")
def default_batch():
    env = InsertionEnv(EnvConfig(scene=SceneConfig(num_ports=2)))
    scene = env.config.scene
    keys = jax.random.split(jax.random.key(2026), EASY)
    easy = [sample_task(k, scene, "easy", shuffle_layout=False) for k in keys]
    cases = easy + [
        nominal_task(scene, clearance_m=0.003, belief_error_m=(0.001, 0.0, 0.0)),  # sloppy port: off-axis at depth
        nominal_task(scene),  # dead service
        nominal_task(scene),  # binds the other port
        nominal_task(scene, shift_time_s=0.1, shift=(0.003, 0.0, 0.0)),  # the fixture moves away mid-approach
    ]
    settings = [scripted_settings()] * EASY + [scripted_settings(), scripted_settings(deliver=False),
                                               scripted_settings(target=1), scripted_settings()]
    run = jax.jit(jax.vmap(lambda p, k, s: rollout(env, p, k, nominal_source(), settings=s)))
    _, records, outcome = run(_stack(cases), jax.random.split(jax.random.key(7), len(cases)), _stack(settings))
    return env, jax.device_get(records), jax.device_get(outcome)


def test_nominal_source_inserts_every_easy_instance(default_batch):
    env, records, outcome = default_batch
    assert outcome.success[:EASY].all(), Failure(int(outcome.failure[:EASY].max())).name
    assert (outcome.depth[:EASY] >= 0.0045).all()
    assert (outcome.lateral_error[:EASY] <= env.config.reference.lateral_tolerance_m).all()
    assert np.isfinite(outcome.time_to_insert_s[:EASY]).all()
    assert (outcome.time_to_insert_s[:EASY] < env.config.max_time_s).all()


def test_too_large_clearance_reaches_depth_off_axis_and_fails_lateral(default_batch):
    _, _, outcome = default_batch
    assert outcome.failure[EASY] == Failure.LATERAL_ERROR
    assert outcome.depth[EASY] >= 0.0045 and outcome.lateral_error[EASY] > 0.0005


def test_missing_proposals_fail_the_trial_as_no_proposal_and_never_move_into_contact(default_batch):
    _, records, outcome = default_batch
    i = EASY + 1
    assert outcome.failure[i] == Failure.NO_PROPOSAL
    assert not outcome.success[i] and outcome.depth[i] < 0
    assert not records.shield.accepted[i].any()


def test_wrong_binding_inserts_into_the_other_port_and_fails_as_wrong_port(default_batch):
    _, records, outcome = default_batch
    i = EASY + 2
    assert outcome.failure[i] == Failure.WRONG_PORT
    assert (records.shield.binding[i][records.shield.accepted[i]] == 1).all()


def test_fixture_moved_mid_trial_is_missed_by_a_source_that_cannot_see_it(default_batch):
    env, records, outcome = default_batch
    i = EASY + 3
    # The reference still aims at the believed (old) position: the tip lands on the block 3 mm off axis.
    assert not outcome.success[i]
    assert outcome.failure[i] == Failure.TIMEOUT
    assert outcome.lateral_error[i] == pytest.approx(0.003, abs=3e-4)
    assert outcome.depth[i] < 0.001


def test_no_applied_passivity_violation_in_any_default_trial(default_batch):
    env, records, outcome = default_batch
    assert (outcome.passivity_violations == 0).all() and (outcome.contract_violations == 0).all()
    # The same from the traces alone (the one auditor on the records): no check breaks on any live sample,
    # and each trial's in-loop counts are the trace's.
    audited = offline_audit(env, records, direct=False)
    for name in CHECKS + ("viol", "contract"):
        assert not getattr(audited, name).any(), name
    np.testing.assert_array_equal(audited.viol.sum(axis=1), outcome.passivity_violations)
    live = ~records.shield.terminated & records.shield.dt_ok
    assert (records.shield.margin_min[live] >= 2 * ShieldConfig().d_margin - 1e-3).all()


@pytest.fixture(scope="module")
def jam_pair():
    # A stiff schedule needs a wider stiffness box than the paper's (2000 N/m); the governor keeps the
    # paper's thresholds.
    env = InsertionEnv(EnvConfig(shield=ShieldConfig(stiffness_max=20000.0)))
    stiff = Schedule(mass=(1.0,) * 3 + (0.1,) * 3, damping=(500.0,) * 3 + (50.0,) * 3,
                     stiffness=(20000.0, 20000.0, 2000.0, 2000.0, 2000.0, 2000.0))
    # Metal: its 40 N limit lets the jam build up to the governor's thresholds (plastic would fail first, on
    # its own 6.5 N limit, as PART_OVERLOAD).
    task = nominal_task(env.config.scene, chamfer_m=0.0025, belief_error_m=(0.002, 0.0, 0.0),
                        material=MATERIAL_NAMES.index("metal"))
    run = jax.jit(jax.vmap(lambda p, k, s: rollout(env, p, k, nominal_source(), settings=s)))
    _, records, outcome = run(_stack([task, task]), jax.random.split(jax.random.key(3), 2),
                              _stack([scripted_settings(COMPLIANT), scripted_settings(stiff)]))
    return jax.device_get(records), jax.device_get(outcome)


def test_compliant_schedule_slides_down_the_chamfer_through_a_2mm_misalignment(jam_pair):
    _, outcome = jam_pair
    assert outcome.success[0]
    assert outcome.governor_events[0] == 0


def test_stiff_schedule_jams_on_the_chamfer_and_the_governor_reacts(jam_pair):
    records, outcome = jam_pair
    assert not outcome.success[1]
    assert outcome.peak_lateral_force[1] > ShieldConfig().soft_lateral_force_n
    assert outcome.governor_events[1] & (GovernorEvent.SOFT_FORCE | GovernorEvent.FORCE_IMPULSE | GovernorEvent.HARD_FORCE)
    modes = records.shield.governor_mode[1]
    assert (modes >= GovernorMode.SOFT).any()
    # Once the governor intervenes the velocity scale drops below one.
    assert (records.shield.velocity_scale[1][modes >= GovernorMode.SOFT] < 1).all()
    assert (outcome.passivity_violations == 0).all()
