"""The energy-tank controller (Califano et al. 2022) as a JAX source on the DIRECT route.

Owns `energy_tank_desired`, `energy_tank_update` and `energy_tank_source`: the JAX twin of the robot's
`hardware.sources.energy_tank_service` (the desired impedance) and `energy_tank_step` (the tank), with the
same gains (`paco_jax.constants.ENERGY_TANK_*`), checked against them on shared vectors (tests/test_proposals.py).

Desired impedance, per axis i, from the measured contact wrench F:

    K_i = K_free,i / (1 + |F_i| / F_scale,i),   M_i = M_0,i,   D_i = max(2 zeta sqrt(K_i M_i), D_min)

(stiff in free space, softer as contact builds up, damping for a fixed ratio zeta = 0.9). Tank, per sample
with the port's offset x and velocity v: the tank gains what the held damping dissipated,
T^- = min(T_max, T + dt v' D_{k-1} v), then pays the change of the port's stored energy
c = V(theta_desired) - V(theta_{k-1}) at (x, v), V = 1/2 v'Mv + 1/2 x'Kx. If T^- - c < T_min only the fraction
(T^- - T_min) / c of the change is applied (V is affine in the schedule, so that is exact): the tank refuses
what it cannot fund. T in [T_min, T_max] = the shield's [0.5, 20] J, T_0 = 10 J. The desired schedule is
clipped into the parameter box first (the actuator limits); a non-finite one keeps the previous schedule.

There is no PaCo gate, projection or governor action: the command is DIRECT and reports the tank level, which
the environment's Eq. 7 audit books as this controller's own E_k.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from envs.interface import ProposalSource, Route, make_command, next_stage, proposal_from, workcell_target
from paco_jax.config import ShieldConfig
from paco_jax.constants import (ENERGY_TANK_DAMPING_RATIO, ENERGY_TANK_FORCE_SCALE_N, ENERGY_TANK_FREE_STIFFNESS,
                                ENERGY_TANK_MASS, SOURCE_IDS)
from paco_jax.energy import clip_to_box, schedule_finite, storage, where_schedule
from paco_jax.observation import Observation
from paco_jax.types import Schedule


class TankUpdate(NamedTuple):
    theta: Schedule  # applied from now
    tank_energy: object  # J after the sample
    fraction: object  # share of the desired change paid for (1: all)
    change_cost: object  # J drawn (negative: released)
    damping_credit: object  # J the held damping dissipated


def energy_tank_desired(config: ShieldConfig, wrench, dtype) -> Schedule:
    load = jnp.abs(jnp.nan_to_num(wrench.astype(dtype), nan=0.0))
    stiffness = jnp.asarray(ENERGY_TANK_FREE_STIFFNESS, dtype) / (1.0 + load / jnp.asarray(ENERGY_TANK_FORCE_SCALE_N, dtype))
    mass = jnp.asarray(ENERGY_TANK_MASS, dtype)
    damping = jnp.maximum(2.0 * ENERGY_TANK_DAMPING_RATIO * jnp.sqrt(stiffness * mass),
                          jnp.asarray(config.damping_min, dtype))
    return Schedule(mass, damping, stiffness)


def energy_tank_update(config: ShieldConfig, theta_prev: Schedule, tank_energy, desired: Schedule, position,
                       velocity, dt_s) -> TankUpdate:
    """One sample of the tank (module docstring); the same arithmetic as `hardware.sources.energy_tank_step`."""
    box = clip_to_box(config, desired)
    box = where_schedule(schedule_finite(box), box, theta_prev)
    credit = dt_s * jnp.sum(theta_prev.damping * velocity**2)
    energy = jnp.minimum(tank_energy + credit, config.tank_max)
    cost = storage(box, position, velocity) - storage(theta_prev, position, velocity)
    short = (cost > 0) & (energy - cost < config.tank_min)
    fraction = jnp.where(short, jnp.maximum(0.0, (energy - config.tank_min) / jnp.where(short, cost, 1.0)), 1.0)
    # In the box up to rounding; the clip absorbs it (as `hardware.sources.energy_tank_step` does).
    theta = clip_to_box(config, Schedule(*(p + fraction * (b - p) for p, b in zip(theta_prev, box))))
    energy = jnp.clip(energy - fraction * cost, config.tank_min, config.tank_max)
    return TankUpdate(theta, energy, fraction, fraction * cost, credit)


def energy_tank_source(config: ShieldConfig) -> ProposalSource:
    """The tank controller; its state is the tank level (J)."""

    def init(obs: Observation, settings):
        return jnp.asarray(config.tank_initial, obs.time_s.dtype)

    def propose(obs: Observation, key, tank_energy):
        dtype = obs.time_s.dtype
        update = energy_tank_update(config, obs.theta, tank_energy, energy_tank_desired(config, obs.wrench, dtype),
                                    obs.port_position, obs.port_velocity, obs.dt_s)
        proposal = proposal_from(obs, update.theta, next_stage(obs), workcell_target(obs), SOURCE_IDS["energy-tank"])
        return make_command(proposal, route=Route.DIRECT, tank_energy=update.tank_energy), update.tank_energy

    return ProposalSource(name="energy-tank", init=init, propose=propose)
