"""The scripted nominal proposal source: approach, align, insert with one fixed compliance schedule.

Owns `nominal_source` (and `missing_source`, which never delivers a proposal) and its per-instance settings
(`ScriptedSettings`, `scripted_settings`). Every proposal is fresh (issued and received at the sample), binds
the instruction's target (the source is an oracle script: it reads the task's truth) or a fixed port, and
asks for the next stage once the reference has reached the current stage's goal. Its reference schedules are
`paco_jax.constants.COMPLIANT` and `STIFF`. It exercises the environment end to end; the paper's baselines,
the oracle script and the learned model are separate sources with this same interface (`proposals/`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, next_stage, proposal_from
from paco_jax.constants import COMPLIANT, SOURCE_IDS
from paco_jax.observation import Observation
from paco_jax.shield import missing_proposal
from paco_jax.types import Schedule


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
    instruction's (a wrong-object proposal). Per-instance `ScriptedSettings` may replace both (sweep settings),
    so a batch can mix them under one compile."""

    def init(obs: Observation, settings):
        return scripted_settings(theta, target, dtype=obs.time_s.dtype) if settings is None else settings

    def propose(obs: Observation, key, settings: ScriptedSettings):
        binding = jnp.where(settings.target >= 0, settings.target, obs.truth.target_port)
        proposal = proposal_from(obs, settings.theta, next_stage(obs), binding, SOURCE_IDS["nominal"])
        missing = missing_proposal(obs.time_s.dtype)
        return jax.tree.map(lambda p, m: jnp.where(settings.deliver, p, m), proposal, missing), settings

    return ProposalSource(name=name, init=init, propose=propose, privileged=True)


def missing_source() -> ProposalSource:
    """Never delivers a proposal (a dead VLA service)."""

    def propose(obs: Observation, key, source_state):
        return missing_proposal(obs.time_s.dtype), source_state

    return ProposalSource(name="missing", init=lambda obs, settings: (), propose=propose)
