"""The scripted nominal proposal source: approach, align, insert with one fixed compliance schedule.

Owns `nominal_source` (and `missing_source`, which never delivers a proposal) and two reference schedules:
`COMPLIANT` (soft laterally, so a chamfer can steer the connector) and `STIFF` (the stiffest the boxes
allow, which jams on a misaligned chamfer). Every proposal is fresh (issued and received at the sample),
names the instruction's target, and asks for the next stage once the reference has reached the current
stage's goal. It exercises the environment end to end; the paper's baselines and PaCo's proposal path are
separate sources with this same interface.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.insertion import Observation, ProposalSource, Stage
from paco_jax.shield import missing_proposal
from paco_jax.types import Proposal, Schedule

COMPLIANT = Schedule(mass=(1.0, 1.0, 1.0, 0.1, 0.1, 0.1), damping=(120.0, 120.0, 150.0, 5.0, 5.0, 5.0),
                     stiffness=(300.0, 300.0, 300.0, 5.0, 5.0, 5.0))
STIFF = Schedule(mass=(1.0, 1.0, 1.0, 0.1, 0.1, 0.1), damping=(500.0, 500.0, 500.0, 50.0, 50.0, 50.0),
                 stiffness=(2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0))

NOMINAL_SOURCE_ID = 1


def proposal_from(obs: Observation, theta: Schedule, stage, binding, source_id: int, recovery_cue=False) -> Proposal:
    """A fresh, valid proposal for this sample's context."""
    dtype = obs.time_s.dtype
    as_array = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Proposal(present=jnp.asarray(True), binding=jnp.asarray(binding, jnp.int32),
                    stage=jnp.asarray(stage, jnp.int32), recovery_cue=jnp.asarray(recovery_cue),
                    theta=Schedule(as_array(theta.mass), as_array(theta.damping), as_array(theta.stiffness)),
                    issued_s=obs.time_s, received_s=obs.time_s, context_id=obs.context_id,
                    binding_valid=jnp.asarray(True), source_id=jnp.int32(source_id))


def next_stage(obs: Observation):
    """Advance one stage once the reference is at the goal; stay in INSERT until the end."""
    advance = obs.goal_reached & (obs.stage < Stage.INSERT)
    return jnp.where(advance, obs.stage + 1, obs.stage).astype(jnp.int32)


class ScriptedSettings(NamedTuple):
    """The nominal source's per-instance settings (its source state; constant over a trial)."""

    theta: Schedule  # the fixed schedule it proposes
    target: jax.Array  # int32 port to bind; -1 binds the instruction's target
    deliver: jax.Array  # bool: False models a dead service (every sample is a missing proposal)


def scripted_settings(theta: Schedule = COMPLIANT, target: int = -1, deliver: bool = True, *,
                      dtype=jnp.float32) -> ScriptedSettings:
    return ScriptedSettings(Schedule(*(jnp.asarray(v, dtype) for v in theta)), jnp.int32(target),
                            jnp.asarray(deliver))


def nominal_source(theta: Schedule = COMPLIANT, *, name: str = "nominal", target: int = -1) -> ProposalSource:
    """Scripted stages with the fixed schedule `theta`; `target` >= 0 binds that port instead of the
    instruction's (a wrong-object proposal). Both live in the source state, so a batch can mix them."""

    def init(params):
        return scripted_settings(theta, target, dtype=params.port_pos.dtype)

    def propose(obs: Observation, key, settings: ScriptedSettings):
        binding = jnp.where(settings.target >= 0, settings.target, obs.instruction_target)
        proposal = proposal_from(obs, settings.theta, next_stage(obs), binding, NOMINAL_SOURCE_ID)
        missing = missing_proposal(obs.time_s.dtype)
        return jax.tree.map(lambda p, m: jnp.where(settings.deliver, p, m), proposal, missing), settings

    return ProposalSource(name=name, init=init, propose=propose)


def missing_source() -> ProposalSource:
    """Never delivers a proposal (a dead VLA service)."""

    def propose(obs: Observation, key, source_state):
        return missing_proposal(obs.time_s.dtype), source_state

    return ProposalSource(name="missing", init=lambda params: (), propose=propose)
