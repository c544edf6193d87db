"""Property tests of the shield's per-axis maths: `project` (Alg. 2), `tank_update` (Alg. 3), `recovery` (R of
Sec. Guarded Execution) and `admittance_step` (Eq. 1 / Eq. 6), in float32 and float64.

Every function is jitted once at module level; hypothesis then calls the compiled function on many
examples. Inputs are drawn in the dtype under test, so what is checked is exactly what the shield computes.
"""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from paco_jax.admittance import admittance_step
from paco_jax.config import ShieldConfig
from paco_jax.energy import margin
from paco_jax.shield import project, recovery, tank_update
from paco_jax.types import Schedule

DEFAULT = ShieldConfig()
# A narrow damping box whose floor sits on the margin: raising damping often cannot support the mass jump,
# so the mass-cut branch of Alg. 2 runs, and D - d_margin can be exactly zero.
NARROW = ShieldConfig(damping_min=2.0, damping_max=12.0, recovery_damping=8.0, hold_damping=12.0)
CONFIGS = {"default": DEFAULT, "narrow": NARROW}

PROJECT = jax.jit(project, static_argnums=0)
TANK_UPDATE = jax.jit(tank_update, static_argnums=0)
RECOVERY = jax.jit(recovery, static_argnums=0)
MARGIN = jax.jit(margin)
ADMITTANCE = jax.jit(admittance_step)

PROPERTY_SETTINGS = settings(max_examples=120, deadline=None, derandomize=True,
                             suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(params=[np.float32, np.float64], ids=["float32", "float64"])
def dtype(request):
    """Run the test in float32, then again with `jax_enable_x64` on in float64; restore the flag after."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param is np.float64)
    yield np.dtype(request.param)
    jax.config.update("jax_enable_x64", previous)


# ------------------------------------------------------------------------------------------ strategies

def _width(dtype) -> int:
    return 8 * np.dtype(dtype).itemsize


# Subnormal numbers are left out everywhere: XLA on CPU flushes them to zero, numpy does not, so a
# subnormal input would only test that difference.

def within(dtype, low, high):
    """Floats of `dtype` in [dtype(low), dtype(high)] (the box as the shield compares it, in that dtype)."""
    return st.floats(float(dtype.type(low)), float(dtype.type(high)), width=_width(dtype), allow_subnormal=False)


def any_finite(dtype):
    """Any finite value of `dtype`, weighted toward huge, negative, zero and near-box values."""
    return st.one_of(
        hnp.from_dtype(dtype, allow_nan=False, allow_infinity=False, allow_subnormal=False),
        st.floats(-3e3, 3e3, width=_width(dtype), allow_subnormal=False),
        st.sampled_from([0.0, -0.0, 0.1, 5.0, 10.0, 500.0, 2000.0, -1.0]).map(dtype.type),
    )


def positive_dt(dtype):
    """Any positive finite normal dt: tiny, control-rate, huge."""
    tiny = float(np.finfo(dtype).tiny)
    return st.one_of(
        hnp.from_dtype(dtype, min_value=tiny, allow_nan=False, allow_infinity=False, allow_subnormal=False),
        within(dtype, 1e-4, 0.3),
        st.sampled_from([tiny, 1e-30, 1e-9, 0.004, 1.0, 1e9, 1e30]).map(dtype.type),
    )


def axes(data, dtype, element):
    return data.draw(hnp.arrays(dtype, 6, elements=element))


def box_schedule(data, dtype, config: ShieldConfig) -> Schedule:
    """A schedule inside Theta_box, per axis."""
    def draw(low, high):
        return np.array([data.draw(within(dtype, lo, hi)) for lo, hi in zip(low, high)], dtype)

    return Schedule(draw(config.mass_min, config.mass_max), draw(config.damping_min, config.damping_max),
                    draw(config.stiffness_min, config.stiffness_max))


def box_arrays(config: ShieldConfig, dtype):
    cast = lambda v: np.asarray(v, dtype)  # noqa: E731
    return ((cast(config.mass_min), cast(config.mass_max)), (cast(config.damping_min), cast(config.damping_max)),
            (cast(config.stiffness_min), cast(config.stiffness_max)))


def numpy_schedule(theta: Schedule) -> Schedule:
    return Schedule(*(np.asarray(x) for x in theta))


def assert_in_box(config: ShieldConfig, theta: Schedule, dtype):
    for values, (low, high) in zip(theta, box_arrays(config, dtype)):
        assert np.all(np.isfinite(values))
        assert np.all(values >= low) and np.all(values <= high), (values, low, high)


def exact_margin(mass, damping, prev_mass, dt):
    """rho_i of Eq. 3 in exact rational arithmetic on the floating-point values, per axis."""
    return [2 * Fraction(float(d)) - (Fraction(float(m)) - Fraction(float(p))) / Fraction(float(dt))
            for m, d, p in zip(mass, damping, prev_mass)]


config_ids = pytest.mark.parametrize("config_name", sorted(CONFIGS))


# ------------------------------------------------------------------------------------------ project

@config_ids
@PROPERTY_SETTINGS
@given(data=st.data())
def test_project_returns_a_schedule_inside_the_boxes_with_the_margin_for_any_finite_candidate(dtype, config_name,
                                                                                              data):
    config = CONFIGS[config_name]
    candidate = Schedule(*(axes(data, dtype, any_finite(dtype)) for _ in range(3)))
    prev = box_schedule(data, dtype, config)
    dt = dtype.type(data.draw(positive_dt(dtype)))
    out = numpy_schedule(PROJECT(config, candidate, prev, dt))
    assert out.mass.dtype == dtype
    assert_in_box(config, out, dtype)
    rho = np.asarray(MARGIN(out.mass, out.damping, prev.mass, dt))
    assert np.all(rho >= 2 * config.d_margin), rho
    # And in exact arithmetic on the returned numbers, up to the rounding of the two terms of rho.
    eps = Fraction(float(np.finfo(dtype).eps))
    for rho_exact, m, d, p in zip(exact_margin(out.mass, out.damping, prev.mass, dt), out.mass, out.damping,
                                  prev.mass):
        scale = 2 * Fraction(float(d)) + abs(Fraction(float(m)) - Fraction(float(p))) / Fraction(float(dt))
        assert rho_exact >= 2 * Fraction(config.d_margin) - 4 * eps * scale


def _projected_box_case(data, dtype, config_name):
    """A candidate and a previous schedule inside the box, a positive dt, and the projection's output."""
    config = CONFIGS[config_name]
    candidate = box_schedule(data, dtype, config)
    prev = box_schedule(data, dtype, config)
    dt = dtype.type(data.draw(st.one_of(within(dtype, 1e-4, 0.3), positive_dt(dtype))))
    return config, candidate, prev, dt, numpy_schedule(PROJECT(config, candidate, prev, dt))


@config_ids
@PROPERTY_SETTINGS
@given(data=st.data())
def test_project_raises_damping_before_cutting_mass(dtype, config_name, data):
    """If raising damping within the box supports the mass jump, the mass is unchanged; otherwise damping is
    at the top of its box before any mass is cut."""
    config, candidate, prev, dt, out = _projected_box_case(data, dtype, config_name)
    damping_max = box_arrays(config, dtype)[1][1]
    for axis in range(6):
        jump = Fraction(float(candidate.mass[axis])) - Fraction(float(prev.mass[axis]))
        needed = Fraction(config.d_margin) + jump / (2 * Fraction(float(dt)))  # damping that makes rho = 2 d_margin
        # Damping suffices (kept a few ulps below the top of the box, where either outcome is rounding).
        if needed <= Fraction(float(damping_max[axis])) * (1 - 64 * Fraction(float(np.finfo(dtype).eps))):
            assert out.mass[axis] == candidate.mass[axis], (axis, needed)
            assert out.damping[axis] >= candidate.damping[axis]
        if out.mass[axis] < candidate.mass[axis]:
            assert out.damping[axis] == damping_max[axis], axis


@config_ids
@PROPERTY_SETTINGS
@given(data=st.data())
def test_project_cuts_a_mass_jump_only_down_to_what_the_top_of_the_damping_box_supports(dtype, config_name, data):
    """When the mass is cut, it lands on M_prev + 2 dt (D_max - d_margin) (rho = 2 d_margin), up to rounding:
    the jump is reduced, not dropped."""
    config, candidate, prev, dt, out = _projected_box_case(data, dtype, config_name)
    damping_max = box_arrays(config, dtype)[1][1]
    eps = float(np.finfo(dtype).eps)
    for axis in range(6):
        if out.mass[axis] < candidate.mass[axis]:
            supported = float(prev.mass[axis]) + 2 * float(dt) * (float(damping_max[axis]) - config.d_margin)
            assert out.mass[axis] >= prev.mass[axis]
            assert abs(float(out.mass[axis]) - supported) <= 8 * eps * max(supported, float(prev.mass[axis])), axis


@config_ids
@PROPERTY_SETTINGS
@given(data=st.data())
def test_project_never_changes_a_candidate_that_already_satisfies_box_and_margin(dtype, config_name, data):
    config = CONFIGS[config_name]
    prev = box_schedule(data, dtype, config)
    candidate = box_schedule(data, dtype, config)
    dt = dtype.type(data.draw(positive_dt(dtype)))
    # Pull each mass jump inside what the candidate's damping supports (a fraction of the allowed jump).
    fraction = dtype.type(data.draw(st.floats(0, 1, allow_subnormal=False)))
    (mass_min, mass_max), _, _ = box_arrays(config, dtype)
    with np.errstate(over="ignore", invalid="ignore"):
        allowed = prev.mass + fraction * 2 * dt * (candidate.damping - dtype.type(config.d_margin))
    mass = np.clip(np.fmin(candidate.mass, allowed.astype(dtype)), mass_min, mass_max).astype(dtype)
    candidate = candidate._replace(mass=mass)
    assume(np.all(np.asarray(MARGIN(candidate.mass, candidate.damping, prev.mass, dt)) >= 2 * config.d_margin))
    out = numpy_schedule(PROJECT(config, candidate, prev, dt))
    for got, want in zip(out, candidate):
        np.testing.assert_array_equal(got, want)


@config_ids
@PROPERTY_SETTINGS
@given(data=st.data())
def test_project_never_increases_mass_above_the_box_clipped_candidate(dtype, config_name, data):
    config = CONFIGS[config_name]
    (mass_min, mass_max), _, _ = box_arrays(config, dtype)
    candidate = Schedule(*(axes(data, dtype, any_finite(dtype)) for _ in range(3)))
    prev = box_schedule(data, dtype, config)
    dt = dtype.type(data.draw(positive_dt(dtype)))
    out = numpy_schedule(PROJECT(config, candidate, prev, dt))
    assert np.all(out.mass <= np.clip(candidate.mass, mass_min, mass_max))
    # Stiffness only ever goes through the box clip (Alg. 2: "keep K inside the stiffness box").
    _, _, (stiffness_min, stiffness_max) = box_arrays(config, dtype)
    np.testing.assert_array_equal(out.stiffness, np.clip(candidate.stiffness, stiffness_min, stiffness_max))


# ---------------------------------------------------------------------------------------------- tank

def tank_inputs(data, dtype, config, no_charge=False):
    prev = box_schedule(data, dtype, config)
    new = box_schedule(data, dtype, config)
    if no_charge:  # no positive mass or stiffness change: A_k = 0
        new = new._replace(mass=np.minimum(new.mass, prev.mass), stiffness=np.minimum(new.stiffness, prev.stiffness))
    energy = dtype.type(data.draw(within(dtype, config.tank_min, config.tank_max)))
    credit = dtype.type(data.draw(st.one_of(within(dtype, 0, 1e4), st.just(0.0))))
    position_envelope = axes(data, dtype, within(dtype, 0, 1.0))
    velocity_envelope = axes(data, dtype, within(dtype, 0, 10.0))
    return new, prev, energy, credit, position_envelope, velocity_envelope


@PROPERTY_SETTINGS
@given(data=st.data(), no_charge=st.booleans())
def test_tank_update_keeps_beta_in_unit_interval_and_energy_in_the_tank(dtype, data, no_charge):
    config = DEFAULT
    new, prev, energy, credit, x_bar, v_bar = tank_inputs(data, dtype, config, no_charge)
    result = TANK_UPDATE(config, new, prev, energy, credit, x_bar, v_bar)
    beta, energy_k, charge = (np.asarray(x) for x in (result.beta, result.tank_energy, result.tank_charge))
    assert beta.dtype == dtype and energy_k.dtype == dtype
    assert 0 <= beta <= 1
    assert dtype.type(config.tank_min) <= energy_k <= dtype.type(config.tank_max)
    assert charge >= 0
    if no_charge:
        assert charge == 0
        assert beta == 1


@PROPERTY_SETTINGS
@given(data=st.data())
def test_tank_update_books_energy_as_e_minus_alpha_beta_a_and_applies_the_largest_feasible_beta(dtype, data):
    config = DEFAULT
    new, prev, energy, credit, x_bar, v_bar = tank_inputs(data, dtype, config)
    result = TANK_UPDATE(config, new, prev, energy, credit, x_bar, v_bar)
    beta, energy_k, charge = (float(x) for x in (result.beta, result.tank_energy, result.tank_charge))
    eps = float(np.finfo(dtype).eps)
    # A_k of Eq. 4 on the same numbers, in float64.
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    expected_charge = 0.5 * np.sum(np.maximum(f64(new.mass) - f64(prev.mass), 0) * f64(v_bar) ** 2) + 0.5 * np.sum(
        np.maximum(f64(new.stiffness) - f64(prev.stiffness), 0) * f64(x_bar) ** 2)
    assert charge == pytest.approx(expected_charge, rel=64 * eps, abs=64 * eps)
    energy_pre = min(config.tank_max, float(energy) + float(credit))
    booked = energy_pre - config.alpha * beta * charge
    tolerance = 64 * eps * (energy_pre + config.alpha * beta * charge + config.tank_max)
    assert abs(energy_k - booked) <= tolerance
    # Largest tank-feasible interpolation: a partial step spends the tank down to E_min.
    if beta < 1:
        assert abs(energy_k - config.tank_min) <= tolerance


@PROPERTY_SETTINGS
@given(data=st.data())
def test_tank_update_applies_the_convex_interpolation_between_previous_and_passed_schedules(dtype, data):
    config = DEFAULT
    new, prev, energy, credit, x_bar, v_bar = tank_inputs(data, dtype, config)
    result = TANK_UPDATE(config, new, prev, energy, credit, x_bar, v_bar)
    beta = float(result.beta)
    eps = float(np.finfo(dtype).eps)
    for applied, target, old in zip(numpy_schedule(result.theta), new, prev):
        assert applied.dtype == dtype
        expected = old.astype(np.float64) + beta * (target.astype(np.float64) - old)
        scale = np.maximum(np.abs(old), np.abs(target)).astype(np.float64)
        np.testing.assert_array_less(np.abs(applied - expected), 4 * eps * scale + np.finfo(dtype).tiny)
        low, high = np.minimum(old, target), np.maximum(old, target)
        assert np.all(applied >= low - 2 * eps * scale) and np.all(applied <= high + 2 * eps * scale)


# ------------------------------------------------------------------------------------------ recovery

@PROPERTY_SETTINGS
@given(data=st.data(), intervention=st.booleans())
def test_recovery_never_adds_mass_or_stiffness_never_removes_damping_and_stays_in_the_box(dtype, data,
                                                                                          intervention):
    config = DEFAULT
    prev = box_schedule(data, dtype, config)
    out = numpy_schedule(RECOVERY(config, prev, jnp.asarray(intervention)))
    assert out.mass.dtype == dtype
    assert np.all(out.mass <= prev.mass)
    assert np.all(out.stiffness <= prev.stiffness)
    assert np.all(out.damping >= prev.damping)
    assert_in_box(config, out, dtype)


@PROPERTY_SETTINGS
@given(data=st.data(), intervention=st.booleans())
def test_recovery_moves_each_entry_toward_its_target_by_the_configured_rate(dtype, data, intervention):
    config = DEFAULT
    prev = box_schedule(data, dtype, config)
    out = numpy_schedule(RECOVERY(config, prev, jnp.asarray(intervention)))
    if intervention:
        rate, targets = config.hold_rate, (config.hold_mass, config.hold_damping, config.hold_stiffness)
    else:
        rate, targets = config.recovery_rate, (config.recovery_mass, config.recovery_damping,
                                               config.recovery_stiffness)
    eps = float(np.finfo(dtype).eps)
    # Which side of the target R acts on: mass and stiffness only come down, damping only goes up.
    for name, new, old, target, acts in (("mass", out.mass, prev.mass, targets[0], lambda o, t: o > t),
                                         ("damping", out.damping, prev.damping, targets[1], lambda o, t: o < t),
                                         ("stiffness", out.stiffness, prev.stiffness, targets[2],
                                          lambda o, t: o > t)):
        target = np.asarray(target, dtype)
        assert np.all(np.abs(new - target) <= np.abs(old - target)), name
        moving = acts(old, target)
        expected = np.where(moving, old + rate * (target.astype(np.float64) - old), old)
        scale = np.maximum(np.abs(old), np.abs(target)).astype(np.float64)
        assert np.all(np.abs(new - expected) <= 4 * eps * scale), name
        assert np.all(new[~moving] == old[~moving]), name


# --------------------------------------------------------------------------------------- admittance

def admittance_inputs(data, dtype):
    theta = box_schedule(data, dtype, DEFAULT)
    position = axes(data, dtype, within(dtype, -0.2, 0.2))
    velocity = axes(data, dtype, within(dtype, -5.0, 5.0))
    wrench = axes(data, dtype, within(dtype, -200.0, 200.0))
    dt = dtype.type(data.draw(st.one_of(within(dtype, 1e-5, 0.3), st.just(0.004))))
    return theta, position, velocity, wrench, dt


def energy_scale(theta, position, velocity, wrench, dt, new_position, new_velocity):
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    stored = (np.sum(f64(theta.mass) * (f64(velocity) ** 2 + f64(new_velocity) ** 2))
              + np.sum(f64(theta.stiffness) * (f64(position) ** 2 + f64(new_position) ** 2)))
    work = float(dt) * (np.sum(np.abs(f64(wrench) * f64(new_velocity)))
                        + np.sum(f64(theta.damping) * f64(new_velocity) ** 2))
    return stored + work


@PROPERTY_SETTINGS
@given(data=st.data())
def test_admittance_step_with_full_velocity_scale_is_dissipative_fixed_parameter_residual_nonpositive(dtype,
                                                                                                       data):
    theta, position, velocity, wrench, dt = admittance_inputs(data, dtype)
    result = ADMITTANCE(theta, position, velocity, wrench, dt, dtype.type(1.0))
    new_position, new_velocity, residual = (np.asarray(x) for x in result)
    assert new_position.dtype == dtype and residual.dtype == dtype
    assert np.all(np.isfinite(new_position)) and np.all(np.isfinite(new_velocity))
    tolerance = 64 * float(np.finfo(dtype).eps) * energy_scale(theta, position, velocity, wrench, dt, new_position,
                                                               new_velocity)
    assert float(residual) <= tolerance
    # Backward Euler: v+ solves M (v+ - v) / dt + D v+ + K (x + dt v+) = F, and x+ = x + dt v+.
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    expected_velocity = (f64(theta.mass) * f64(velocity) + float(dt) * (f64(wrench) - f64(theta.stiffness)
                                                                       * f64(position))) / (
        f64(theta.mass) + float(dt) * f64(theta.damping) + float(dt) ** 2 * f64(theta.stiffness))
    np.testing.assert_allclose(new_velocity, expected_velocity, rtol=1e3 * float(np.finfo(dtype).eps),
                               atol=1e3 * float(np.finfo(dtype).eps) * (1 + np.max(np.abs(expected_velocity))))


@PROPERTY_SETTINGS
@given(data=st.data())
def test_admittance_step_with_zero_velocity_scale_holds_position_and_zeroes_velocity(dtype, data):
    theta, position, velocity, wrench, dt = admittance_inputs(data, dtype)
    new_position, new_velocity, residual = (np.asarray(x) for x in
                                            ADMITTANCE(theta, position, velocity, wrench, dt, dtype.type(0.0)))
    np.testing.assert_array_equal(new_position, position)
    np.testing.assert_array_equal(new_velocity, np.zeros(6, dtype))
    assert float(residual) <= 0  # stopping the port only removes kinetic energy


bad_values = st.sampled_from([np.nan, np.inf, -np.inf])


@PROPERTY_SETTINGS
@given(data=st.data(), bad=bad_values, axis=st.integers(0, 5))
def test_admittance_step_with_nonfinite_wrench_holds_the_port(dtype, data, bad, axis):
    theta, position, velocity, wrench, dt = admittance_inputs(data, dtype)
    wrench = wrench.copy()
    wrench[axis] = bad
    new_position, new_velocity, residual = (np.asarray(x) for x in
                                            ADMITTANCE(theta, position, velocity, wrench, dt, dtype.type(1.0)))
    np.testing.assert_array_equal(new_position, position)
    np.testing.assert_array_equal(new_velocity, np.zeros(6, dtype))
    assert float(residual) == 0


@PROPERTY_SETTINGS
@given(data=st.data(), bad_dt=st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, -0.004]))
def test_admittance_step_with_nonfinite_or_nonpositive_dt_holds_the_port(dtype, data, bad_dt):
    theta, position, velocity, wrench, _ = admittance_inputs(data, dtype)
    new_position, new_velocity, residual = (np.asarray(x) for x in ADMITTANCE(
        theta, position, velocity, wrench, dtype.type(bad_dt), dtype.type(1.0)))
    np.testing.assert_array_equal(new_position, position)
    np.testing.assert_array_equal(new_velocity, np.zeros(6, dtype))
    assert float(residual) == 0
