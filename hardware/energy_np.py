"""The admittance port's energy functions in numpy, for the robot: `paco_jax/energy.py` name for name.

Owns `where_schedule`, `schedule_finite`, `margin` (Eq. 3), `clip_to_box`, `storage` (V(M, K)),
`damping_credit` (P_D of Alg. 3), `active_storage` (A_k of Eq. 4) and `fixed_parameter_residual` (Eq. 6),
with the semantics and order of floating-point operations of the JAX twins (`tests/test_parity.py`), and the
shapes and broadcasting rules of `hardware/shield_np.py`. No JAX, no I/O.
"""

from __future__ import annotations

import numpy as np

from hardware.numerics_np import all_axes, column, constants, dot
from paco_jax.config import ShieldConfig
from paco_jax.types import Schedule

_BOOLS = (bool, np.bool_)


def where_schedule(condition, on_true: Schedule, on_false: Schedule) -> Schedule:
    """`np.where` of two schedules under one per-sample condition."""
    if type(condition) in _BOOLS:
        return on_true if condition else on_false
    condition = np.asarray(condition)[..., None]
    return Schedule(np.where(condition, on_true.mass, on_false.mass),
                    np.where(condition, on_true.damping, on_false.damping),
                    np.where(condition, on_true.stiffness, on_false.stiffness))


def schedule_finite(theta: Schedule):
    """Every entry of the schedule is finite."""
    return (all_axes(np.isfinite(theta.mass)) & all_axes(np.isfinite(theta.damping))
            & all_axes(np.isfinite(theta.stiffness)))


def margin(mass, damping, prev_mass, dt_s):
    """Sampled passivity margin rho_i = 2 D_i - (M_i - M_{k-1,i}) / dt of Eq. 3, per axis."""
    return 2 * damping - (mass - prev_mass) / column(dt_s)


def clip_to_box(config: ShieldConfig, theta: Schedule) -> Schedule:
    """Clip every entry of a schedule into Theta_box (maximum with the floor, then minimum, as `jnp.clip`)."""
    k = constants(config, theta.mass.dtype)
    return Schedule(np.minimum(k.mass_max, np.maximum(k.mass_min, theta.mass)),
                    np.minimum(k.damping_max, np.maximum(k.damping_min, theta.damping)),
                    np.minimum(k.stiffness_max, np.maximum(k.stiffness_min, theta.stiffness)))


def active_storage(theta: Schedule, theta_prev: Schedule, position_envelope, velocity_envelope):
    """A_k of Eq. 4: 1/2 sum [dM]_+ v_bar^2 + 1/2 sum [dK]_+ x_bar^2 (only positive changes charge)."""
    mass_up = np.maximum(theta.mass - theta_prev.mass, 0.0)
    stiffness_up = np.maximum(theta.stiffness - theta_prev.stiffness, 0.0)
    return 0.5 * dot(mass_up, velocity_envelope**2) + 0.5 * dot(stiffness_up, position_envelope**2)


def damping_credit(theta_prev: Schedule, velocity, dt_s):
    """P_{D,k} = dt v^T D_{k-1} v: energy the held damping dissipated over the interval (>= 0)."""
    return dt_s * dot(theta_prev.damping, velocity**2)


def storage(theta: Schedule, position, velocity):
    """V(M, K) = 1/2 v^T M v + 1/2 x^T K x, the admittance port's stored energy."""
    return 0.5 * dot(theta.mass, velocity**2) + 0.5 * dot(theta.stiffness, position**2)


def fixed_parameter_residual(theta_prev: Schedule, prev_position, prev_velocity, position, velocity, wrench,
                             dt_s):
    """epsilon_k of Eq. 6, the smallest residual with theta_{k-1} held over the interval:

    epsilon = V_k(M_{k-1},K_{k-1}) - V_{k-1}(M_{k-1},K_{k-1}) - F_k^T v_k dt + P_{D,k}.
    """
    return (storage(theta_prev, position, velocity) - storage(theta_prev, prev_position, prev_velocity)
            - dt_s * dot(wrench, velocity) + damping_credit(theta_prev, velocity, dt_s))
