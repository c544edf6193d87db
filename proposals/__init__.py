"""Proposal sources behind one interface, selected by name.

Owns the registry: `SOURCES` (name -> factory `(config, **options) -> envs.interface.ProposalSource`),
`make_source`, `source_names`, `TABLE1_CONTROLLERS` (Table 1 bottom, in the paper's order, with the oracle
script last) and their row labels `DISPLAY_NAMES`, and `switch_source`, one source that runs, per instance,
the controller its settings name, so a whole matched sweep over controllers is one compiled batch.

Every factory takes the environment's `ShieldConfig` (its parameter box, its tank), so no source hides a
default configuration of its own. Every source has the signature of `envs.interface.ProposalSource` and is
jit/vmap-able JAX. The oracle script and the nonsemantic shield send `Proposal`s through the full shield; the
classical baselines send DIRECT `Command`s (as published, under the same thresholds as a monitor). Only the
oracle script (and the scripted nominal source) are `privileged`: they receive the task's truth. The learned
proposal model ("paco-vla", `proposals.vla`) is not: it sees camera frames, the instruction and the sensed state.
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, as_command, for_source
from paco_jax.config import ShieldConfig


def _factory(module: str, function: str, *, takes_config: bool = True):
    def make(config: ShieldConfig, **options) -> ProposalSource:
        build = getattr(importlib.import_module(module), function)
        return build(config=config, **options) if takes_config else build(**options)
    make.__qualname__ = f"{module}.{function}"
    return make


SOURCES = {
    "fixed-admittance": _factory("proposals.fixed_admittance", "fixed_admittance"),
    "rule-admittance": _factory("proposals.rule_admittance", "rule_admittance"),
    "passivity-observer": _factory("proposals.passivity_observer", "passivity_observer"),
    "energy-tank": _factory("proposals.energy_tank", "energy_tank_source"),
    "force-scheduling": _factory("proposals.force_scheduling", "force_scheduling"),
    "nonsemantic": _factory("proposals.nonsemantic", "nonsemantic_source", takes_config=False),
    "oracle": _factory("proposals.oracle", "oracle_source", takes_config=False),
    "nominal": _factory("envs.nominal", "nominal_source", takes_config=False),
    "missing": _factory("envs.nominal", "missing_source", takes_config=False),
    # the learned vision-language proposal model; options: checkpoint_path (default the committed
    # proposals/vla/checkpoints/paco_vla.safetensors), camera_geometry, at_policy_rate's
    "paco-vla": _factory("proposals.vla.source", "vla_source"),
}

TABLE1_CONTROLLERS = ("fixed-admittance", "rule-admittance", "passivity-observer", "energy-tank", "force-scheduling",
                      "nonsemantic", "paco-vla", "oracle")
DISPLAY_NAMES = {
    "fixed-admittance": "Fixed adm. (Hogan 1985)",
    "rule-admittance": "Rule admittance (Hogan 1985)",
    "passivity-observer": "Passivity observer (Hannaford 2002)",
    "energy-tank": "Energy tank (Califano 2022)",
    "force-scheduling": "Force scheduling (Raibert 1981)",
    "nonsemantic": "Nonsemantic shield",
    "oracle": "Oracle script (privileged)",
    "nominal": "Scripted nominal",
    "missing": "No proposals",
    "paco-vla": "PaCo-VLA (learned proposals)",
}


def source_names() -> tuple:
    return tuple(SOURCES)


def check_names(names) -> tuple:
    """The names as a tuple, or a ValueError naming the first unknown one and the choices."""
    names = tuple(names)
    if not names:
        raise ValueError("controllers: at least one source name is needed")
    for name in names:
        if name not in SOURCES:
            raise ValueError(f"unknown source {name!r}; choose from: {', '.join(SOURCES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"controllers: names must not repeat, got {names}")
    return names


def make_source(name: str, config: ShieldConfig, **options) -> ProposalSource:
    """The source `name`, built for the environment's shield `config`."""
    if not isinstance(config, ShieldConfig):
        raise TypeError(f"make_source({name!r}, config): config must be a ShieldConfig, got {type(config).__name__}")
    return SOURCES[check_names([name])[0]](config, **options)


class SwitchState(NamedTuple):
    index: jax.Array  # int32: which of the switch's sources drives this instance
    states: tuple  # every source's own state


class SwitchSettings(NamedTuple):
    """A switch's per-instance settings with settings for its members too (each a pytree, or None)."""

    index: jax.Array  # int32
    members: tuple  # one entry per source of the switch


def switch_source(names, config: ShieldConfig) -> ProposalSource:
    """One source over `names`: each instance is driven by `names[settings]` (an int32 per instance, or a
    `SwitchSettings` that also gives the members' own settings). A member is a registered source's name or
    an already built `ProposalSource` (e.g. a wrapped one: Table 2's counterfactual modes).

    Every source proposes every sample from the same observation and key (the others' replies are dropped),
    each seeing only what it may see (`envs.interface.for_source`), so the chosen one behaves exactly as it
    does alone; the cost is small next to the physics. The switch is privileged if any member is, and strips
    the truth for the members that are not.
    """
    members = tuple(names)
    if all(isinstance(member, str) for member in members):
        check_names(members)  # the registry's own messages (unknown, empty, repeated)
    names = tuple(member.name if isinstance(member, ProposalSource) else member for member in members)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"switch_source: members must be non-empty with distinct names, got {list(names)}")
    sources = tuple(member if isinstance(member, ProposalSource) else make_source(member, config)
                    for member in members)

    def init(obs, settings):
        members = (None,) * len(sources)
        if isinstance(settings, SwitchSettings):
            settings, members = settings.index, tuple(settings.members)
        index = jnp.int32(0) if settings is None else jnp.asarray(settings, jnp.int32)
        return SwitchState(index=index, states=tuple(source.init(for_source(source, obs), member)
                                                     for source, member in zip(sources, members)))

    def propose(obs, key, state: SwitchState):
        outs, states = zip(*(source.propose(for_source(source, obs), key, s) for source, s in zip(sources, state.states)))
        commands = [as_command(out) for out in outs]
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[state.index], *commands)
        return chosen, SwitchState(state.index, tuple(states))

    return ProposalSource(name="switch:" + ",".join(names), init=init, propose=propose,
                          privileged=any(source.privileged for source in sources))
