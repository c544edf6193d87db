"""Rule-based admittance (Hogan 1985, scheduled) as a JAX source on the DIRECT route.

Owns `RuleSchedules` / `RULE_SCHEDULES` (the baseline's gains), `RuleState` (its contact flag),
`contact_update`, `rule_schedule` and `rule_admittance`.

Method. The same target impedance as `proposals.fixed_admittance`, Eq. 1 in admittance causality,

    M dv/dt + D v + K x = F,        servo target = reference + x,

but theta = (M, D, K) is switched by rules on the task stage and on a contact event, as industrial
"guarded-move" insertion programs do:

* TRACK, before contact: stiff on every axis (the box's top stiffness on the translations), so the connector
  follows the reference through the approach and the align move; in free space F ~ 0, so the stiffness only
  matters against disturbances and at first touch.
* Contact is detected when the measured contact force |(Fx, Fy, Fz)| exceeds `contact_on_n`; the flag is
  latched for the rest of the trial (kept in `RuleState`), so the schedule switches once and never chatters
  on a contact that makes and breaks (a chamfer, a bounce).
* GUARDED, contact before INSERT: compliant on every translation, to stop pushing on something unexpected.
* INSERT, contact in or after the INSERT stage: compliant laterally and in tilt, so the chamfer can steer the
  peg onto the hole's axis, and damping-controlled along the insertion axis (K_z = 0, D_z large): the axial
  port then yields at the velocity F_z / D_z, so the axial contact force settles at D_z times the insertion
  speed (500 N s/m * 8 mm/s = 4 N) instead of growing with the reference's overtravel, and it pushes through
  friction at a force that does not depend on how deep the reference has gone.

Gains (`RULE_SCHEDULES`), ours, for an 8 mm square peg with 0.3-0.6 mm clearance and a 0.4-0.8 mm chamfer at
250 Hz, inside the box M in [0.1, 10], D in [5, 500], K in [0, 2000]:

* TRACK: K = 2000 N/m (the box maximum), D = 300 N s/m (zeta = 3.4 with M = 1 kg: damped for a stiff
  contact in series, as the fixed schedule), rotations K = 40 N m/rad, D = 10 N m s/rad.
* GUARDED: K = 200 N/m, D = 100 N s/m on the translations (a 1 mm misfit costs 0.2 N), rotations K = 2,
  D = 5.
* INSERT: laterally K = 200 N/m, D = 100 N s/m (the chamfer shifts the peg by 1 mm with 0.2 N); axially
  K = 0, D = 500 N s/m (the box maximum: the largest axial force the damping rule can make at 8 mm/s);
  rotations K = 2 N m/rad, D = 5 N m s/rad (compliant tilt, the box's floor damping).
* M = 1 kg / 0.1 kg m^2 on every schedule: the mass never jumps, so the margin of Eq. 3 is 2 D >= 10.
* `contact_on_n` = 1.0 N: 20 times the filtered sensor noise (about 0.05 N on |F|) and well below any contact
  load that matters.

Every switch lowers stiffness (TRACK -> GUARDED -> INSERT, axially 2000 -> 200 -> 0) and the mass is constant,
so no switch adds stored energy: the schedule is passive. Proposals name the instruction's target, advance
stages with `envs.nominal.next_stage` and are fresh every sample.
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


class RuleSchedules(NamedTuple):
    track: Schedule  # free space, every stage
    guarded: Schedule  # contact before INSERT
    insert: Schedule  # contact in INSERT (or later)


_MASS = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1)
RULE_SCHEDULES = RuleSchedules(
    track=Schedule(_MASS, (300.0, 300.0, 300.0, 10.0, 10.0, 10.0), (2000.0, 2000.0, 2000.0, 40.0, 40.0, 40.0)),
    guarded=Schedule(_MASS, (100.0, 100.0, 100.0, 5.0, 5.0, 5.0), (200.0, 200.0, 200.0, 2.0, 2.0, 2.0)),
    insert=Schedule(_MASS, (100.0, 100.0, 500.0, 5.0, 5.0, 5.0), (200.0, 200.0, 0.0, 2.0, 2.0, 2.0)),
)
CONTACT_ON_N = 1.0


class RuleState(NamedTuple):
    schedules: RuleSchedules
    contact_on_n: jax.Array  # N
    contact: jax.Array  # bool, latched
    contact_time_s: jax.Array  # when contact was first detected (inf: not yet)


def contact_update(state: RuleState, obs: Observation) -> RuleState:
    """Latch the contact flag the first time |F| exceeds the threshold (a non-finite wrench detects nothing)."""
    force = jnp.linalg.norm(jnp.where(jnp.isfinite(obs.wrench[:3]), obs.wrench[:3], 0))
    detected = ~state.contact & (force > state.contact_on_n)
    return state._replace(contact=state.contact | detected,
                          contact_time_s=jnp.where(detected, obs.time_s, state.contact_time_s))


def rule_schedule(schedules: RuleSchedules, stage, contact) -> Schedule:
    """The rule table: TRACK without contact, GUARDED with contact before INSERT, INSERT with contact after."""
    in_insert = stage >= Stage.INSERT
    pick = lambda track, guarded, insert: jnp.where(
        contact, jnp.where(in_insert, insert, guarded), track)
    return jax.tree.map(pick, schedules.track, schedules.guarded, schedules.insert)


def rule_admittance(schedules: RuleSchedules = RULE_SCHEDULES, *, config: ShieldConfig,
                    contact_on_n: float = CONTACT_ON_N, name: str = "rule-admittance") -> ProposalSource:
    """Stage- and contact-scheduled admittance (module docstring)."""
    checked = RuleSchedules(*(validate_schedule(theta, f"schedules.{field}", config)
                              for field, theta in zip(RuleSchedules._fields, schedules)))
    if not (isinstance(contact_on_n, (int, float)) and math.isfinite(contact_on_n) and contact_on_n > 0):
        raise ValueError(f"contact_on_n must be a finite force > 0 N, got {contact_on_n!r}")

    def init(obs: Observation, settings):
        dtype = obs.time_s.dtype
        as_arrays = RuleSchedules(*(Schedule(*(jnp.asarray(v, dtype) for v in theta)) for theta in checked))
        return RuleState(schedules=as_arrays, contact_on_n=jnp.asarray(contact_on_n, dtype),
                         contact=jnp.asarray(False), contact_time_s=jnp.asarray(jnp.inf, dtype))

    def propose(obs: Observation, key, state: RuleState):
        state = contact_update(state, obs)
        stage = next_stage(obs)
        theta = rule_schedule(state.schedules, stage, state.contact)
        proposal = proposal_from(obs, theta, stage, workcell_target(obs), SOURCE_IDS["rule-admittance"])
        return make_command(proposal, route=Route.DIRECT), state

    return ProposalSource(name=name, init=init, propose=propose)
