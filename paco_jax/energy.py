"""The admittance port's energy functions, in JAX: the quantities every runtime books and every audit checks.

Owns the margin of Eq. 3 (`margin`), the port's stored energy `V(M, K)` (`storage`), the damping credit
`P_D` of Alg. 3 (`damping_credit`), the active storage `A_k` of Eq. 4 (`active_storage`), the
fixed-parameter residual of Eq. 6 (`fixed_parameter_residual`), the box clip (`clip_to_box`) and two
schedule helpers (`schedule_finite`, `where_schedule`). The shield (`paco_jax.shield`), the unshielded
runtime of the baselines (`paco_jax.direct`), the admittance port and the classical controllers use these;
the independent auditor (`paco_jax.audit`) deliberately recomputes them from the paper's equations instead.
`hardware/energy_np.py` is the numpy twin, name for name. Pure functions of one sample; vmap for a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from paco_jax.config import ShieldConfig
from paco_jax.types import Schedule


def where_schedule(condition, on_true: Schedule, on_false: Schedule) -> Schedule:
    """`jnp.where` of two schedules under one condition."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), on_true, on_false)


def schedule_finite(theta: Schedule):
    """Every entry of the schedule is finite (a bool)."""
    return jnp.all(jnp.isfinite(theta.mass)) & jnp.all(jnp.isfinite(theta.damping)) & jnp.all(
        jnp.isfinite(theta.stiffness))


def margin(mass, damping, prev_mass, dt_s):
    """Sampled passivity margin rho_i = 2 D_i - (M_i - M_{k-1,i}) / dt of Eq. 3, per axis."""
    return 2 * damping - (mass - prev_mass) / dt_s


def clip_to_box(config: ShieldConfig, theta: Schedule) -> Schedule:
    """Clip every entry of a schedule into Theta_box."""
    dtype = theta.mass.dtype
    as_array = lambda value: jnp.asarray(value, dtype)  # noqa: E731
    return Schedule(jnp.clip(theta.mass, as_array(config.mass_min), as_array(config.mass_max)),
                    jnp.clip(theta.damping, as_array(config.damping_min), as_array(config.damping_max)),
                    jnp.clip(theta.stiffness, as_array(config.stiffness_min), as_array(config.stiffness_max)))


def storage(theta: Schedule, position, velocity):
    """V(M, K) = 1/2 v^T M v + 1/2 x^T K x, the admittance port's stored energy."""
    return 0.5 * jnp.sum(theta.mass * velocity**2) + 0.5 * jnp.sum(theta.stiffness * position**2)


def damping_credit(theta_prev: Schedule, velocity, dt_s):
    """P_{D,k} = dt v^T D_{k-1} v: energy the held damping dissipated over the interval (>= 0)."""
    return dt_s * jnp.sum(theta_prev.damping * velocity**2)


def active_storage(theta: Schedule, theta_prev: Schedule, position_envelope, velocity_envelope):
    """A_k of Eq. 4: 1/2 sum [dM]_+ v_bar^2 + 1/2 sum [dK]_+ x_bar^2 (only positive changes charge)."""
    mass_up = jnp.maximum(theta.mass - theta_prev.mass, 0)
    stiffness_up = jnp.maximum(theta.stiffness - theta_prev.stiffness, 0)
    return 0.5 * jnp.sum(mass_up * velocity_envelope**2) + 0.5 * jnp.sum(stiffness_up * position_envelope**2)


def fixed_parameter_residual(theta_prev: Schedule, prev_position, prev_velocity, position, velocity, wrench,
                             dt_s):
    """epsilon of Eq. 6 for one interval with theta_{k-1} held, from its end states and the wrench the port
    integrated over it:

    epsilon = V_k(M_{k-1},K_{k-1}) - V_{k-1}(M_{k-1},K_{k-1}) - F^T v_k dt + P_{D,k}.
    """
    return (storage(theta_prev, position, velocity) - storage(theta_prev, prev_position, prev_velocity)
            - dt_s * jnp.sum(wrench * velocity) + damping_credit(theta_prev, velocity, dt_s))
