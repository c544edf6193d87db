"""The proposal interface between sources and the environment: what a source is, what it sends, and helpers.

Owns `ProposalSource` (a named pair of pure functions and whether the source is an oracle), `Command` and
`Route` (what a source sends besides a bare `Proposal`: the runtime it goes through, force-controlled axes and
a controller's own tank level), `make_command` / `as_command`, and the helpers every source shares:
`proposal_from` (a fresh proposal for this sample), `next_stage` (the scripted stage advance),
`nearest_port` and `workcell_target` (a binding from geometry alone), and `for_source` (the observation a
source may see). Sources import this module, never the MJX environment; it imports no MuJoCo.

A source is `init(observation, settings) -> state` and `propose(observation, key, state) -> (out, state)`,
where `out` is a `paco_jax.types.Proposal` (through the full shield) or a `Command`; `settings` is a
per-instance pytree a sweep may pass (None otherwise). Every function is jit/vmap-able JAX. A source that
is not `privileged` gets `Observation.truth = None` from the runner (`for_source`): it cannot read the task's
truth even by mistake.
"""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from paco_jax.constants import Stage
from paco_jax.observation import Observation
from paco_jax.types import Proposal, Schedule


class Route(enum.IntEnum):
    """The runtime a command goes through."""

    SHIELD = 0  # the full PaCo shield: gate, governor with recovery, projection, tank (`shield_step`)
    DIRECT = 1  # a classical controller as published: box clip, governor as a monitor (`direct_step`)
    # A direct task-space policy (Table 3): `Command.pose_delta` moves the servo's pose target itself, no
    # admittance port in between (the port is held at rest); the governor runs as a monitor (`direct_step`).
    POSE = 2


class Command(NamedTuple):
    """What a source sends each sample: a proposal and how the runtime treats it (`make_command`).

    On `force_axes` (the Raibert-Craig selection I - S) the task reference does not move and Eq. 1 is driven
    by `wrench - force_setpoint`: with zero stiffness on such an axis the port settles where the contact
    wrench equals the setpoint (+Fz pushes the connector down). `tank_energy` is a DIRECT controller's own
    tank level after the sample (NaN: it has none), booked by the Eq. 7 audit only.
    """

    proposal: Proposal
    route: jax.Array  # int32 Route
    force_setpoint: jax.Array  # (6,) N, N m
    force_axes: jax.Array  # (6,) bool
    tank_energy: jax.Array  # scalar J
    pose_delta: jax.Array  # (6,) m, rad: Route.POSE only


class ProposalSource(NamedTuple):
    """A proposal source: `init(observation, settings) -> state`, `propose(observation, key, state) ->
    (Proposal or Command, state)`. `privileged` declares an oracle: only then does the runner hand it the
    task's truth (`Observation.truth`)."""

    name: str
    init: Callable
    propose: Callable
    privileged: bool = False


def make_command(proposal: Proposal, route=Route.SHIELD, force_setpoint=None, force_axes=None,
                 tank_energy=None, pose_delta=None) -> Command:
    """A `Command` with defaults: no force control, no own tank, no pose motion."""
    dtype = proposal.theta.mass.dtype
    return Command(proposal=proposal, route=jnp.asarray(route, jnp.int32),
                   force_setpoint=jnp.zeros(6, dtype) if force_setpoint is None else jnp.asarray(force_setpoint, dtype),
                   force_axes=jnp.zeros(6, bool) if force_axes is None else jnp.asarray(force_axes, bool),
                   tank_energy=jnp.asarray(jnp.nan if tank_energy is None else tank_energy, dtype),
                   pose_delta=jnp.zeros(6, dtype) if pose_delta is None else jnp.asarray(pose_delta, dtype))


def as_command(out) -> Command:
    """A source's output as a `Command` (a bare `Proposal` goes through the shield)."""
    return out if isinstance(out, Command) else make_command(out)


def for_source(source: ProposalSource, observation: Observation) -> Observation:
    """The observation `source` may see: the task's truth only for an oracle."""
    return observation if source.privileged else observation._replace(truth=None)


def proposal_from(obs: Observation, theta: Schedule, stage, binding, source_id: int, recovery_cue=False,
                  target_offset=None) -> Proposal:
    """A fresh, valid proposal for this sample's context (issued and received now); `target_offset` (3,) m
    corrects the bound port's nominal position (default none)."""
    dtype = obs.time_s.dtype
    as_array = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    offset = jnp.zeros(3, dtype) if target_offset is None else as_array(target_offset)
    return Proposal(present=jnp.asarray(True), binding=jnp.asarray(binding, jnp.int32), target_offset=offset,
                    stage=jnp.asarray(stage, jnp.int32), recovery_cue=jnp.asarray(recovery_cue),
                    theta=Schedule(as_array(theta.mass), as_array(theta.damping), as_array(theta.stiffness)),
                    issued_s=obs.time_s, received_s=obs.time_s, context_id=obs.context_id,
                    binding_valid=jnp.asarray(True), source_id=jnp.int32(source_id))


def next_stage(obs: Observation):
    """Advance one stage once the reference is at the goal; stay in INSERT until the end."""
    advance = obs.goal_reached & (obs.stage < Stage.INSERT)
    return jnp.where(advance, obs.stage + 1, obs.stage).astype(jnp.int32)


def nearest_port(obs: Observation):
    """The believed (present) port nearest the TCP in the plane (geometry only)."""
    distances = jnp.hypot(*(obs.believed_ports[:, :2] - obs.pose[None, :2]).T)
    return jnp.argmin(jnp.where(obs.port_present, distances, jnp.inf)).astype(jnp.int32)


def workcell_target(obs: Observation):
    """The port a source without language binds: the workcell program's fixed target where it has one (a
    one-port cell), else the believed port nearest the TCP."""
    return jnp.where(obs.program_target >= 0, obs.program_target, nearest_port(obs)).astype(jnp.int32)
