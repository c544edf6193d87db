"""PaCo's task-level compliance proposals and the nonsemantic shielded controller, as JAX sources.

Owns `paco_proposal` / `paco_source` and `nonsemantic_proposal` / `nonsemantic_source`: the same two methods
the robot runs as services (`hardware.sources.paco_service`, `nonsemantic_service`), with the same schedules
imported from there, so a trial on the twin and a trial in MJX propose the same thing from the same
observation (tests/test_proposals.py checks it on shared vectors). Both go through the full shield (gate,
governor and recovery, projection, tank) and are delivered as services at the policy rate
(`proposals.service.at_policy_rate`: 50 Hz, 10 ms latency), so between replies the shield runs on the
latched proposal.

* PaCo proposals: the instructed port (semantic binding), the scripted stage, the stage's compliant
  schedule (APPROACH tracks, ALIGN is compliant, INSERT softer still laterally and in tilt so the chamfer
  steers the connector), the lateral stiffness scaled down for a part whose admissible force (its material)
  is below 15 N, and a recovery cue when the lateral contact force passes 60% of the part's limit.
* Nonsemantic shield: one task-agnostic schedule for every stage, no language and no cue: the binding is the
  believed port nearest the TCP (geometry only).
"""

from __future__ import annotations

import jax.numpy as jnp

from envs.insertion import Observation, ProposalSource, Stage
from envs.nominal import next_stage, proposal_from
from hardware.sources import NONSEMANTIC_SCHEDULE, PACO_REFERENCE_FORCE_N, PACO_SCHEDULES
from paco_jax.types import Proposal, Schedule
from proposals.service import at_policy_rate

PACO_SOURCE_ID = 10  # hardware.sources.METHODS
NONSEMANTIC_SOURCE_ID = 11
RECOVERY_CUE_FRACTION = 0.6  # of the part's force limit (as paco_service)


def _stage_table(dtype):
    """(stages, 6) arrays of mass, damping, stiffness for APPROACH, ALIGN, INSERT."""
    rows = [PACO_SCHEDULES[stage] for stage in (Stage.APPROACH, Stage.ALIGN, Stage.INSERT)]
    return Schedule(*(jnp.asarray([row[i] for row in rows], dtype) for i in range(3)))


def paco_proposal(obs: Observation) -> Proposal:
    dtype = obs.time_s.dtype
    stage = next_stage(obs)
    table = _stage_table(dtype)
    row = jnp.clip(stage, Stage.APPROACH, Stage.INSERT)
    limit = obs.material_force_limit_n.astype(dtype)
    scale = jnp.minimum(1.0, limit / PACO_REFERENCE_FORCE_N)
    lateral_axes = jnp.arange(6) < 2
    stiffness = table.stiffness[row] * jnp.where(lateral_axes, scale, 1.0)
    theta = Schedule(table.mass[row], table.damping[row], stiffness)
    lateral = jnp.hypot(obs.wrench[0], obs.wrench[1])
    cue = jnp.isfinite(lateral) & (lateral > RECOVERY_CUE_FRACTION * limit)
    return proposal_from(obs, theta, stage, obs.instruction_target, PACO_SOURCE_ID, recovery_cue=cue)


def nearest_port(obs: Observation):
    """The believed port nearest the TCP in the plane (geometry only)."""
    distances = jnp.hypot(*(obs.believed_ports[:, :2] - obs.pose[None, :2]).T)
    return jnp.argmin(distances).astype(jnp.int32)


def nonsemantic_proposal(obs: Observation) -> Proposal:
    theta = Schedule(*(jnp.asarray(v, obs.time_s.dtype) for v in NONSEMANTIC_SCHEDULE))
    return proposal_from(obs, theta, next_stage(obs), nearest_port(obs), NONSEMANTIC_SOURCE_ID)


def _per_sample(name, proposal_fn) -> ProposalSource:
    return ProposalSource(name=name, init=lambda params: (), propose=lambda obs, key, state: (proposal_fn(obs), state))


def paco_source(**service) -> ProposalSource:
    """PaCo proposals as a policy-rate service (`service`: `at_policy_rate`'s period_s / latency_s)."""
    return at_policy_rate(_per_sample("paco", paco_proposal), **service)


def nonsemantic_source(**service) -> ProposalSource:
    return at_policy_rate(_per_sample("nonsemantic", nonsemantic_proposal), **service)
