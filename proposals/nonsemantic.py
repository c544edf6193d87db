"""The nonsemantic shielded controller: one task-agnostic schedule, no language, no vision, through the shield.

Owns `nonsemantic_proposal` / `nonsemantic_source`, the JAX twin of `hardware.sources.nonsemantic_service`:
one schedule for every stage (`paco_jax.constants.NONSEMANTIC_SCHEDULE`), no recovery cue, and a binding from
geometry only (the believed port nearest the TCP). It sees only the sensed observation and is delivered as a
policy-rate service (`proposals.service.at_policy_rate`).
"""

from __future__ import annotations

import jax.numpy as jnp

from envs.interface import ProposalSource, nearest_port, next_stage, proposal_from
from paco_jax.constants import NONSEMANTIC_SCHEDULE, SOURCE_IDS
from paco_jax.observation import Observation
from paco_jax.types import Proposal, Schedule
from proposals.service import at_policy_rate, per_sample_source


def nonsemantic_proposal(obs: Observation) -> Proposal:
    theta = Schedule(*(jnp.asarray(v, obs.time_s.dtype) for v in NONSEMANTIC_SCHEDULE))
    return proposal_from(obs, theta, next_stage(obs), nearest_port(obs), SOURCE_IDS["nonsemantic"])


def nonsemantic_source(**service) -> ProposalSource:
    return at_policy_rate(per_sample_source("nonsemantic", nonsemantic_proposal), **service)
