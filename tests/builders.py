"""Small constructors of shield inputs shared by the gate and governor tests (in the default dtype), and the
offline audit of environment traces shared by the environment tests."""

import jax
import jax.numpy as jnp
import numpy as np

from paco_jax.audit import audit_sample, default_tolerances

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


def offline_audit(env, records, direct):
    """Theorem 1 on the environment's own traces: the `paco_jax.audit` result of every sample of a batch of
    rollout records ((trials, samples) leading axes), rebuilt from the records alone
    (`envs.insertion.trace_audit_samples`), as numpy."""
    from envs.insertion import trace_audit_samples

    records = jax.tree.map(jnp.asarray, records)
    samples = jax.vmap(lambda r: trace_audit_samples(env.config, r, direct))(records)
    return jax.device_get(audit_sample(env.config.shield, samples, default_tolerances(np.dtype(env.dtype))))
