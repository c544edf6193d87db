"""The admittance port in numpy, for the robot: `paco_jax/admittance.py` name for name, imports no JAX.

Owns `admittance_step`: Eq. 1 integrated over one control sample with the applied schedule held, per axis
M dv/dt + D v + K x = F with backward Euler,

    v+ = (M v + dt (F - K x)) / (M + dt D + dt^2 K),    x+ = x + dt v+,

then the governor's velocity scale on v+, and the fixed-parameter residual of Eq. 6 (<= 0). A non-finite
wrench, state or scale, or a dt that is non-finite or <= 0, holds the port: the offset stays, the velocity
becomes zero, the residual is 0 (as in JAX; the robot boundary that raises on a bad dt is
`hardware.shield_np.shield_step(..., strict=True)`, which sees the same dt first).

Same rules as `hardware/shield_np.py`: one sample or leading batch axes as `jax.vmap` sees them (a
per-sample scalar has the batch shape, a per-axis vector batch + (6,)), the dtype of `position` throughout,
non-finite arithmetic silent under `np.errstate(all="ignore")`, no JAX, no I/O.
"""

from __future__ import annotations

import numpy as np

from hardware.energy_np import fixed_parameter_residual
from hardware.numerics_np import all_axes, column, is_finite, where, where_axes
from paco_jax.types import AdmittanceResult, Schedule

_ZEROS6 = {}  # dtype -> read-only zeros of shape (6,), what a held port's velocity and force become


def _zeros6(dtype):
    zeros = _ZEROS6.get(dtype)
    if zeros is None:
        zeros = _ZEROS6[dtype] = np.zeros(6, dtype)
        zeros.flags.writeable = False
    return zeros


def admittance_step(theta: Schedule, position, velocity, wrench, dt_s, velocity_scale=1.0) -> AdmittanceResult:
    """Integrate Eq. 1 over `dt_s` with `theta` held; return the commanded offset, velocity and residual."""
    with np.errstate(all="ignore"):
        return _admittance_step(theta, position, velocity, wrench, dt_s, velocity_scale)


def _admittance_step(theta: Schedule, position, velocity, wrench, dt_s, velocity_scale) -> AdmittanceResult:
    dtype = position.dtype
    one = dtype.type(1)
    dt_s = np.asarray(dt_s, dtype)[()]
    scale = np.minimum(one, np.maximum(dtype.type(0), np.asarray(velocity_scale, dtype)[()]))  # as jnp.clip
    valid = (is_finite(dt_s) & (dt_s > 0) & all_axes(np.isfinite(wrench)) & all_axes(np.isfinite(position))
             & all_axes(np.isfinite(velocity)) & is_finite(scale))
    dt_use = where(valid, dt_s, one)
    zeros6 = _zeros6(dtype)
    force = where_axes(valid, wrench, zeros6)
    mass, damping, stiffness = theta
    dt = column(dt_use)
    new_velocity = (mass * velocity + dt * (force - stiffness * position)) / (
        mass + dt * damping + dt**2 * stiffness)
    new_velocity = where_axes(valid, where_axes(scale > 0, column(scale) * new_velocity, zeros6), zeros6)
    new_position = where_axes(valid, position + dt * new_velocity, position)
    residual = where(valid, fixed_parameter_residual(theta, position, velocity, new_position, new_velocity,
                                                      force, dt_use), dtype.type(0))
    return AdmittanceResult(new_position, new_velocity, residual)
