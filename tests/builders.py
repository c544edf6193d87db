"""Small constructors of shield inputs shared by the gate and governor tests (in the default dtype)."""

import jax.numpy as jnp

from paco_jax.shield import default_dtype
from paco_jax.types import Schedule


def real(value):
    return jnp.asarray(value, default_dtype())


def schedule(mass, damping, stiffness) -> Schedule:
    return Schedule(*(jnp.broadcast_to(real(v), (6,)) for v in (mass, damping, stiffness)))


def proposed_theta() -> Schedule:
    """Inside the box, below the initial recovery schedule in mass and stiffness (no tank charge) and with
    ample margin, so an accepted proposal is applied unchanged."""
    return schedule(0.8, 120.0, (200.0, 200.0, 200.0, 5.0, 5.0, 5.0))


def previous_theta() -> Schedule:
    """A previous schedule away from the recovery targets, so R(theta_prev) differs from theta_prev."""
    return schedule(5.0, 50.0, 1000.0)
