"""A proposal service at the policy rate, with the timing of a real one: latency, jitter, drops, late replies.

Owns `per_sample_source` (a source from a function that proposes from every observation), `ServiceTiming`
(how a service answers: median latency, log-normal jitter, the chance a reply is lost, the chance it comes
late), and `at_policy_rate`, which wraps a per-sample source into a task-level service as the robot's
`hardware.sources.AsyncClient` delivers one: it computes a proposal from the observation once every
`period_s` (issued then), the reply reaches the runtime its latency later (received then), and on the
samples in between nothing arrives (a missing proposal), so the shield runs on the latched proposal. One
call is in flight at a time, as on the robot: a slow reply delays the next call and is delivered late (the
gate rejects it), a dropped one frees the service when its latency has passed. The defaults are the paper's policy rate (50 Hz) and the twin's latency
(`paco_jax.constants.POLICY_PERIOD_S`, `SERVICE_LATENCY_S`) with no jitter, drops or late replies; a
stochastic timing draws from the key the runner gives each sample, so it is seeded and reproducible. The
wrapper keeps the inner source's `privileged` flag.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource
from paco_jax.constants import POLICY_PERIOD_S, SERVICE_LATENCY_S
from paco_jax.shield import missing_proposal
from paco_jax.types import Proposal


@dataclasses.dataclass(frozen=True)
class ServiceTiming:
    """How a proposal service answers (s). Each call's latency is `latency_s * exp(jitter * N(0, 1))`; with
    probability `drop_probability` the reply never arrives, with `late_probability` it arrives after
    `late_latency_s` instead (past the gate's service timeout, 0.20 s, by default)."""

    latency_s: float = SERVICE_LATENCY_S
    jitter: float = 0.0
    drop_probability: float = 0.0
    late_probability: float = 0.0
    late_latency_s: float = 0.25

    def __post_init__(self):
        def fail(name, limit):
            raise ValueError(f"ServiceTiming.{name} must be {limit}, got {getattr(self, name)!r}")

        for name in ("latency_s", "jitter", "late_latency_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                fail(name, "a finite number >= 0")
        for name in ("drop_probability", "late_probability"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
                fail(name, "in [0, 1]")
        if self.drop_probability + self.late_probability > 1:
            fail("late_probability", f"<= 1 - drop_probability = {1 - self.drop_probability}")

    @property
    def stochastic(self) -> bool:
        return self.jitter > 0 or self.drop_probability > 0 or self.late_probability > 0


class ServiceState(NamedTuple):
    inner: object  # the wrapped source's state
    pending: Proposal  # the reply in flight
    pending_valid: jax.Array  # bool: it will arrive (a dropped reply does not)
    busy_until_s: jax.Array  # when the call in flight returns, delivered or dropped (-inf: none)
    next_issue_s: jax.Array  # the earliest observation time at which the service is called again


def per_sample_source(name: str, proposal_fn: Callable, *, privileged: bool = False) -> ProposalSource:
    """A stateless source that calls `proposal_fn(observation)` every sample."""
    return ProposalSource(name=name, init=lambda obs, settings: (),
                          propose=lambda obs, key, state: (proposal_fn(obs), state), privileged=privileged)


def reply_latency(timing: ServiceTiming, key, dtype):
    """(latency of one reply in s, whether it arrives at all), drawn from `key`."""
    if not timing.stochastic:
        return jnp.asarray(timing.latency_s, dtype), jnp.asarray(True)
    jitter_key, fate_key = jax.random.split(key)
    latency = timing.latency_s * jnp.exp(timing.jitter * jax.random.normal(jitter_key, (), dtype))
    fate = jax.random.uniform(fate_key, (), dtype)
    late = fate >= 1 - timing.late_probability
    latency = jnp.where(late, jnp.asarray(timing.late_latency_s, dtype), latency)
    return latency.astype(dtype), fate >= timing.drop_probability


def at_policy_rate(source: ProposalSource, *, period_s: float = POLICY_PERIOD_S,
                   latency_s: float | None = None, timing: ServiceTiming | None = None,
                   name: str | None = None) -> ProposalSource:
    """`source` called once per `period_s`; its reply delivered with `timing` (or a fixed `latency_s`)."""
    if not (0 < period_s < float("inf")):
        raise ValueError(f"at_policy_rate: period_s must be finite and > 0, got {period_s}")
    if latency_s is not None and timing is not None:
        raise ValueError("at_policy_rate: give latency_s or timing, not both")
    if latency_s is not None and not (0 <= latency_s < float("inf")):
        raise ValueError(f"at_policy_rate: latency_s must be finite and >= 0, got {latency_s}")
    timing = timing if timing is not None else ServiceTiming(latency_s=SERVICE_LATENCY_S if latency_s is None
                                                             else latency_s)

    def init(obs, settings):
        dtype = obs.time_s.dtype
        never = jnp.asarray(-jnp.inf, dtype)
        return ServiceState(inner=source.init(obs, settings), pending=missing_proposal(dtype),
                            pending_valid=jnp.asarray(False), busy_until_s=never, next_issue_s=never)

    def propose(obs, key, state: ServiceState):
        now = obs.time_s
        missing = missing_proposal(now.dtype)
        # a reply due this sample arrives this sample: sample times and stamps are float sums that may
        # disagree in the last ulp, so compare with a microsecond's slack and stamp it received by now
        slack = jnp.asarray(1e-6, now.dtype)
        arrived = state.pending_valid & (state.pending.received_s <= now + slack)
        reply = state.pending._replace(received_s=jnp.minimum(state.pending.received_s, now))
        delivered = jax.tree.map(lambda p, m: jnp.where(arrived, p, m), reply, missing)
        # one call in flight, as on the robot: the next starts when this one has returned and a period
        # has passed since it started; a slow reply is delivered late, never superseded
        due = (now >= state.next_issue_s) & (now + slack >= state.busy_until_s)
        if timing.stochastic:
            key, timing_key = jax.random.split(key)
            latency, arrives = reply_latency(timing, timing_key, now.dtype)
        else:
            latency, arrives = reply_latency(timing, key, now.dtype)
        fresh, inner = source.propose(obs, key, state.inner)
        returns = now + latency
        fresh = fresh._replace(received_s=returns)  # the call starts now, whatever its issue stamp
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(due, a, b), new, old)  # noqa: E731
        new_state = ServiceState(inner=keep(inner, state.inner), pending=keep(fresh, state.pending),
                                 pending_valid=jnp.where(due, arrives, state.pending_valid & ~arrived),
                                 busy_until_s=jnp.where(due, returns, state.busy_until_s),
                                 next_issue_s=jnp.where(due, now + jnp.asarray(period_s - 1e-6, now.dtype),
                                                        state.next_issue_s))
        return delivered, new_state

    return ProposalSource(name=name or source.name, init=init, propose=propose, privileged=source.privileged)
