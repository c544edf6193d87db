"""Fixed admittance (Hogan 1985) as a JAX source on the DIRECT route: one constant target impedance.

Owns `FIXED_SCHEDULE` (the baseline's gains), `validate_schedule` (the factory-time check the other classical
sources share) and `fixed_admittance`.

Method. Hogan's impedance control makes the manipulator present a target impedance to its environment instead
of tracking a position or a force. In admittance causality (a stiff position servo, a wrist F/T sensor, as on
this workcell) the measured contact wrench F drives the virtual mass-spring-damper of Eq. 1 around the task
reference r, per axis i,

    M_i dv_i/dt + D_i v_i + K_i x_i = F_i,        servo target = r + x,

integrated by the environment (backward Euler, `paco_jax.admittance`). "Fixed" means theta = (M, D, K) is
chosen once and held for the whole trial: every stage (approach, align, insert), in free space and in contact.
The three translations share one value of each of M, D and K, and so do the three rotations (the units differ
between them): one isotropic impedance, no lateral/axial distinction; the task stages only move r.

Gains (`FIXED_SCHEDULE`), ours, for an 8 mm square peg, 0.3-0.6 mm clearance, a 0.4-0.8 mm lead-in chamfer,
belief errors up to about 1 mm, Eq. 1 at 250 Hz, inside the box M in [0.1, 10], D in [5, 500], K in [0, 2000]:

* K = 500 N/m on x, y, z. One stiffness must serve both directions: laterally, a chamfer that meets a
  misalignment e must be able to push the port aside by e with a modest force (K e = 0.5 N at 1 mm, well
  under the 8-25 N the parts tolerate); axially, the same spring is what pushes the connector in: if the peg
  sits on the face the reference's overtravel (the target depth + 10 mm = 14.5 mm below the mouth) builds at
  most 7 N, under the 15 N soft threshold even if a chamfer turned all of it sideways (in the medium trials
  the axial contact force peaked at 3-5 N).
* K = 10 N m/rad on the rotations: a 0.1 N m chamfer torque tilts the peg by 10 mrad, about the start tilts
  (5-30 mrad), so the peg can seat; free space leaves it aligned with the reference.
* M = 1 kg (0.1 kg m^2): a virtual inertia a little above the carried mass (0.55 kg plus the reflected arm),
  the same as every other source here so that only the scheduling differs.
* D = 150 N s/m: the port acts in series with a stiff contact (servo 1e5 N/m) and a one-sample measurement
  delay, so it is damped well above critical (zeta = D / (2 sqrt(K M)) = 3.4), as the env's reference
  COMPLIANT schedule is; D / K = 0.3 s is the time the port takes to yield to a new contact force.
  D = 5 N m s/rad on the rotations (the box's floor; zeta = 2.5).

The mass is constant, so the sampled margin of Eq. 3 is 2 D >= 10 on every sample and a constant schedule
injects no storage: the baseline is passive by construction. Proposals name the instruction's target
(`workcell_target(obs)`), advance stages with `envs.nominal.next_stage` and are fresh every sample.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from envs.interface import ProposalSource, Route, make_command, next_stage, proposal_from, workcell_target
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS
from paco_jax.observation import Observation
from paco_jax.types import Schedule

FIXED_SCHEDULE = Schedule(mass=(1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
                          damping=(150.0, 150.0, 150.0, 5.0, 5.0, 5.0),
                          stiffness=(500.0, 500.0, 500.0, 10.0, 10.0, 10.0))


def validate_schedule(theta: Schedule, name: str, config: ShieldConfig) -> Schedule:
    """`theta` as a Schedule of 6-tuples of floats, or a ValueError naming `name.<field>[axis]` and the box."""
    limits = {"mass": (config.mass_min, config.mass_max), "damping": (config.damping_min, config.damping_max),
              "stiffness": (config.stiffness_min, config.stiffness_max)}
    fields = {}
    for field, (lows, highs) in limits.items():
        values = tuple(float(v) for v in jnp.ravel(jnp.asarray(getattr(theta, field))).tolist())
        if len(values) != 6:
            raise ValueError(f"{name}.{field} must have 6 values (x, y, z, rx, ry, rz), got {len(values)}")
        for axis, (value, low, high) in enumerate(zip(values, lows, highs)):
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(f"{name}.{field}[{axis}] must be in the parameter box [{low}, {high}], got {value}")
        fields[field] = values
    return Schedule(**fields)


def _as_arrays(theta: Schedule, dtype) -> Schedule:
    return Schedule(*(jnp.asarray(v, dtype) for v in theta))


def fixed_admittance(theta: Schedule = FIXED_SCHEDULE, *, config: ShieldConfig,
                     name: str = "fixed-admittance") -> ProposalSource:
    """Hogan's impedance with the constant schedule `theta` (module docstring) on every sample of the trial."""
    theta = validate_schedule(theta, "theta", config)

    def init(obs: Observation, settings):
        return _as_arrays(theta, obs.time_s.dtype)

    def propose(obs: Observation, key, schedule: Schedule):
        proposal = proposal_from(obs, schedule, next_stage(obs), workcell_target(obs), SOURCE_IDS["fixed-admittance"])
        return make_command(proposal, route=Route.DIRECT), schedule

    return ProposalSource(name=name, init=init, propose=propose)
