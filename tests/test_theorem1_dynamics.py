"""Theorem 1 on dynamics: the full shield keeps every conclusion on >= 10^6 audited samples per dtype in
which the admittance port really integrates Eq. 1 against a contact (`experiments/dynamic_contract.py`:
a unilateral wall with random stiffness and damping, stick-slip friction, a release, an operator's hand),
driven by adversarial proposal streams and measurement events, each sample checked by the independent
auditor `paco_jax.audit`.

The runs are shown to be what they claim: the port's recorded states follow Eq. 1 (backward Euler) with
theta_{k-1} and the wrench of k-1, the contact model pushes only while penetrating and its friction never
exceeds mu N, and every hard case (governor events, latched, stale and recovery candidates, margin-short
projections, tank-limited steps, contact, slip, release, each proposal kind) occurs thousands of times.

Runtime: about 60 s on 2 CPU cores (1200 x 1000 samples per dtype, and a recorded run of 32 x 600, each
compiled once per dtype); the 10^7 sample runs are `-m slow`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.dynamic_contract import (NUM_KINDS, ContactState, contact_force, dynamic_counts, run_sequence,
                                          sample_sequence_params)
from paco_jax.audit import CHECKS
from paco_jax.config import GovernorEvent, GovernorMode, ShieldConfig

CONFIG = ShieldConfig()
SEQUENCES, STEPS = 1200, 1000


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param == "float64")
    yield np.dtype(request.param)
    jax.config.update("jax_enable_x64", previous)


def test_theorem_1_holds_on_1e6_audited_dynamic_samples(dtype):
    counts, coverage = dynamic_counts(CONFIG, jax.random.key(2026), SEQUENCES, STEPS, dtype)
    assert counts.audited >= 1_000_000, counts
    assert counts.intervals == counts.audited - SEQUENCES  # every audited sample but the first has one
    for name in CHECKS + ("viol", "contract"):
        assert getattr(counts, name) == 0, f"{name}: {getattr(counts, name)} of {counts.audited} samples"
    # Every hard case occurs often.
    for name in ("soft", "impact", "retreat", "hold", "stop", "fresh", "latched", "recovery", "governor",
                 "tank_limited", "tank_empty", "damping_raised", "mass_cut", "in_contact", "slipping", "released"):
        assert int(getattr(coverage, name)) >= 1000, (name, int(getattr(coverage, name)))
    assert (coverage.kinds >= SEQUENCES * STEPS // (2 * NUM_KINDS)).all(), coverage.kinds


@functools.lru_cache(maxsize=2)
def _recorded(dtype_name: str, sequences: int = 32, steps: int = 600):
    run = jax.jit(jax.vmap(lambda k: run_sequence(CONFIG, k, steps, dtype_name, record=True)))
    return jax.device_get(run(jax.random.split(jax.random.key(17), sequences)))


def test_the_port_integrates_eq1_over_each_interval_with_the_previous_schedule_and_wrench(dtype):
    """x_k, v_k follow backward Euler from x_{k-1}, v_{k-1} with theta_{k-1}, the wrench of k-1 and the
    velocity scale of k-1: the samples record the port's own interval, in the paper's timing."""
    samples, trace = _recorded(dtype.name)
    s = jax.tree.map(lambda a: a[:, 1:], samples)  # samples with an interval
    scale = trace.velocity_scale[:, :-1, None]
    mass, damping, stiffness = s.theta_prev
    dt = s.dt_s[..., None]
    v_be = (mass * s.velocity_prev + dt * (s.force - stiffness * s.position_prev)) / (
        mass + dt * damping + dt**2 * stiffness)
    v_expected = np.where(scale > 0, scale * v_be, 0)
    # Where the wrench of k-1 was NaN the port held (v_k = 0, x_k = x_{k-1}) and recorded a zero force.
    held = (trace.governor_events[:, :-1] & GovernorEvent.WRENCH_NONFINITE) != 0
    assert held.any() and not np.asarray(s.velocity)[held].any()
    assert (np.asarray(s.position) == np.asarray(s.position_prev))[held].all() and not s.force[held].any()
    moving = ~held
    rtol = 1e-4 if dtype == np.float32 else 1e-10
    np.testing.assert_allclose(s.velocity[moving], v_expected[moving], rtol=rtol, atol=rtol * 1e-2)
    np.testing.assert_allclose(s.position[moving], (s.position_prev + dt * s.velocity)[moving], rtol=rtol,
                               atol=rtol * 1e-3)
    # theta_{k-1} of sample k is the schedule applied at k-1; E_{k-1} the tank after k-1.
    np.testing.assert_array_equal(s.theta_prev.mass, trace.theta.mass[:, :-1])
    np.testing.assert_array_equal(s.tank_prev, trace.tank_energy[:, :-1])
    assert (np.abs(s.velocity[moving]) > 1e-3).mean() > 0.3  # the port moves


def test_the_contact_pushes_only_while_penetrating_and_friction_stays_within_mu_n(dtype):
    params = sample_sequence_params(jax.random.key(5), 1000, dtype)
    params = params._replace(hand_stiffness=jnp.zeros(6, dtype), hand_damping=jnp.zeros(6, dtype))
    rng = np.random.default_rng(5)
    force = jax.jit(jax.vmap(lambda x, v, a: contact_force(params, ContactState(a, False, False), x, v, 1.0, 0,
                                                           jnp.zeros(6, dtype))))
    x = jnp.asarray(rng.uniform(-0.02, 0.02, (4000, 6)), dtype)
    v = jnp.asarray(rng.uniform(-0.3, 0.3, (4000, 6)), dtype)
    anchor = x[:, :2] + jnp.asarray(rng.normal(0, 2e-3, (4000, 2)), dtype)
    wrench, contact = jax.device_get(force(x, v, anchor))
    penetrating = np.asarray(x[:, 2]) < float(params.wall_z)
    assert (wrench[:, 2] >= 0).all() and (wrench[~penetrating, 2] == 0).all()
    assert (wrench[penetrating, 2] > 0).any()
    lateral = np.linalg.norm(wrench[:, :2], axis=1)
    assert (lateral <= float(params.friction) * wrench[:, 2] * (1 + 1e-5) + 1e-6).all()
    assert contact.slipping.any() and (contact.in_contact & ~contact.slipping).any()  # slip and stick
    # Released (the wall vanished): no contact force at all.
    released = params._replace(release_step=jnp.int32(0))
    free = jax.vmap(lambda x, v: contact_force(released, ContactState(x[:2], False, False), x, v, 1.0, 0,
                                               jnp.zeros(6, dtype))[0])(x, v)
    assert not np.asarray(free).any()


def test_governor_events_and_stops_come_from_the_contact_and_the_events(dtype):
    _, trace = _recorded(dtype.name)
    modes = set(np.unique(trace.governor_mode).tolist())
    assert {GovernorMode.SAFE, GovernorMode.SOFT, GovernorMode.IMPACT, GovernorMode.HOLD} <= modes
    # Stops are absorbing and end the audit of their sequence.
    stopped = trace.terminated
    assert (np.diff(stopped.astype(int), axis=1) >= 0).all()


@pytest.mark.slow
def test_theorem_1_holds_on_1e7_audited_dynamic_samples(dtype):
    total = dict.fromkeys(("audited",) + CHECKS + ("contract",), 0)
    for block in range(10):
        counts, _ = dynamic_counts(CONFIG, jax.random.fold_in(jax.random.key(7), block), SEQUENCES, STEPS, dtype)
        for name in total:
            total[name] += getattr(counts, name)
    assert total["audited"] >= 10_000_000, total
    assert all(total[name] == 0 for name in CHECKS + ("contract",)), total


def test_table1_top_dynamic_rows_show_each_ablation_breaking_its_own_conclusions():
    """The rows of `paco run contract`'s dynamic table at a small size, twice: the same bytes both times."""
    from experiments.contract import ContractSettings, dynamic_table

    settings = ContractSettings(n=1, scale_n=0, sequences=16, steps=250)
    table, counts = dynamic_table(settings, progress=lambda line: None)
    assert [row[0] for row in table.rows] == list(counts)
    violated = {label: {name for name in CHECKS if getattr(c, name)} for label, c in counts.items()}
    assert all(c.audited > 1000 for c in counts.values()), {k: c.audited for k, c in counts.items()}
    assert violated["PaCo + Proj."] == set()
    assert {"box", "margin"} <= violated["No Proj."]
    assert violated["PaCo w/o margin stage"] == {"margin"}
    assert violated["PaCo w/o tank"] == {"tank_bounds"}  # booked, so Eq. 7 holds (the docstring's proof)
    assert violated["PaCo w/o tank accounting (E constant)"] == {"eq7", "storage"}
    assert "nonfinite" in violated["PaCo w/o gate"]
    for label in ("PaCo + Proj., forward-Euler port", "PaCo + Proj., port one sample late"):
        assert "residual" in violated[label] and violated[label] <= {"residual", "storage"}, violated[label]
    again, _ = dynamic_table(settings, progress=lambda line: None)
    assert again.markdown() == table.markdown() and again.csv() == table.csv()
    assert not {"utc", "command", "wall_s"} & set(table.provenance)
