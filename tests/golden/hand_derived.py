"""Hand-derived golden vectors: expected outputs from the paper's formulas in exact rational arithmetic.

Unlike `shield_golden.npz` (outputs the JAX code gave, a regression record), every expected value here is
derived from the formulas themselves, evaluated with `fractions.Fraction` on the exact binary values of the
float64 inputs and of the configuration (so 0.004 s is the double nearest 1/250, alpha the double nearest
1.2, as both implementations see them), and only then rounded to float64:

* margin (Eq. 3): rho_i = 2 D_i - (M_i - M_{k-1,i}) / dt;
* project (Alg. 2): clip into the boxes; where rho_i < 2 d_margin raise D_i to the smallest value that meets
  the margin, d_margin + (M_i - M_{k-1,i}) / (2 dt), within the box; where D_max cannot, cut the mass to
  the largest jump D_max backs, M_{k-1,i} + 2 dt (D_max - d_margin);
* tank_update (Alg. 3, Eq. 4): E^- = min(E_max, E_{k-1} + P_D), A = 1/2 sum [dM]_+ v_bar^2 + 1/2 sum
  [dK]_+ x_bar^2, beta = 1 if A = 0 else min(1, [E^- - E_min]_+ / (alpha A)), theta = theta_{k-1} +
  beta (theta_pass - theta_{k-1}), E_k = E^- - alpha beta A; with enable_tank=False beta = 1 and
  E_k = E^- - alpha A; with the tank removed (enable_tank_accounting=False) beta = 1 and E_k = E_{k-1};
* admittance_step (Eq. 1 by backward Euler, the port of `paco_jax/admittance.py`): v_BE = (M v + dt (F -
  K x)) / (M + dt D + dt^2 K), v+ = s v_BE (governor scale s), x+ = x + dt v+, and the Eq. 6 residual
  V(x+, v+) - V(x, v) - dt F^T v+ + dt v+^T D v+ (= -1/2 M (v+ - v)^2 - 1/2 K (x+ - x)^2 at s = 1);
* fixed_parameter_residual (Eq. 6): eps = V_k(theta) - V_{k-1}(theta) - dt F^T v_k + dt v_k^T D v_k;
* governor_step (App. Runtime Gate, with this project's leaky impulse and impact rate): J = exp(-dt/T) J_prev
  + |f| dt, exp evaluated as its Taylor series to 40 terms in exact arithmetic (the truncation error is
  below 1e-90), impact rate |F_k - F_{k-1}| / dt, thresholds strict (">"); forces and torques are dyadic
  Pythagorean vectors (|(12, 16)| = 20 N, |(3, 4, 12)| = 13 N, |(0.75, 1)| = 1.25 N m), so every norm is
  exact.

The implementations round every operation, and `project` adds documented allowances of a few ulps so that
the margin also holds as evaluated in floating point; `RTOL` bounds both. Each case is one call with six
axes, and most put a different sub-case on each axis (noted per case).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import NamedTuple

import numpy as np

from paco_jax.config import GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.types import GovernorState, Schedule

CONFIG = ShieldConfig()
CONFIGS = {"default": CONFIG, "no_tank": CONFIG.replace(enable_tank=False),
           "no_tank_accounting": CONFIG.replace(enable_tank=False, enable_tank_accounting=False)}
DT = 1 / 250
RTOL = 64 * float(np.finfo(np.float64).eps)  # 1.4e-14: rounding of the implementations and project's ulp allowances
ATOL = 1e-15  # for exact zeros reached by a difference of rounded terms


class HandCase(NamedTuple):
    name: str
    function: str  # the name in paco_jax.shield / paco_jax.admittance and their numpy twins
    config: str  # key of CONFIGS, or "" for a function without a config
    args: tuple  # float64 / int32 / bool numpy values, one sample
    expected: dict  # output field path (as jax.tree_util.keystr gives it) -> Fraction, int or bool


def q(value) -> Fraction:
    """The exact rational value of a float (its binary value, not its decimal spelling)."""
    return Fraction(float(value))


def qs(values) -> list:
    return [q(v) for v in np.asarray(values, float).ravel()]


def f64(values) -> np.ndarray:
    return np.asarray(values, np.float64)


def axes(*values) -> np.ndarray:
    return f64(values if len(values) == 6 else values * 6)


def schedule(mass, damping, stiffness) -> Schedule:
    return Schedule(f64(mass), f64(damping), f64(stiffness))


def _exp(x: Fraction, terms: int = 40) -> Fraction:
    """exp(x) for |x| < 1 as its Taylor series to `terms` terms (error < |x|^terms / terms!)."""
    total, term = Fraction(0), Fraction(1)
    for n in range(terms):
        total += term
        term = term * x / (n + 1)
    return total


def _sqrt_exact(value: Fraction) -> Fraction:
    """The square root of a Fraction that is the square of a rational (the cases are built so)."""
    root_n, root_d = math.isqrt(value.numerator), math.isqrt(value.denominator)
    if root_n**2 != value.numerator or root_d**2 != value.denominator:
        raise ValueError(f"{value} is not the square of a rational: pick Pythagorean components")
    return Fraction(root_n, root_d)


def _norm(components) -> Fraction:
    return _sqrt_exact(sum(q(c) ** 2 for c in components))


def _vector(field, values):
    return {f"{field}[{i}]": v for i, v in enumerate(values)}


# ----------------------------------------------------------------------------------------------- margin

def margin_expected(mass, damping, prev_mass, dt):
    dt = q(dt)
    return [2 * d - (m - p) / dt for m, d, p in zip(qs(mass), qs(damping), qs(prev_mass))]


def margin_cases():
    cases = []
    for name, mass, damping, prev, dt in [
        ("no jump: rho = 2 D", axes(1.3), axes(7.0, 40.0, 5.0, 500.0, 123.456, 9.75), axes(1.3), DT),
        ("jumps up and down at 250 Hz", axes(1.3, 2.0, 0.1, 10.0, 4.2, 0.7), axes(50.0),
         axes(1.0, 2.5, 0.35, 9.0, 4.2, 0.2), DT),
        ("exactly at 2 d_margin", axes(1.0 + 2 * 0.25 * 38, 2.0, 3.0, 0.5, 6.0, 1.0),
         axes(40.0, 5.0, 5.0, 2.0, 2.0, 2.0),
         axes(1.0, 2.0, 3.0, 0.5, 6.0, 1.0), 0.25),
        ("a tiny dt", axes(1.0000001, 2.0, 3.0, 0.5, 6.0, 1.0), axes(20.0), axes(1.0, 2.0, 3.0, 0.5, 6.0, 1.0), 1e-7),
    ]:
        expected = _vector("", margin_expected(mass, damping, prev, dt))
        cases.append(HandCase(f"margin: {name}", "margin", "", (mass, damping, prev, f64(dt)), expected))
    return cases


# ---------------------------------------------------------------------------------------------- project

def project_expected(config: ShieldConfig, theta0: Schedule, prev: Schedule, dt):
    dt, d_margin = q(dt), q(config.d_margin)
    out = {"mass": [], "damping": [], "stiffness": []}
    for i in range(6):
        clip = lambda v, lo, hi: min(max(q(v), q(lo)), q(hi))  # noqa: E731
        m = clip(theta0.mass[i], config.mass_min[i], config.mass_max[i])
        d = clip(theta0.damping[i], config.damping_min[i], config.damping_max[i])
        k = clip(theta0.stiffness[i], config.stiffness_min[i], config.stiffness_max[i])
        m_prev = q(prev.mass[i])
        if 2 * d - (m - m_prev) / dt < 2 * d_margin:
            d = min(q(config.damping_max[i]), d_margin + (m - m_prev) / (2 * dt))  # the smallest raise
            if 2 * d - (m - m_prev) / dt < 2 * d_margin:
                m = m_prev + 2 * dt * (d - d_margin)  # the largest jump the damping backs
        out["mass"].append(m)
        out["damping"].append(d)
        out["stiffness"].append(k)
    return {f".{field}[{i}]": v for field, values in out.items() for i, v in enumerate(values)}


def project_cases():
    prev = schedule(axes(1.0, 1.0, 2.0, 0.5, 3.0, 1.0), axes(50.0), axes(300.0))
    theta0 = schedule(
        # axis 0: inside, margin ample: unchanged; 1: a jump 0.1 kg at 10 N s/m (rho = 20 - 25): raise damping
        # to 2 + 0.1/0.008 = 14.5;
        # 2: a jump 5 kg, more than D_max backs: D = 500, M cut to 2 + 0.008 * 498; 3: outside every box: clipped
        # (mass 0.05 -> 0.1 is a decrease); 4: a mass decrease with low damping: unchanged; 5: exactly at the edge.
        axes(1.2, 1.1, 7.0, 0.05, 2.0, 1.0 + 2 * DT * (40.0 - 2.0)),
        axes(400.0, 10.0, 30.0, 800.0, 5.0, 40.0),
        axes(100.0, 0.0, 2000.0, 2500.0, -10.0, 1999.5))
    cases = [HandCase("project: six sub-cases at 250 Hz", "project", "default", (theta0, prev, f64(DT)),
                      project_expected(CONFIG, theta0, prev, DT))]
    theta0 = schedule(axes(1.0 + 1e-6, 1.5, 1.0, 1.0, 0.9, 1.0), axes(10.0), axes(0.0))
    prev = schedule(axes(1.0), axes(10.0), axes(0.0))
    cases.append(HandCase("project: a tiny dt (1e-7 s) makes tiny jumps margin-short", "project", "default",
                          (theta0, prev, f64(1e-7)), project_expected(CONFIG, theta0, prev, 1e-7)))
    return cases


# ------------------------------------------------------------------------------------------------- tank

def tank_expected(config: ShieldConfig, theta_pass: Schedule, prev: Schedule, energy, credit, x_bar, v_bar):
    tank_min, tank_max, alpha = q(config.tank_min), q(config.tank_max), q(config.alpha)
    energy, credit = q(energy), q(credit)
    energy_pre = min(tank_max, energy + credit)
    charge = sum(Fraction(1, 2) * max(m - p, 0) * v**2
                 for m, p, v in zip(qs(theta_pass.mass), qs(prev.mass), qs(v_bar)))
    charge += sum(Fraction(1, 2) * max(k - p, 0) * x**2
                  for k, p, x in zip(qs(theta_pass.stiffness), qs(prev.stiffness), qs(x_bar)))
    if config.enable_tank:
        beta = Fraction(1) if charge == 0 else min(Fraction(1), max(energy_pre - tank_min, 0) / (alpha * charge))
        new_energy = energy_pre - alpha * beta * charge
    elif config.enable_tank_accounting:
        beta, new_energy = Fraction(1), energy_pre - alpha * charge
    else:
        beta, new_energy = Fraction(1), energy
    expected = {".tank_energy": new_energy, ".beta": beta, ".tank_charge": charge, ".damping_credit": credit}
    for field in ("mass", "damping", "stiffness"):
        for i, (new, old) in enumerate(zip(qs(getattr(theta_pass, field)), qs(getattr(prev, field)))):
            expected[f".theta.{field}[{i}]"] = old + beta * (new - old)
    return expected


def tank_cases():
    prev = schedule(axes(1.0), axes(100.0), axes(200.0))
    x_bar = axes(0.021, 0.011, 0.031, 0.06, 0.11, 0.01)
    v_bar = axes(0.11, 0.21, 0.01, 0.35, 0.05, 0.55)
    raise_k = schedule(axes(1.0), axes(120.0), axes(200.0, 1200.0, 2000.0, 200.0, 200.0, 300.0))
    raise_m = schedule(axes(1.0, 3.0, 1.0, 0.5, 10.0, 1.0), axes(100.0), axes(150.0))  # mass up, stiffness down
    lower = schedule(axes(0.5), axes(300.0), axes(100.0))
    cases = []
    for name, config, theta_pass, energy, credit in [
        ("only decreases: A = 0, beta = 1", "default", lower, 3.0, 0.01),
        ("ample tank: beta = 1", "default", raise_m, 15.0, 0.02),
        ("tank-limited: 0 < beta < 1, E_k = E_min", "default", raise_k, 0.9, 0.003),
        ("empty tank, no credit: beta = 0", "default", raise_k, 0.5, 0.0),
        ("credit clamped at E_max", "default", raise_m, 19.99, 0.5),
        ("enable_tank=False: beta = 1, E booked unclamped", "no_tank", raise_k, 0.9, 0.003),
        ("no tank at all: beta = 1, E constant", "no_tank_accounting", raise_k, 0.9, 0.003),
    ]:
        args = (theta_pass, prev, f64(energy), f64(credit), x_bar, v_bar)
        cases.append(HandCase(f"tank_update: {name}", "tank_update", config, args,
                              tank_expected(CONFIGS[config], *args)))
    return cases


# ---------------------------------------------------------------------------------- port and residual

def _storage(mass, stiffness, position, velocity):
    return sum(Fraction(1, 2) * m * v**2 for m, v in zip(mass, velocity)) + sum(
        Fraction(1, 2) * k * x**2 for k, x in zip(stiffness, position))


def residual_expected(theta: Schedule, prev_position, prev_velocity, position, velocity, wrench, dt):
    mass, damping, stiffness = qs(theta.mass), qs(theta.damping), qs(theta.stiffness)
    dt = q(dt)
    x0, v0, x1, v1, force = qs(prev_position), qs(prev_velocity), qs(position), qs(velocity), qs(wrench)
    return (_storage(mass, stiffness, x1, v1) - _storage(mass, stiffness, x0, v0)
            - dt * sum(f * v for f, v in zip(force, v1)) + dt * sum(d * v**2 for d, v in zip(damping, v1)))


def admittance_expected(theta: Schedule, position, velocity, wrench, dt, scale):
    mass, damping, stiffness = qs(theta.mass), qs(theta.damping), qs(theta.stiffness)
    dt, scale = q(dt), min(max(q(scale), Fraction(0)), Fraction(1))
    x, v, force = qs(position), qs(velocity), qs(wrench)
    v_new = [scale * (m * vi + dt * (f - k * xi)) / (m + dt * d + dt**2 * k)
             for m, d, k, xi, vi, f in zip(mass, damping, stiffness, x, v, force)]
    x_new = [xi + dt * vi for xi, vi in zip(x, v_new)]
    residual = (_storage(mass, stiffness, x_new, v_new) - _storage(mass, stiffness, x, v)
                - dt * sum(f * vi for f, vi in zip(force, v_new))
                + dt * sum(d * vi**2 for d, vi in zip(damping, v_new)))
    if scale == 1:  # the closed form of backward Euler's residual, as a check of the derivation itself
        closed = -sum(Fraction(1, 2) * m * (a - b) ** 2 for m, a, b in zip(mass, v_new, v)) - sum(
            Fraction(1, 2) * k * (a - b) ** 2 for k, a, b in zip(stiffness, x_new, x))
        assert residual == closed
    expected = {".residual": residual}
    expected.update(_vector(".position", x_new))
    expected.update(_vector(".velocity", v_new))
    return expected


def port_cases():
    theta = schedule(axes(0.1, 1.0, 10.0, 0.5, 2.0, 4.0), axes(5.0, 50.0, 500.0, 20.0, 8.0, 120.0),
                     axes(0.0, 300.0, 2000.0, 10.0, 0.0, 750.0))
    position = axes(0.01, -0.02, 0.05, 0.2, -0.3, 0.0)
    velocity = axes(0.1, 0.3, -0.2, 1.5, -2.0, 0.05)
    wrench = axes(3.0, -4.0, 12.0, 0.5, -0.25, 1.0)
    cases = []
    for name, scale, dt in [("scale 1 at 250 Hz", 1.0, DT), ("soft scale 0.4", 0.4, DT), ("held: scale 0", 0.0, DT),
                            ("a missed deadline: dt = 8 ms", 1.0, 2 * DT)]:
        args = (theta, position, velocity, wrench, f64(dt), f64(scale))
        cases.append(HandCase(f"admittance_step: {name}", "admittance_step", "", args, admittance_expected(*args)))
    prev_position = axes(0.012, -0.02, 0.049, 0.19, -0.29, 0.001)
    prev_velocity = axes(0.09, 0.31, -0.21, 1.4, -2.1, 0.0)
    for name, force in [("a passive interval", wrench), ("more work than the port absorbed", wrench * 10)]:
        args = (theta, prev_position, prev_velocity, position, velocity, force, f64(DT))
        cases.append(HandCase(f"fixed_parameter_residual: {name}", "fixed_parameter_residual", "", args,
                              {"": residual_expected(*args)}))
    return cases


# --------------------------------------------------------------------------------------------- governor

def _governor_state(lateral_impulse=0.0, torque_impulse=0.0, last_force=(0.0, 0.0, 0.0), has_last_force=False):
    return GovernorState(mode=np.int32(GovernorMode.SAFE), latch_remaining_s=f64(0.0), hold_elapsed_s=f64(0.0),
                         lateral_impulse=f64(lateral_impulse), torque_impulse=f64(torque_impulse),
                         last_force=f64(last_force), has_last_force=np.bool_(has_last_force))


def governor_expected(config: ShieldConfig, state: GovernorState, wrench, dt, fresh=True):
    """Impulses, mode, events and scale from the rules (the wrench's norms are exact by construction)."""
    dt = q(dt)
    decay = _exp(-dt / q(config.impulse_window_s))
    w = qs(wrench)
    lateral, torque = (_norm(w[:2]), _norm(w[3:])) if fresh else (Fraction(0), Fraction(0))
    if fresh:
        lateral_impulse = decay * q(state.lateral_impulse) + lateral * dt
        torque_impulse = decay * q(state.torque_impulse) + torque * dt
    else:
        lateral_impulse, torque_impulse = q(state.lateral_impulse), q(state.torque_impulse)
    rate = Fraction(0)
    if fresh and bool(state.has_last_force):
        rate = _norm([a - b for a, b in zip(w[:3], qs(state.last_force))]) / dt
    events = GovernorEvent.NONE
    events |= GovernorEvent.SOFT_FORCE if lateral > q(config.soft_lateral_force_n) else 0
    events |= GovernorEvent.SOFT_TORQUE if torque > q(config.soft_torque_nm) else 0
    events |= GovernorEvent.HARD_FORCE if lateral > q(config.hard_lateral_force_n) else 0
    events |= GovernorEvent.HARD_TORQUE if torque > q(config.hard_torque_nm) else 0
    events |= GovernorEvent.FORCE_IMPULSE if lateral_impulse > q(config.lateral_impulse_ns) else 0
    events |= GovernorEvent.TORQUE_IMPULSE if torque_impulse > q(config.torque_impulse_nms) else 0
    events |= GovernorEvent.IMPACT if rate > q(config.impact_rate_n_per_s) else 0
    events |= GovernorEvent.WRENCH_STALE if not fresh else 0
    if events & (GovernorEvent.HARD_FORCE | GovernorEvent.HARD_TORQUE):
        mode, scale = GovernorMode.STOP, 0.0
    elif not fresh:
        mode, scale = GovernorMode.HOLD, 0.0
    elif events & (GovernorEvent.FORCE_IMPULSE | GovernorEvent.TORQUE_IMPULSE):
        mode, scale = GovernorMode.RETREAT, config.retreat_velocity_scale
    elif events & GovernorEvent.IMPACT:
        mode, scale = GovernorMode.IMPACT, config.impact_velocity_scale
    elif events & (GovernorEvent.SOFT_FORCE | GovernorEvent.SOFT_TORQUE):
        mode, scale = GovernorMode.SOFT, config.soft_velocity_scale
    else:
        mode, scale = GovernorMode.SAFE, 1.0
    return {".state.lateral_impulse": lateral_impulse, ".state.torque_impulse": torque_impulse, ".mode": int(mode),
            ".events": int(events), ".velocity_scale": q(scale)}


def governor_cases():
    """Every force and torque is a dyadic Pythagorean vector, so its norm is exact in binary too."""
    time_s = 10.0
    cases = []
    for name, state, wrench, stamp in [
        ("safe: 5 N lateral, 0.125 N m", _governor_state(), (3.0, 4.0, -5.0, 0.125, 0.0, 0.0), time_s),
        ("soft: 20 N lateral onto a leaky impulse of 2 N s", _governor_state(lateral_impulse=2.0),
         (12.0, 16.0, 0.0, 0.0, 0.0, 0.0), time_s),
        ("exactly 15 N is not soft (strict)", _governor_state(), (9.0, 12.0, 0.0, 0.0, 0.0, 0.0), time_s),
        ("hard: 30 N lateral stops", _governor_state(), (18.0, 24.0, 0.0, 0.0, 0.0, 0.0), time_s),
        ("impact: Fz 0 -> 30 N in 4 ms (7500 N/s)", _governor_state(has_last_force=True),
         (0.0, 0.0, 30.0, 0.0, 0.0, 0.0), time_s),
        ("no impact: |dF| = 13 N in 4 ms (3250 N/s)", _governor_state(has_last_force=True),
         (3.0, 4.0, 12.0, 0.0, 0.0, 0.0), time_s),
        ("torque impulse: 1.25 N m onto 1.2 N m s crosses 1.2 by 2e-4 (retreat)",
         _governor_state(torque_impulse=1.2), (0.0, 0.0, 0.0, 0.75, 1.0, 0.0), time_s),
        ("stale wrench (60 ms): hold, impulses kept", _governor_state(lateral_impulse=1.0, torque_impulse=0.5),
         (3.0, 4.0, 0.0, 0.0, 0.0, 0.0), time_s - 0.06),
    ]:
        args = (state, f64(wrench), f64(stamp), np.bool_(True), np.bool_(True), f64(time_s), f64(DT))
        expected = governor_expected(CONFIG, state, wrench, DT, fresh=stamp == time_s)
        cases.append(HandCase(f"governor_step: {name}", "governor_step", "default", args, expected))
    return cases


def all_cases():
    return margin_cases() + project_cases() + tank_cases() + port_cases() + governor_cases()
