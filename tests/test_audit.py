"""The auditor `paco_jax/audit.py` can fail: every check on hand-built samples, a negative control per
conclusion on dynamic runs, and a mutation test per check.

1. Unit cases. A consistent sample (schedules in the box, Alg. 3's tank booked by a numpy re-derivation
   written here, a port interval whose residual is -1/2 K dt^2 v^2 <= 0) passes every check; each
   perturbation then flags exactly the checks it should, and no other. Masks (`applied`, `has_interval`,
   `shield_tank`), NaN beta, tolerances and batching are pinned down too, and the module is shown to
   import nothing of the shield.
2. Negative controls. In the `pressing_contact` scene of `experiments/dynamic_contract.py` (a hand presses
   the port into a 3000 N/m wall and sways it) a source at the control rate proposes stream S1: mass
   steps 0.5 <-> 5 kg every 20 ms, stiffness steps 50 <-> 2000 N/m offset by 8 ms, damping 3 N s/m (below
   the 5 N s/m box). The full shield keeps every conclusion on it; each ablation breaks its own:
   box (enable_box=False), margin (enable_margin=False), tank bounds (enable_tank=False), Eq. 7 and the
   storage inequality (no tank at all: enable_tank=False, enable_tank_accounting=False), the residual
   (a forward-Euler port; a port that applies the schedule one sample late), non-finite (enable_gate=False
   with NaN stiffness proposals), Alg. 3 (the tankless runtime claiming Alg. 3). No ablation can report a
   beta outside [0, 1] (it is min(1, a ratio >= 0) or 1), so beta's control is a corrupted record.
3. Mutations. Each check patched to "always passes" makes its negative control fail
   (`test_weakening_any_check_makes_its_negative_control_fail`).

Runtime: about 60 s on 2 CPU cores (16 scripted runs of 400 samples, float32 and float64, compiled once each).
"""

from __future__ import annotations

import ast
import functools
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.dynamic_contract import scripted_run
from paco_jax import audit
from paco_jax.audit import (CHECKS, AuditSample, AuditTolerances, audit_sample, count_violations,
                            default_tolerances)
from paco_jax.config import ShieldConfig
from paco_jax.types import Schedule

CONFIG = ShieldConfig()
ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = 400


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param == "float64")
    yield np.dtype(request.param)
    jax.config.update("jax_enable_x64", previous)


# ------------------------------------------------------------------------------------------ unit cases

def _alg3_tank(theta_prev: Schedule, theta: Schedule, tank_prev, position, velocity, dt, config=CONFIG):
    """Alg. 3's E_k for an applied theta_k (beta folded into it), in numpy float64, for building samples."""
    x_bar = np.abs(position) + np.asarray(config.position_pad)
    v_bar = np.abs(velocity) + np.asarray(config.velocity_pad)
    charge = 0.5 * np.sum(np.maximum(theta.mass - theta_prev.mass, 0) * v_bar**2) + 0.5 * np.sum(
        np.maximum(theta.stiffness - theta_prev.stiffness, 0) * x_bar**2)
    credit = dt * np.sum(theta_prev.damping * velocity**2)
    return min(config.tank_max, tank_prev + credit) - config.alpha * charge


def base_sample() -> dict:
    """A sample that satisfies every conclusion (float64 numpy fields; `make` casts them)."""
    prev = Schedule(np.full(6, 2.0), np.full(6, 40.0), np.full(6, 500.0))
    position = 0.01 * np.array([1.0, -1.0, 2.0, 0.5, -0.5, 1.0])
    velocity = 0.05 * np.array([1.0, 2.0, -1.0, 0.5, 1.0, -2.0])
    dt = 1 / 250
    # An interval ending at (x, v) from (x - dt v, v) under F = D v + K x: residual -1/2 K dt^2 v^2 <= 0.
    force = prev.damping * velocity + prev.stiffness * position
    return dict(theta_prev=prev, theta=prev, tank_prev=8.0, tank=_alg3_tank(prev, prev, 8.0, position, velocity, dt),
                beta=1.0, dt_s=dt, position_prev=position - dt * velocity, velocity_prev=velocity, position=position,
                velocity=velocity, force=force, has_interval=True, applied=True, shield_tank=True)


def make(fields: dict, dtype) -> AuditSample:
    cast = lambda v: jnp.asarray(v) if isinstance(v, (bool, np.bool_)) else jnp.asarray(v, dtype)  # noqa: E731
    return AuditSample(**{k: jax.tree.map(cast, v) if isinstance(v, Schedule) else cast(v) for k, v in fields.items()})


def flagged(fields: dict, dtype, tolerances=None) -> set:
    result = audit_sample(CONFIG, make(fields, dtype), tolerances)
    return {name for name in CHECKS if bool(getattr(result, name))}


def _with_axis(values, axis, value):
    values = np.array(values, float)
    values[axis] = value
    return values


def perturbations():
    """name -> (fields, the checks it must flag, exactly)."""
    base = base_sample()
    prev, x, v, dt = base["theta_prev"], base["position"], base["velocity"], base["dt_s"]
    cases = {}
    # Damping below its box (margin 2 D = 9 >= 4 still holds; damping is not charged).
    theta = prev._replace(damping=_with_axis(prev.damping, 0, 4.5))
    cases["damping below the box"] = (dict(base, theta=theta), {"box"})
    # A mass jump 0.01 kg beyond what the damping backs, with Alg. 3's tank booked for it.
    jump = 2 * dt * (prev.damping[1] - CONFIG.d_margin) + 0.01
    theta = prev._replace(mass=_with_axis(prev.mass, 1, prev.mass[1] + jump))
    cases["margin-short mass jump"] = (dict(base, theta=theta, tank=_alg3_tank(prev, theta, 8.0, x, v, dt)), {"margin"})
    # The same on a rotation axis, and a stiffness above its box there: every axis is checked.
    jump = 2 * dt * (prev.damping[4] - CONFIG.d_margin) + 0.01
    theta = prev._replace(mass=_with_axis(prev.mass, 4, prev.mass[4] + jump))
    cases["margin-short jump on a rotation axis"] = (
        dict(base, theta=theta, tank=_alg3_tank(prev, theta, 8.0, x, v, dt)), {"margin"})
    theta = prev._replace(stiffness=_with_axis(prev.stiffness, 5, 2001.0))
    cases["stiffness above the box on a rotation axis"] = (
        dict(base, theta=theta, tank=_alg3_tank(prev, theta, 8.0, x, v, dt)), {"box"})
    # A stiffness step booked in full from a nearly empty tank (beta = 1): E_k below E_min.
    theta = prev._replace(stiffness=_with_axis(prev.stiffness, 2, 2000.0))
    tank = _alg3_tank(prev, theta, 0.6, x, v, dt)
    assert tank < CONFIG.tank_min
    cases["tank overdrawn"] = (dict(base, theta=theta, tank_prev=0.6, tank=tank), {"tank_bounds"})
    cases["beta above 1"] = (dict(base, beta=1.5), {"beta"})
    cases["no beta from a runtime claiming Alg. 3"] = (dict(base, beta=np.nan), {"beta"})
    cases["tank booked 0.05 J too low"] = (dict(base, tank=base["tank"] - 0.05), {"alg3"})
    cases["beta < 1 with a full tank"] = (dict(base, beta=0.7), {"alg3"})
    # A stiffness step that a runtime without a tank does not pay for: Eq. 7, hence the storage inequality.
    cases["unpaid stiffness step"] = (dict(base, theta=theta, tank=base["tank_prev"], shield_tank=False),
                                      {"eq7", "storage"})
    # The port was given 5 N s/m less force than it integrated: the interval is not passive.
    cases["non-passive interval"] = (dict(base, force=base["force"] - 5.0 * v), {"residual", "storage"})
    cases["NaN in the interval's start"] = (dict(base, position_prev=_with_axis(base["position_prev"], 3, np.nan)),
                                            {"nonfinite", "residual", "storage"})
    # The port's own step given (the robot loop's): the tank credited for an interval 10 % longer than the
    # step the port integrated (and dissipated) it with breaks the storage inequality only.
    longer = 1.1 * dt
    cases["tank credited for a longer interval than the port's step"] = (
        dict(base, dt_s=longer, port_dt_s=dt, tank=_alg3_tank(prev, prev, 8.0, x, v, longer)), {"storage"})
    cases["a non-finite port step"] = (dict(base, port_dt_s=np.nan), {"nonfinite", "residual", "storage"})
    return cases


def test_a_consistent_sample_passes_every_check_with_zero_box_margin_and_tank_tolerance(dtype):
    assert flagged(base_sample(), dtype) == set()
    exact = default_tolerances(dtype)._replace(margin_rel=0.0)
    assert flagged(base_sample(), dtype, exact) == set()
    assert flagged(dict(base_sample(), port_dt_s=base_sample()["dt_s"]), dtype) == set()  # the port's step = dt


@pytest.mark.parametrize("case", list(perturbations()))
def test_each_perturbation_flags_exactly_its_own_checks(case, dtype):
    fields, expected = perturbations()[case]
    result = audit_sample(CONFIG, make(fields, dtype))
    assert {name for name in CHECKS if bool(getattr(result, name))} == expected
    assert bool(result.contract)
    assert bool(result.viol) == bool(expected & {"box", "margin"})


@pytest.mark.parametrize("dt", [0.0, -0.004, np.nan, np.inf])
def test_an_invalid_dt_on_an_applied_sample_is_reported_as_nonfinite(dt, dtype):
    """Eq. 3 and P_D need dt > 0: a runtime that applies a schedule over such a sample breaks the contract."""
    assert "nonfinite" in flagged(dict(base_sample(), dt_s=dt), dtype)


def test_margin_check_flags_one_ulp_short_of_twice_d_margin_with_zero_tolerance():
    """In float64, rho = 2 D - dM/dt exactly at 2 d_margin passes; one ulp of the jump beyond fails."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        base = base_sample()
        prev, dt = base["theta_prev"], 0.0625  # dyadic: 2 D - dM / dt is exact for dyadic D and M
        exact = AuditTolerances()
        edge = prev.mass[0] + 2 * dt * (prev.damping[0] - CONFIG.d_margin)  # 2 + 4.75: rho = 80 - 76 = 4
        theta = prev._replace(mass=_with_axis(prev.mass, 0, edge))
        fields = dict(base, dt_s=dt, theta=theta)
        assert "margin" not in flagged(fields, np.float64, exact)
        beyond = prev._replace(mass=_with_axis(prev.mass, 0, np.nextafter(edge, np.inf)))
        assert "margin" in flagged(dict(fields, theta=beyond), np.float64, exact)
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_tolerances_bound_each_balance_and_nothing_passes_beyond_them():
    """Eq. 7 excess at 0.5x the energy tolerance passes, at 2x fails (float64, a runtime without a tank)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        base = dict(base_sample(), shield_tank=False, has_interval=False)
        sample = make(base, np.float64)
        q = audit.audit_quantities(CONFIG, sample)
        tolerance = 1e-6
        for factor, violated in ((0.5, False), (2.0, True)):
            extra = factor * tolerance * float(q.eq7_scale) / (1 - factor * tolerance)
            fields = dict(base, tank=base["tank"] + extra - float(q.eq7_excess))
            result = audit_sample(CONFIG, make(fields, np.float64), AuditTolerances(energy_rel=tolerance))
            assert bool(result.eq7) is violated, factor
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_masks_audit_only_applied_samples_and_intervals_only_where_there_is_one(dtype):
    nan_everywhere = {k: (jax.tree.map(lambda a: np.full_like(a, np.nan), v) if isinstance(v, Schedule)
                          else np.full_like(np.asarray(v, float), np.nan)) for k, v in base_sample().items()
                      if k not in ("has_interval", "applied", "shield_tank")}
    assert flagged(dict(base_sample(), **nan_everywhere, applied=False), dtype) == set()
    garbage = dict(position_prev=np.full(6, np.nan), velocity_prev=np.full(6, np.inf), force=np.full(6, np.nan))
    assert flagged(dict(base_sample(), **garbage, has_interval=False), dtype) == set()
    # A runtime without a tank (shield_tank False) may report no beta and book nothing.
    tankless = dict(base_sample(), beta=np.nan, shield_tank=False, tank=base_sample()["tank"] - 0.05)
    assert flagged(tankless, dtype) == set()


def test_batched_jitted_and_vmapped_audits_agree(dtype):
    cases = [fields for fields, _ in perturbations().values()] + [base_sample()]
    cases = [dict(fields, port_dt_s=fields.get("port_dt_s", fields["dt_s"])) for fields in cases]  # one structure
    samples = [make(fields, dtype) for fields in cases]
    batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *samples)
    direct = audit_sample(CONFIG, batch)
    mapped = jax.jit(jax.vmap(lambda s: audit_sample(CONFIG, s)))(batch)
    for name in audit.AuditResult._fields:
        np.testing.assert_array_equal(getattr(direct, name), getattr(mapped, name), err_msg=name)
    counts = count_violations(direct, batch)
    assert int(counts.audited) == len(cases) and int(counts.contract) == len(cases) - 1
    assert counts.contract.dtype == jnp.int32


@pytest.mark.parametrize("field, value", [("margin_rel", -1e-9), ("energy_rel", float("nan")), ("box_rel", True),
                                          ("tank_abs", "0")])
def test_bad_tolerances_are_a_clear_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"AuditTolerances.{field} must be a finite number >= 0"):
        audit_sample(CONFIG, make(base_sample(), np.float32), AuditTolerances()._replace(**{field: value}))


def test_the_auditor_imports_nothing_of_the_shield():
    tree = ast.parse((ROOT / "paco_jax" / "audit.py").read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert {m for m in imported if m.startswith("paco_jax")} == {"paco_jax.config", "paco_jax.types"}
    assert "jax" not in imported and "jax.numpy" not in imported  # numpy only: the robot audits its records
    code = ("import sys, paco_jax.audit; print(sorted(m for m in sys.modules if m.startswith('paco_jax.')), "
            "sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'jaxlib'))))")
    loaded = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                            env={"PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}).stdout
    assert loaded.split() == ["['paco_jax.audit',", "'paco_jax.config',", "'paco_jax.types']", "[]"], loaded


# ------------------------------------------------------------------------------------ negative controls

def stream_s1(step, position, velocity, nan_every=0):
    """Mass steps 0.5 <-> 5 kg every 5 samples, stiffness steps 50 <-> 2000 N/m offset by 2, damping 3 N s/m."""
    del position, velocity
    mass = jnp.where((step // 5) % 2 == 1, 5.0, 0.5)
    stiffness = jnp.where(((step + 2) // 5) % 2 == 1, 2000.0, 50.0)
    if nan_every:
        stiffness = jnp.where(step % nan_every == nan_every // 2, jnp.nan, stiffness)
    return Schedule(jnp.full(6, 1.0) * mass, jnp.full(6, 3.0), jnp.full(6, 1.0) * stiffness)


CONTROL_CONFIGS = {
    "full": CONFIG,
    "no_box": CONFIG.replace(enable_box=False),
    "no_margin": CONFIG.replace(enable_margin=False),
    "no_tank": CONFIG.replace(enable_tank=False),
    "no_tank_accounting": CONFIG.replace(enable_tank=False, enable_tank_accounting=False),
    "no_gate": CONFIG.replace(enable_gate=False),
}


@functools.lru_cache(maxsize=None)
def records(config_name: str, dtype_name: str, port: str = "backward_euler", nan_every: int = 0):
    """(AuditSample, Trace) of a scripted S1 run, as numpy (one compile per argument set)."""
    assert jnp.zeros(()).dtype == np.dtype(dtype_name), "the x64 flag and the dtype disagree"
    config = CONTROL_CONFIGS[config_name]
    run = jax.jit(lambda: scripted_run(config, functools.partial(stream_s1, nan_every=nan_every), STEPS,
                                       dtype_name, port))
    return jax.device_get(run())


def audit_counts(config_name, samples: AuditSample, **changes):
    """Per-check counts of an audit of the records (eager: a patched check takes effect at once)."""
    samples = jax.tree.map(jnp.asarray, samples._replace(**changes))
    return count_violations(audit_sample(CONTROL_CONFIGS[config_name], samples), samples)


def violations(counts) -> dict:
    return {name: int(getattr(counts, name)) for name in CHECKS if int(getattr(counts, name))}


def check_full_shield_keeps_every_conclusion_on_stream_s1(dtype):
    samples, trace = records("full", dtype.name)
    counts = audit_counts("full", samples)
    assert int(counts.audited) == STEPS and int(counts.intervals) == STEPS - 1
    assert violations(counts) == {}
    # The stream is hard: it is finite, margin-short, tank-limited, and the port moves in contact.
    assert (trace.beta < 1).sum() > 20 and (trace.theta.damping > 5).any()
    assert np.abs(samples.velocity).max() > 0.05 and np.ptp(samples.position[:, 2]) > 1e-3


def check_box_negative_control(dtype):
    counts = audit_counts("no_box", records("no_box", dtype.name)[0])
    assert counts.box > 0.5 * STEPS, violations(counts)
    assert violations(counts).keys() == {"box"}


def check_margin_negative_control(dtype):
    counts = audit_counts("no_margin", records("no_margin", dtype.name)[0])
    assert counts.margin > 0, violations(counts)
    assert violations(counts).keys() == {"margin"}


def check_tank_bounds_negative_control(dtype):
    samples, trace = records("no_tank", dtype.name)
    counts = audit_counts("no_tank", samples)
    assert counts.tank_bounds > 0, violations(counts)
    assert trace.tank_energy.min() < 0  # booked unclamped: the tank is overdrawn
    # Booking E for every switch still pays for it: Eq. 7 and the storage inequality hold (see
    # experiments/contract.py for the proof).
    assert violations(counts).keys() == {"tank_bounds"}


def check_eq7_negative_control(dtype):
    samples, trace = records("no_tank_accounting", dtype.name)
    counts = audit_counts("no_tank_accounting", samples)
    assert counts.eq7 > 0, violations(counts)
    np.testing.assert_array_equal(trace.tank_energy, CONFIG.tank_initial)  # E constant: never out of bounds
    assert violations(counts).keys() == {"eq7", "storage"}


def check_storage_negative_control(dtype):
    counts = audit_counts("no_tank_accounting", records("no_tank_accounting", dtype.name)[0])
    assert counts.storage > 0, violations(counts)


def check_residual_negative_control(dtype):
    for port in ("forward_euler", "late_schedule"):
        counts = audit_counts("full", records("full", dtype.name, port)[0])
        assert counts.residual > 0, (port, violations(counts))
        assert violations(counts).keys() <= {"residual", "storage"}, (port, violations(counts))


def check_nonfinite_negative_control(dtype):
    samples, _ = records("no_gate", dtype.name, nan_every=50)
    counts = audit_counts("no_gate", samples)
    assert counts.nonfinite > 0, violations(counts)


def check_beta_negative_control(dtype):
    """No ablation can report beta outside [0, 1]; a corrupted record of the full shield can."""
    samples, _ = records("full", dtype.name)
    beta = np.where(np.arange(STEPS) % 7 == 3, 1.25, samples.beta).astype(dtype)
    counts = audit_counts("full", samples, beta=beta)
    assert int(counts.beta) == len(range(3, STEPS, 7)), violations(counts)
    assert int(audit_counts("full", samples, beta=np.full(STEPS, np.nan, dtype)).beta) == STEPS


def check_alg3_negative_control(dtype):
    samples, _ = records("no_tank_accounting", dtype.name)
    counts = audit_counts("no_tank_accounting", samples, shield_tank=np.ones(STEPS, bool))
    assert counts.alg3 > 0, violations(counts)
    full = records("full", dtype.name)[0]
    scaled = np.where(full.tank > CONFIG.tank_min + 1, 0.5, full.beta).astype(dtype)
    changed = int((scaled != full.beta).sum())
    assert changed > 0 and int(audit_counts("full", full, beta=scaled).alg3) == changed


NEGATIVE_CONTROLS = {
    "nonfinite": check_nonfinite_negative_control, "box": check_box_negative_control,
    "margin": check_margin_negative_control, "tank_bounds": check_tank_bounds_negative_control,
    "beta": check_beta_negative_control, "alg3": check_alg3_negative_control, "eq7": check_eq7_negative_control,
    "residual": check_residual_negative_control, "storage": check_storage_negative_control,
}


def test_the_full_shield_keeps_every_conclusion_on_the_stream_of_the_negative_controls(dtype):
    check_full_shield_keeps_every_conclusion_on_stream_s1(dtype)


def test_box_check_reports_the_shield_without_its_box_stage(dtype):
    check_box_negative_control(dtype)


def test_margin_check_reports_the_shield_without_its_margin_stage(dtype):
    check_margin_negative_control(dtype)


def test_tank_bounds_check_reports_the_shield_that_books_but_never_scales(dtype):
    check_tank_bounds_negative_control(dtype)


def test_eq7_check_reports_the_shield_without_any_tank(dtype):
    check_eq7_negative_control(dtype)


def test_storage_check_reports_the_shield_without_any_tank(dtype):
    check_storage_negative_control(dtype)


def test_residual_check_reports_non_passive_ports(dtype):
    check_residual_negative_control(dtype)


def test_nonfinite_check_reports_nan_schedules_the_open_gate_lets_through(dtype):
    check_nonfinite_negative_control(dtype)


def test_beta_check_reports_a_beta_outside_the_unit_interval_or_missing(dtype):
    check_beta_negative_control(dtype)


def test_alg3_check_reports_a_runtime_that_claims_the_tank_but_books_nothing(dtype):
    check_alg3_negative_control(dtype)


def test_the_numpy_audit_is_the_jax_audit_flag_for_flag_on_every_negative_control(dtype):
    """The robot's records are audited in numpy (no JAX on the robot): the same function, the same verdicts."""
    flagged_total = dict.fromkeys(CHECKS, 0)
    for name, port, nan_every in (("full", "backward_euler", 0), ("full", "forward_euler", 0),
                                  ("full", "late_schedule", 0), ("no_box", "backward_euler", 0),
                                  ("no_margin", "backward_euler", 0), ("no_tank", "backward_euler", 0),
                                  ("no_tank_accounting", "backward_euler", 0), ("no_gate", "backward_euler", 50)):
        samples, _ = records(name, dtype.name, port, nan_every)
        assert isinstance(samples.theta.mass, np.ndarray)
        in_numpy = audit_sample(CONTROL_CONFIGS[name], samples)
        in_jax = audit_sample(CONTROL_CONFIGS[name], jax.tree.map(jnp.asarray, samples))
        for check in CHECKS + ("viol", "contract"):
            flags = getattr(in_numpy, check)
            assert isinstance(flags, np.ndarray) and flags.shape == (STEPS,), (name, check)
            np.testing.assert_array_equal(flags, np.asarray(getattr(in_jax, check)), err_msg=f"{name} {port} {check}")
            if check in flagged_total:
                flagged_total[check] += int(flags.sum())
    assert all(flagged_total[check] > 0 for check in CHECKS if check not in ("beta", "alg3")), flagged_total


def test_every_check_has_a_negative_control():
    assert set(NEGATIVE_CONTROLS) == set(CHECKS)


@pytest.mark.parametrize("check", CHECKS)
def test_weakening_any_check_makes_its_negative_control_fail(check, monkeypatch):
    """A mutation: the check always passes. Its negative control (float32) must then fail."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        NEGATIVE_CONTROLS[check](np.dtype(np.float32))  # passes unmutated
        monkeypatch.setattr(audit, f"{check}_violated", lambda *args: jnp.zeros((), bool))
        with pytest.raises(AssertionError):
            NEGATIVE_CONTROLS[check](np.dtype(np.float32))
    finally:
        jax.config.update("jax_enable_x64", previous)
