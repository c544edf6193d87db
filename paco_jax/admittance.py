"""The admittance port: Eq. 1 integrated over one control sample with the applied schedule held.

Owns `admittance_step`. Per axis, M dv/dt + D v + K x = F is integrated with backward Euler,

    v+ = (M v + dt (F - K x)) / (M + dt D + dt^2 K),    x+ = x + dt v+,

which is unconditionally stable and dissipative: with the schedule held, its fixed-parameter residual
(Eq. 6) is -1/2 M (v+ - v)^2 - 1/2 K (x+ - x)^2 <= 0. The governor's velocity scale multiplies v+ before
the position update (0 holds the port still). A non-finite wrench or state, or an invalid dt, holds the
port: the offset stays, the velocity becomes zero. This module must not import MuJoCo or do I/O.
"""

from __future__ import annotations

import jax.numpy as jnp

from paco_jax.energy import fixed_parameter_residual
from paco_jax.types import AdmittanceResult, Schedule


def admittance_step(theta: Schedule, position, velocity, wrench, dt_s, velocity_scale=1.0) -> AdmittanceResult:
    """Integrate Eq. 1 over `dt_s` with `theta` held; return the commanded offset, velocity and residual."""
    dtype = position.dtype
    dt_s = jnp.asarray(dt_s, dtype)
    scale = jnp.clip(jnp.asarray(velocity_scale, dtype), 0, 1)
    valid = (jnp.isfinite(dt_s) & (dt_s > 0) & jnp.all(jnp.isfinite(wrench)) & jnp.all(jnp.isfinite(position))
             & jnp.all(jnp.isfinite(velocity)) & jnp.isfinite(scale))
    dt_use = jnp.where(valid, dt_s, 1)
    force = jnp.where(valid, wrench, 0)
    mass, damping, stiffness = theta
    new_velocity = (mass * velocity + dt_use * (force - stiffness * position)) / (
        mass + dt_use * damping + dt_use**2 * stiffness)
    new_velocity = jnp.where(valid, jnp.where(scale > 0, scale * new_velocity, 0), 0)
    new_position = jnp.where(valid, position + dt_use * new_velocity, position)
    residual = jnp.where(valid, fixed_parameter_residual(theta, position, velocity, new_position, new_velocity,
                                                         force, dt_use), 0)
    return AdmittanceResult(new_position, new_velocity, residual)
