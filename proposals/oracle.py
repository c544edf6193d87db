"""The oracle script: scripted stage-wise compliance proposals from the task's truth (privileged).

Owns `oracle_proposal` / `oracle_source`: the upper bound of every table, the method the robot runs as
`hardware.sources.oracle_service` (the same schedules), so a trial on the twin and a trial in MJX propose the
same thing from the same observation (tests/test_proposals.py checks it on shared vectors). It reads the
task's truth: it is an upper bound that no sensing source can be handed, never a vision-language model. It
goes through the full shield and is delivered as a service at the policy rate (`proposals.service`).

* Binding: the instructed port (truth).
* Stage: the scripted advance (`envs.interface.next_stage`).
* Schedule: APPROACH and ALIGN from `ORACLE_SCHEDULES`; INSERT the compliance regime the part's material
  needs (`REGIME_SCHEDULES[TASK_REGIMES[MATERIAL_REGIME[material]]]`: the EV gun's is "plug"), or the regime a per-instance setting names
  (the material-by-schedule calibration of the material family).
* Target correction: how far the fixture has moved (truth), so it follows a moving fixture; the robot's
  nominal layout (and its perception error) is otherwise kept, as every source has it.
* Recovery cue: when the lateral contact force passes `RECOVERY_CUE_FRACTION` of the part's admissible force.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs.interface import ProposalSource, next_stage, proposal_from
from paco_jax.constants import (MATERIAL_REGIME, ORACLE_SCHEDULES, RECOVERY_CUE_FRACTION, REGIME_SCHEDULES,
                                SOURCE_IDS, TASK_REGIMES, Stage)
from paco_jax.observation import Observation
from paco_jax.types import Proposal, Schedule
from proposals.service import at_policy_rate


def stage_table(dtype) -> Schedule:
    """(3 + regimes, 6) rows of mass, damping, stiffness: APPROACH, ALIGN, INSERT-as-oracle, then each regime."""
    rows = [ORACLE_SCHEDULES[Stage.APPROACH], ORACLE_SCHEDULES[Stage.ALIGN], ORACLE_SCHEDULES[Stage.INSERT]]
    rows += [REGIME_SCHEDULES[name] for name in TASK_REGIMES]
    return Schedule(*(jnp.asarray([row[i] for row in rows], dtype) for i in range(3)))


def regime_of(material):
    """The compliance regime (index into `TASK_REGIMES`; the first three are `REGIMES`) a material needs."""
    return jnp.asarray(MATERIAL_REGIME, jnp.int32)[material]


def schedule_for(stage, regime, dtype) -> Schedule:
    """The schedule of `stage` with the INSERT stage in `regime`."""
    table = stage_table(dtype)
    row = jnp.where(stage >= Stage.INSERT, 3 + regime, jnp.clip(stage, Stage.APPROACH, Stage.ALIGN))
    return Schedule(table.mass[row], table.damping[row], table.stiffness[row])


def oracle_proposal(obs: Observation, regime=None) -> Proposal:
    """The oracle's proposal for this sample (see the module docstring); needs `obs.truth`."""
    dtype = obs.time_s.dtype
    truth = obs.truth
    stage = next_stage(obs)
    regime = regime_of(truth.material) if regime is None else regime
    theta = schedule_for(stage, regime, dtype)
    lateral = jnp.hypot(obs.wrench[0], obs.wrench[1])
    cue = jnp.isfinite(lateral) & (lateral > RECOVERY_CUE_FRACTION * truth.force_limit_n.astype(dtype))
    return proposal_from(obs, theta, stage, truth.target_port, SOURCE_IDS["oracle"], recovery_cue=cue,
                         target_offset=truth.fixture_shift)


def oracle_source(**service) -> ProposalSource:
    """The oracle script as a policy-rate service (`service`: `at_policy_rate`'s options). Its per-instance
    setting, if given, is a regime index that replaces the material's (a deliberate wrong schedule)."""

    def init(obs, settings):
        return jnp.int32(-1) if settings is None else jnp.asarray(settings, jnp.int32)

    def propose(obs, key, forced_regime):
        regime = jnp.where(forced_regime >= 0, forced_regime, regime_of(obs.truth.material))
        return oracle_proposal(obs, regime), forced_regime

    return at_policy_rate(ProposalSource("oracle", init, propose, privileged=True), **service)
