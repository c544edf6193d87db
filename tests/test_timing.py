"""Real timing in simulated trials: the gate's stale, timing and context rejections and the governor's
stale-wrench hold fire inside a rollout, not only in unit tests of the shield.

One compiled batch drives the oracle (at the policy rate) through a service that jitters, drops replies and
answers some late (past the stale-proposal limit), over an F/T link with dropout bursts longer than the
stale-wrench limit, on tasks whose context switches mid-trial. Each check reads the shield's per-sample trace.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.insertion import EnvConfig, InsertionEnv
from envs.rollout import rollout
from envs.tasks import nominal_task
from paco_jax.config import GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.constants import POLICY_PERIOD_S
from proposals import make_source
from proposals.service import ServiceTiming

SWITCH_S = 0.4
TIMING = ServiceTiming(latency_s=0.02, jitter=0.3, drop_probability=0.1, late_probability=0.1, late_latency_s=0.35)
DROPOUT_SAMPLES = 20  # 80 ms at 250 Hz, past the 50 ms stale-wrench limit


@pytest.fixture(scope="module")
def trial():
    env = InsertionEnv(EnvConfig(ft_dropout_probability=0.01, ft_dropout_samples=DROPOUT_SAMPLES))
    source = make_source("oracle", env.config.shield, timing=TIMING)
    task = nominal_task(env.config.scene)._replace(context_switch_s=jnp.float32(SWITCH_S), context_after=jnp.int32(1))
    tasks = jax.tree.map(lambda a: jnp.stack([a] * 4), task)
    run = jax.jit(jax.vmap(lambda p, k: rollout(env, p, k, source)))
    _, records, outcome = run(tasks, jax.random.split(jax.random.key(11), 4))
    return env, jax.device_get(records), jax.device_get(outcome)


def _times(env, trace):
    return (np.arange(trace.gate_reasons.shape[-1]) + 1) * env.config.control_dt_s


def test_late_replies_are_rejected_as_late_and_stale(trial):
    _, records, _ = trial
    reasons = records.shield.gate_reasons
    late = (reasons & GateReason.TIMING) != 0
    assert late.any(), "no reply past the 0.2 s service timeout was rejected"
    # a 0.35 s reply is past the 0.30 s stale limit too; on-time replies are neither
    assert ((reasons[late] & GateReason.STALE) != 0).all()
    assert (records.shield.accepted & ~late).any()


def test_a_reply_issued_before_the_context_switch_is_rejected_after_it(trial):
    env, records, _ = trial
    trace = records.shield
    t = _times(env, trace)
    context = (trace.gate_reasons & GateReason.CONTEXT) != 0
    assert context.any(axis=-1).all(), "every trial crosses the switch and must reject an old-context reply"
    # only replies issued before the switch and arriving after it: within the longest latency after it
    hit_times = np.broadcast_to(t, context.shape)[context]
    assert hit_times.min() >= SWITCH_S - 1e-6
    assert hit_times.max() <= SWITCH_S + TIMING.late_latency_s + POLICY_PERIOD_S + 1e-6
    # and afterwards the source's fresh replies (for the new context) are accepted again
    after = t > SWITCH_S + TIMING.late_latency_s + POLICY_PERIOD_S
    assert (trace.accepted[:, after] & trace.context_ok[:, after]).any(axis=-1).all()


def test_an_fT_dropout_longer_than_the_stale_limit_holds_the_arm(trial):
    env, records, _ = trial
    trace = records.shield
    stale = (trace.governor_events & GovernorEvent.WRENCH_STALE) != 0
    assert stale.any(), "no F/T dropout outlasted the stale-wrench limit"
    assert (trace.governor_mode[stale] >= GovernorMode.HOLD).all()
    assert (trace.velocity_scale[stale] == 0).all()  # a hold commands no motion
    # the stale flag starts once the last wrench is older than the limit, not at the dropout's first sample
    samples_to_stale = int(np.ceil(ShieldConfig().stale_wrench_s / env.config.control_dt_s))
    first = stale & ~np.concatenate([np.zeros_like(stale[:, :1]), stale[:, :-1]], axis=-1)
    for row, col in zip(*np.nonzero(first)):
        assert col >= samples_to_stale - 1


def test_the_shield_keeps_the_contract_through_all_of_it(trial):
    _, records, outcome = trial
    live = ~records.shield.terminated & records.shield.dt_ok
    assert (records.shield.margin_min[live] >= 2 * ShieldConfig().d_margin - 1e-3).all()
    assert (outcome.passivity_violations == 0).all()
