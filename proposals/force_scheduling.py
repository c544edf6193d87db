"""Hybrid position/force control (Raibert and Craig 1981) with a scheduled axial force, on the DIRECT route.

Owns `ForceGains` / `FORCE_GAINS` (the baseline's gains), `ForceState`, `force_setpoint_at`,
`force_selection` and `force_scheduling`.

Method. Raibert and Craig split the task space with a diagonal selection matrix S: the directions with S = 1
are position-controlled (they track the position reference), those with S = 0 force-controlled (they track a
force setpoint), and the two loops act on complementary subspaces. For a peg-in-hole the natural constraint
of the hole fixes the lateral position and tilt, and the free direction along the hole axis is where a
force is commanded:

    S = diag(1, 1, 0, 1, 1, 1) once ALIGN is done (stage INSERT), S = I before (free-space moves).

On this workcell both loops are realised through the admittance port of Eq. 1 (in the DIRECT route's
`Command.force_axes = I - S`):

* position axes: M dv/dt + D v + K x = F with a stiff schedule, so x = F / K stays small and the connector
  follows the task reference (a position loop around the stiff servo);
* the force axis z: the reference is held and M dv/dt + D v = F - F_d with K_z = 0, so the port moves until
  the measured axial contact force equals the setpoint F_d (an integral force loop: the port velocity is
  the force error over D). In free space it descends at F_d / D_z; on a contact of stiffness k the force
  error decays at the rate k / D_z, so the axial damping sets the force loop's bandwidth.

Axial force schedule (`force_setpoint[2]`, +f pushes the connector down): a small seating force F_seat until
the peg is seated (the axial contact force first reaches half of it, or the tip passes the believed mouth:
a peg that enters without touching must not crawl in at the seating speed), then a linear ramp over `ramp_s`
to the insertion force F_insert, held to the end:

    F_d(t) = F_seat + (F_insert - F_seat) clip((t - t_contact) / T_ramp, 0, 1).

Gains (`FORCE_GAINS`), ours, for an 8 mm square peg with 0.3-0.6 mm clearance, a 0.4-0.8 mm chamfer and
4.5 mm insertion depth at 250 Hz, inside the box M in [0.1, 10], D in [5, 500], K in [0, 2000]:

* position axes: K = 2000 N/m (the box maximum: the stiffest position loop), D = 300 N s/m (zeta = 3.4 with
  M = 1 kg, damped for a stiff contact in series); rotations K = 40 N m/rad, D = 10 N m s/rad; S = I before
  INSERT uses the same schedule on z;
* force axis: K_z = 0, M_z = 1 kg, D_z = 400 N s/m. The free descent from the align height (0.5 mm above
  the mouth) is F_seat / D_z = 2.5 mm/s, so first contact is made at a low speed (a soft landing), and on
  the stiff servo in series (1e5 N/m) the force loop's pole is k / D_z = 250 rad/s at 250 Hz sampling
  (k dt^2 / (M + dt D_z) = 0.6, inside the sampled loop's stability bound);
* F_seat = 1 N, F_insert = 5 N, T_ramp = 0.2 s: 5 N overcomes the insertion friction of the engaged peg and
  stays a third of the 15 N soft lateral threshold even if the chamfer turns all of it sideways; inside
  the hole the peg travels at (F_insert - friction) / D_z, up to 12.5 mm/s. On the flat face beside a hole
  the measured axial force settles at 5.00 N with a 0.04 N spread (tests/test_classical_controllers.py).
* M = 1 kg / 0.1 kg m^2 throughout: the mass never jumps, so the margin of Eq. 3 is 2 D >= 10. Entering
  force control lowers K_z from 2000 to 0, which only releases storage.

Proposals name the instruction's target, advance stages with `envs.nominal.next_stage` and are fresh every
sample; the contact time lives in the source state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, Route, make_command, next_stage, proposal_from, workcell_target
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS, Stage
from paco_jax.observation import Observation
from paco_jax.types import Schedule
from proposals.fixed_admittance import validate_schedule

FORCE_AXIS = 2  # z, the insertion axis


class ForceGains(NamedTuple):
    position: Schedule  # every axis before INSERT, the position axes after
    force_axis_mass: float  # kg, on z under force control
    force_axis_damping: float  # N s/m: the force loop's bandwidth
    seat_force_n: float
    insert_force_n: float
    ramp_s: float


FORCE_GAINS = ForceGains(
    position=Schedule((1.0, 1.0, 1.0, 0.1, 0.1, 0.1), (300.0, 300.0, 300.0, 10.0, 10.0, 10.0),
                      (2000.0, 2000.0, 2000.0, 40.0, 40.0, 40.0)),
    force_axis_mass=1.0, force_axis_damping=400.0, seat_force_n=1.0, insert_force_n=5.0, ramp_s=0.2)


class ForceState(NamedTuple):
    position: Schedule
    force_schedule: Schedule  # the schedule under force control: `position` with K_z = 0 and the force-axis M, D
    seat_force_n: jax.Array
    insert_force_n: jax.Array
    ramp_s: jax.Array
    contact_time_s: jax.Array  # first sample in INSERT seated: F_z >= F_seat / 2 or below the mouth (inf: not yet)


def force_selection(stage):
    """I - S: the force-controlled axes (z from INSERT on)."""
    return (jnp.arange(6) == FORCE_AXIS) & (stage >= Stage.INSERT)


def force_setpoint_at(state: ForceState, time_s):
    """F_d(t) of the module docstring (seating force before contact)."""
    progress = jnp.clip((time_s - state.contact_time_s) / state.ramp_s, 0, 1)
    progress = jnp.where(jnp.isfinite(state.contact_time_s), progress, 0)
    return state.seat_force_n + (state.insert_force_n - state.seat_force_n) * progress


def _check_gains(gains: ForceGains, config: ShieldConfig) -> Schedule:
    """The position schedule as validated floats; a ValueError names the first gain out of its range."""
    def check(field, value, low, high):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
            raise ValueError(f"gains.{field} must be a finite number in [{low}, {high}], got {value!r}")
    axis = FORCE_AXIS
    check("force_axis_mass", gains.force_axis_mass, config.mass_min[axis], config.mass_max[axis])
    check("force_axis_damping", gains.force_axis_damping, config.damping_min[axis], config.damping_max[axis])
    for field in ("seat_force_n", "insert_force_n", "ramp_s"):
        check(field, getattr(gains, field), 1e-6, math.inf)
    return validate_schedule(gains.position, "gains.position", config)


def force_scheduling(gains: ForceGains = FORCE_GAINS, *, config: ShieldConfig, name: str = "force-scheduling",
                     route: Route = Route.DIRECT) -> ProposalSource:
    """Raibert-Craig hybrid control with the scheduled axial force (module docstring); `config` gives the box.

    `route`: DIRECT (as published, Table 1 bottom) or SHIELD (the same proposals, force axes and setpoints
    through the full shield: Table 2's force-only baseline, which differs from the semantic modes only in the
    source)."""
    position = _check_gains(gains, config)
    if route not in (Route.DIRECT, Route.SHIELD):
        raise ValueError(f"force_scheduling: route must be Route.DIRECT or Route.SHIELD, got {route!r}")
    route = Route(route)

    def init(obs: Observation, settings):
        dtype = obs.time_s.dtype
        theta = Schedule(*(jnp.asarray(v, dtype) for v in position))
        on_axis = jnp.arange(6) == FORCE_AXIS
        force_theta = Schedule(mass=jnp.where(on_axis, jnp.asarray(gains.force_axis_mass, dtype), theta.mass),
                               damping=jnp.where(on_axis, jnp.asarray(gains.force_axis_damping, dtype), theta.damping),
                               stiffness=jnp.where(on_axis, jnp.zeros((), dtype), theta.stiffness))
        f = lambda v: jnp.asarray(v, dtype)
        return ForceState(position=theta, force_schedule=force_theta, seat_force_n=f(gains.seat_force_n),
                          insert_force_n=f(gains.insert_force_n), ramp_s=f(gains.ramp_s),
                          contact_time_s=f(jnp.inf))

    def propose(obs: Observation, key, state: ForceState):
        stage = next_stage(obs)
        force_axes = force_selection(stage)
        axial = jnp.where(jnp.isfinite(obs.wrench[FORCE_AXIS]), obs.wrench[FORCE_AXIS], 0)
        seated = (axial >= 0.5 * state.seat_force_n) | (obs.depth_estimate > 0)
        started = (stage >= Stage.INSERT) & seated & ~jnp.isfinite(state.contact_time_s)
        state = state._replace(contact_time_s=jnp.where(started, obs.time_s, state.contact_time_s))
        under_force = jnp.any(force_axes)
        theta = jax.tree.map(lambda f, p: jnp.where(under_force, f, p), state.force_schedule, state.position)
        setpoint = jnp.where(force_axes, force_setpoint_at(state, obs.time_s), 0)
        proposal = proposal_from(obs, theta, stage, workcell_target(obs), SOURCE_IDS["force-scheduling"])
        return make_command(proposal, route=route, force_setpoint=setpoint, force_axes=force_axes), state

    return ProposalSource(name=name, init=init, propose=propose)
