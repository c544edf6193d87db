"""Table 2's source-side counterfactuals: masked frames and stale context around any source, and the stand-in.

Owns

* `CounterfactualSettings` and `counterfactual_source(inner, ...)`: a wrapper whose per-instance settings say
  whether the inner source sees the frames zeroed (Masked image) and whether what it proposes was computed for
  an old context, older than the freshness limit (Stale context). It edits only the observation the inner
  source receives and the stamps of what it sends; the environment, the truth and the shield are untouched;
  with both flags off it is the inner source exactly.
* `ParseSettings` and `ideal_parse_source()`: the stand-in Table 2 runs where the learned proposal model
  (`proposals.vla`) is not available. It is NOT the live L+V model and is never reported as one: it is a
  privileged script that acts on a perfect parse of the channels a mode leaves it, computed on the host
  (`experiments.table2.ideal_parse`): the port the instruction (as the mode gives it) denotes in the scene (as
  the mode shows it), or abstain; the compliance regime of the part as seen (or, without frames, as named);
  and, where it has frames, the fixture's true shift (what the camera shows). It tells what an ideal
  language-and-vision follower would score under each counterfactual, which is what the modes' construction
  must make fail, and what the learned model is measured against once it lands.

Masked image: every array of `Observation.frames` is replaced by zeros of its shape and dtype (RGB black, depth
0), `frames_time_s` kept; where a runtime has no frames (None) there is nothing to mask. Stale context: the inner
source sees `context_id - 1` (the previous task context) and every proposal it sends is stamped issued
`stale_age_s` earlier than it was (default: the shield's stale-proposal limit plus one policy period), its
receive stamp kept, so the gate rejects it on context, freshness and timing alike; the inner source's own
scheduling (policy rate, service latency) is unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, as_command, next_stage, proposal_from
from envs.scene import MATERIALS
from paco_jax.config import ShieldConfig
from paco_jax.constants import MATERIAL_REGIME, POLICY_PERIOD_S, RECOVERY_CUE_FRACTION, SOURCE_IDS
from paco_jax.observation import Observation
from paco_jax.shield import missing_proposal
from proposals.oracle import schedule_for
from proposals.service import at_policy_rate

if tuple(MATERIAL_REGIME) != tuple(range(len(MATERIALS))):  # the stand-in reads a regime's material as its index
    raise ImportError("proposals.counterfactual assumes MATERIAL_REGIME maps material m to regime m")


class CounterfactualSettings(NamedTuple):
    """Per-instance settings of `counterfactual_source` (arrays; a batch adds a leading axis)."""

    mask_frames: object  # bool: the inner source sees zeroed frames
    stale_context: object  # bool: the inner source proposes for the previous context, stamped stale
    inner: object = None  # the inner source's own settings (a pytree, or None)


def masked_frames(frames, mask):
    """`frames` with every array zeroed where `mask` (None stays None)."""
    if frames is None:
        return None
    return jax.tree.map(lambda x: jnp.where(mask, jnp.zeros_like(x), x), frames)


def perturbed_observation(obs: Observation, mask_frames, stale_context) -> Observation:
    """What the inner source sees under the flags (module docstring)."""
    context = jnp.where(stale_context, jnp.asarray(obs.context_id) - 1, obs.context_id).astype(jnp.int32)
    return obs._replace(frames=masked_frames(obs.frames, mask_frames), context_id=context)


def counterfactual_source(inner: ProposalSource, *, config: ShieldConfig, stale_age_s: float | None = None,
                          name: str | None = None) -> ProposalSource:
    """`inner` under per-instance `CounterfactualSettings` (module docstring); privileged only if `inner` is."""
    if not isinstance(config, ShieldConfig):
        raise TypeError(f"counterfactual_source: config must be a ShieldConfig, got {type(config).__name__}")
    age = config.stale_proposal_s + POLICY_PERIOD_S if stale_age_s is None else float(stale_age_s)
    if not (age > config.stale_proposal_s and age < float("inf")):
        raise ValueError(f"counterfactual_source: stale_age_s must be finite and above the stale-proposal limit "
                         f"{config.stale_proposal_s} s, got {stale_age_s!r}")

    def flags(settings):
        if settings is None:
            return jnp.asarray(False), jnp.asarray(False), None
        return jnp.asarray(settings.mask_frames, bool), jnp.asarray(settings.stale_context, bool), settings.inner

    def init(obs, settings):
        mask, stale, inner_settings = flags(settings)
        return (mask, stale), inner.init(perturbed_observation(obs, mask, stale), inner_settings)

    def propose(obs, key, state):
        (mask, stale), inner_state = state
        out, inner_state = inner.propose(perturbed_observation(obs, mask, stale), key, inner_state)
        command = as_command(out)
        proposal = command.proposal
        issued = jnp.where(stale, proposal.issued_s - jnp.asarray(age, proposal.issued_s.dtype), proposal.issued_s)
        command = command._replace(proposal=proposal._replace(issued_s=issued))
        return command, ((mask, stale), inner_state)

    return ProposalSource(name=name or f"counterfactual:{inner.name}", init=init, propose=propose,
                          privileged=inner.privileged)


class ParseSettings(NamedTuple):
    """Per-instance settings of the stand-in: what a perfect parse of the mode's channels gives."""

    binding: object  # int32: the port the instruction denotes in the scene as the mode shows it (-1: abstain)
    regime: object  # int32: the INSERT compliance regime (index into paco_jax.constants.REGIMES)
    sees: object  # bool: the mode leaves the frames (the target correction is the fixture's shift)


def ideal_parse_proposal(obs: Observation, settings: ParseSettings):
    """The stand-in's proposal for this sample, or a missing one where it abstains; needs `obs.truth`."""
    dtype = obs.time_s.dtype
    stage = next_stage(obs)
    regime = jnp.asarray(settings.regime, jnp.int32)
    theta = schedule_for(stage, regime, dtype)
    limits = jnp.asarray([m.force_limit_n for m in MATERIALS], dtype)
    limit = jnp.where(settings.sees, obs.truth.force_limit_n.astype(dtype), limits[regime])
    lateral = jnp.hypot(obs.wrench[0], obs.wrench[1])
    cue = jnp.isfinite(lateral) & (lateral > RECOVERY_CUE_FRACTION * limit)
    offset = jnp.where(settings.sees, obs.truth.fixture_shift.astype(dtype), jnp.zeros(3, dtype))
    binding = jnp.asarray(settings.binding, jnp.int32)
    proposal = proposal_from(obs, theta, stage, jnp.maximum(binding, 0), SOURCE_IDS["ideal-parse"],
                             recovery_cue=cue, target_offset=offset)
    return jax.tree.map(lambda live, missing: jnp.where(binding >= 0, live, missing), proposal,
                        missing_proposal(dtype))


def ideal_parse_source(**service) -> ProposalSource:
    """The stand-in (module docstring) as a policy-rate service; its settings are a `ParseSettings` (None:
    it abstains)."""

    def init(obs, settings):
        if settings is None:
            return ParseSettings(jnp.int32(-1), jnp.int32(1), jnp.asarray(False))
        return ParseSettings(jnp.asarray(settings.binding, jnp.int32), jnp.asarray(settings.regime, jnp.int32),
                             jnp.asarray(settings.sees, bool))

    def propose(obs, key, settings):
        return ideal_parse_proposal(obs, settings), settings

    return at_policy_rate(ProposalSource("ideal-parse", init, propose, privileged=True), **service)
