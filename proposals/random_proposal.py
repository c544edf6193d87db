"""The random proposal source: random bindings, stages, cues and schedules through the full shield.

Owns `random_proposal` / `random_source`, Table 2's "Random proposal" control (the paper's Table
tab:semantic): a source that carries no information about the task, so whatever it achieves is what the shield,
the recovery map and the plant give a meaningless proposal stream. Each call (once per policy period, as a
service: `proposals.service.at_policy_rate`) draws from the key the runner gives the sample:

* binding: uniform over the present ports of the nominal layout (`Observation.port_present`, sensed);
* stage: uniform over the task stages (`paco_jax.constants.Stage`: APPROACH, ALIGN, INSERT, DONE);
* recovery cue: a fair coin;
* schedule theta_hat: every axis of M, D and K uniform in the shield's parameter box (`ShieldConfig`);
* no target correction; fresh stamps and the current context (it is random, not stale).

It sees only the sensed observation (not privileged). The shield still projects every schedule, so what the
schedules can do is bounded by the box, the margin and the tank; the gate rejects nothing of it but the binding
switches after the binding locks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, proposal_from
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS, Stage
from paco_jax.observation import Observation
from paco_jax.types import Proposal, Schedule
from proposals.service import at_policy_rate


def random_proposal(obs: Observation, key, config: ShieldConfig) -> Proposal:
    """One random proposal for this sample (module docstring), drawn from `key`."""
    dtype = obs.time_s.dtype
    binding_key, stage_key, cue_key, mass_key, damping_key, stiffness_key = jax.random.split(key, 6)
    present = jnp.asarray(obs.port_present, bool)
    logits = jnp.where(present, 0.0, -jnp.inf)
    binding = jax.random.categorical(binding_key, logits).astype(jnp.int32)
    stage = jax.random.randint(stage_key, (), 0, len(Stage)).astype(jnp.int32)
    cue = jax.random.bernoulli(cue_key)

    def uniform(k, low, high):
        return jax.random.uniform(k, (6,), dtype, jnp.asarray(low, dtype), jnp.asarray(high, dtype))

    theta = Schedule(uniform(mass_key, config.mass_min, config.mass_max),
                     uniform(damping_key, config.damping_min, config.damping_max),
                     uniform(stiffness_key, config.stiffness_min, config.stiffness_max))
    return proposal_from(obs, theta, stage, binding, SOURCE_IDS["random"], recovery_cue=cue)


def random_source(*, config: ShieldConfig, name: str = "random", **service) -> ProposalSource:
    """The random proposal source as a policy-rate service (`service`: `at_policy_rate`'s options)."""
    if not isinstance(config, ShieldConfig):
        raise TypeError(f"random_source: config must be a ShieldConfig, got {type(config).__name__}")

    inner = ProposalSource(name, init=lambda obs, settings: (),
                           propose=lambda obs, key, state: (random_proposal(obs, key, config), state))
    return at_policy_rate(inner, **service)
