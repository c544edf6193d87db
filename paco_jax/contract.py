"""Theorem 1 as checks: does one shield sample satisfy the sampled-admittance contract?

Owns `check_contract`, used by the contract tests and by the Table 1 (top) experiment, and usable as a
runtime monitor. For the sample that took `prev` to `new` under `inputs`:

* finite: the applied schedule theta_k is finite;
* box: theta_k lies in Theta_box (exactly, in the working dtype);
* margin: rho_{k,i}(theta_k; theta_{k-1}) >= 2 d_margin on every axis, evaluated with the real dt in the
  working dtype; required of samples whose dt is valid (an invalid dt stops the shield, which then holds
  theta_{k-1} unchanged, and the theorem speaks of non-terminated samples);
* tank: E_min <= E_k <= E_max and 0 <= beta_k <= 1;
* storage: V_k(M_k,K_k) - V_k(M_{k-1},K_{k-1}) + E_k - E_{k-1} <= P_{D,k} (Eq. 7), which with the
  residual of Eq. 6 is the storage inequality S_k - S_{k-1} <= F_k^T v_k dt + epsilon_k; checked to a
  rounding tolerance of 64 ulp of the energies involved.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from paco_jax.config import ShieldConfig
from paco_jax.energy import margin, storage
from paco_jax.types import ShieldInput, ShieldState, Trace


class ContractCheck(NamedTuple):
    """True where the sample violates that part of the contract."""

    nonfinite: jnp.ndarray
    box: jnp.ndarray
    margin: jnp.ndarray
    tank: jnp.ndarray
    storage: jnp.ndarray
    any: jnp.ndarray


def check_contract(config: ShieldConfig, prev: ShieldState, inputs: ShieldInput, new: ShieldState,
                   trace: Trace) -> ContractCheck:
    """Violations of Theorem 1 for one sample (works under vmap)."""
    theta, theta_prev = trace.theta, prev.theta
    dtype = theta.mass.dtype
    c = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    # Finiteness by isfinite, never through a min/max: batched XLA on CPU was seen here to drop NaN in them.
    finite = (jnp.all(jnp.isfinite(theta.mass)) & jnp.all(jnp.isfinite(theta.damping))
              & jnp.all(jnp.isfinite(theta.stiffness)) & jnp.isfinite(new.tank_energy))
    in_box = (jnp.all((theta.mass >= c(config.mass_min)) & (theta.mass <= c(config.mass_max)))
              & jnp.all((theta.damping >= c(config.damping_min)) & (theta.damping <= c(config.damping_max)))
              & jnp.all((theta.stiffness >= c(config.stiffness_min)) & (theta.stiffness <= c(config.stiffness_max))))
    dt = jnp.asarray(inputs.dt_s, dtype)
    rho = margin(theta.mass, theta.damping, theta_prev.mass, jnp.where(trace.dt_ok, dt, 1))
    margin_ok = ~trace.dt_ok | jnp.all(rho >= 2 * c(config.d_margin))
    tank_ok = ((new.tank_energy >= c(config.tank_min)) & (new.tank_energy <= c(config.tank_max))
               & (trace.beta >= 0) & (trace.beta <= 1))
    # Eq. 7 at the switching state the shield used (it zeroes an invalid state).
    position, velocity = new.prev_position, new.prev_velocity
    switch = storage(theta, position, velocity) - storage(theta_prev, position, velocity)
    lhs = switch + new.tank_energy - prev.tank_energy
    scale = (jnp.abs(storage(theta, position, velocity)) + jnp.abs(storage(theta_prev, position, velocity))
             + jnp.abs(new.tank_energy) + jnp.abs(prev.tank_energy) + jnp.abs(trace.damping_credit) + 1)
    storage_ok = lhs <= trace.damping_credit + 64 * jnp.finfo(dtype).eps * scale
    nonfinite, box, margin_bad = ~finite, ~in_box, ~margin_ok | ~finite
    tank_bad, storage_bad = ~tank_ok, ~(storage_ok & finite)
    return ContractCheck(nonfinite, box | nonfinite, margin_bad, tank_bad, storage_bad,
                         nonfinite | box | margin_bad | tank_bad | storage_bad)
