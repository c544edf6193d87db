"""Proposal sources behind one interface, selected by name.

Owns the registry: `SOURCES` (name -> factory returning an `envs.insertion.ProposalSource`), `make_source`,
`source_names`, `TABLE1_CONTROLLERS` (Table 1 bottom, in the paper's order, with PaCo last) and their row
labels `DISPLAY_NAMES`, and `switch_source` / `switch_state`: one source that runs, per instance, the
controller its state names, so a whole matched sweep over controllers is one compiled batch.

Every source has the signature `propose(observation, key, source_state) -> (proposal or Command, state)`
and is jit/vmap-able JAX. The PaCo path and the nonsemantic shield send `Proposal`s through the full shield;
the classical baselines send DIRECT `Command`s (as published, under the same thresholds as a monitor).
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.insertion import ProposalSource, as_command


def _factory(module: str, function: str):
    def make(**kwargs) -> ProposalSource:
        return getattr(importlib.import_module(module), function)(**kwargs)
    make.__qualname__ = f"{module}.{function}"
    return make


SOURCES = {
    "fixed-admittance": _factory("proposals.fixed_admittance", "fixed_admittance"),
    "rule-admittance": _factory("proposals.rule_admittance", "rule_admittance"),
    "passivity-observer": _factory("proposals.passivity_observer", "passivity_observer"),
    "energy-tank": _factory("proposals.energy_tank", "energy_tank_source"),
    "force-scheduling": _factory("proposals.force_scheduling", "force_scheduling"),
    "nonsemantic": _factory("proposals.paco", "nonsemantic_source"),
    "paco": _factory("proposals.paco", "paco_source"),
    "nominal": _factory("envs.nominal", "nominal_source"),
    "missing": _factory("envs.nominal", "missing_source"),
}

TABLE1_CONTROLLERS = ("fixed-admittance", "rule-admittance", "passivity-observer", "energy-tank", "force-scheduling",
                      "nonsemantic", "paco")
DISPLAY_NAMES = {
    "fixed-admittance": "Fixed adm. (Hogan 1985)",
    "rule-admittance": "Rule admittance (Hogan 1985)",
    "passivity-observer": "Passivity observer (Hannaford 2002)",
    "energy-tank": "Energy tank (Califano 2022)",
    "force-scheduling": "Force scheduling (Raibert 1981)",
    "nonsemantic": "Nonsemantic shield",
    "paco": "PaCo proposals",
    "nominal": "Scripted nominal",
    "missing": "No proposals",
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


def make_source(name: str, **kwargs) -> ProposalSource:
    return SOURCES[check_names([name])[0]](**kwargs)


class SwitchState(NamedTuple):
    index: jax.Array  # int32: which of the switch's sources drives this instance
    states: tuple  # every source's own state


def switch_source(names) -> ProposalSource:
    """One source over `names`: each instance is driven by `names[state.index]`.

    Every source proposes every sample from the same observation and key (the others' replies are dropped),
    so the chosen one behaves exactly as it does alone; the cost is small next to the physics.
    """
    names = check_names(names)
    sources = tuple(make_source(name) for name in names)

    def init(params):
        return SwitchState(index=jnp.int32(0), states=tuple(source.init(params) for source in sources))

    def propose(obs, key, state: SwitchState):
        outs, states = zip(*(source.propose(obs, key, s) for source, s in zip(sources, state.states)))
        commands = [as_command(out) for out in outs]
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[state.index], *commands)
        return chosen, SwitchState(state.index, tuple(states))

    return ProposalSource(name="switch:" + ",".join(names), init=init, propose=propose)


def switch_state(switch: ProposalSource, params, index) -> SwitchState:
    """The switch's state for one instance driven by source number `index` (vmap it over a batch)."""
    return switch.init(params)._replace(index=jnp.asarray(index, jnp.int32))
