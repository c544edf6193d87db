"""The registry of proposal sources a proposal server can load, by name.

Owns `SourceEntry` (a name, whether the source is an oracle that may receive the task's truth, the
`hardware.sources.METHODS` name it serves by default, whether it takes a checkpoint, and its loader),
`ServedSource` (what a loader returns: one `propose_batch(requests) -> replies` call for a list of
`hardware.wire.ObservationRequest`), `per_request` (wraps a plain `service(Observation) -> dict` of
`hardware.sources` as a batch call that loops), `register_source`, `load_source`, `source_for_method` and the
built-in entries, one per method of `hardware.sources.METHODS`, each the method's own service built by its
`make_service(config)` and an oracle exactly when the method is `privileged`:

* ``oracle``: `hardware.sources.oracle_service`, the oracle script. It reads the task's truth (the
  instructed port, the part's force limit), so it is an oracle (method ``oracle`` of Table 4).
* ``nonsemantic``: `hardware.sources.nonsemantic_service`; geometry only, not an oracle.
* ``energy-tank``: `hardware.sources.energy_tank_service(config)`, the classical baseline's desired impedance
  for the workcell program's port; not an oracle.

A loader gets the server's `ShieldConfig` (`load_source(name, checkpoint, config=...)`): the server has no
loop of its own, so `paco serve proposal` passes the paper's defaults explicitly, the config
`paco robot run`'s loop runs with (`hardware.loop.LoopSettings().shield`).

A learned model plugs in by calling `register_source(SourceEntry("paco-vla", oracle=False, method=...,
takes_checkpoint=True, load=...))` from its own module (the server's `--plugin MODULE` imports it), with a
`load(checkpoint, config)` that returns a `ServedSource(batched=True, propose_batch=...)`: the server then
calls it once per gathered batch. It must not import the server, and the server imports no model code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Dict, Mapping, Optional, Sequence

from hardware.sources import METHODS, Method
from hardware.wire import ObservationRequest
from paco_jax.config import ShieldConfig
from paco_jax.observation import Observation


@dataclasses.dataclass(frozen=True)
class ServedSource:
    """A loaded source. `propose_batch` answers a list of requests with a list of replies in the same order
    (each a dict as `hardware.sources.proposal_from_reply` reads it); `batched` says one call really
    processes the batch together (a model on an accelerator), so gathering requests pays."""

    name: str
    oracle: bool
    propose_batch: Callable[[Sequence[ObservationRequest]], Sequence[Mapping]]
    batched: bool = False
    description: str = ""


@dataclasses.dataclass(frozen=True)
class SourceEntry:
    name: str
    oracle: bool  # may receive the task's truth (`Observation.truth`: target port, material, force limit)
    method: str  # the `hardware.sources.METHODS` name whose proposals it serves by default
    load: Callable[[Optional[Path], ShieldConfig], ServedSource]
    takes_checkpoint: bool = False
    description: str = ""


def per_request(name: str, oracle: bool, service: Callable[[Observation], Mapping], description: str = ""):
    """A `ServedSource` that calls a plain `service(Observation)` once per request of a batch. A source that is
    not an oracle is called with `truth=None` whatever the request holds (the wire already refuses it)."""

    def propose_batch(requests: Sequence[ObservationRequest]) -> list:
        return [service(request.observation if oracle else request.observation._replace(truth=None))
                for request in requests]

    return ServedSource(name=name, oracle=oracle, propose_batch=propose_batch, batched=False, description=description)


SOURCES: Dict[str, SourceEntry] = {}


def register_source(entry: SourceEntry, *, replace: bool = False) -> None:
    if not isinstance(entry, SourceEntry):
        raise TypeError(f"register_source takes a SourceEntry, got {type(entry).__name__}")
    if entry.name in SOURCES and not replace:
        raise ValueError(f"a proposal source named {entry.name!r} is registered already")
    SOURCES[entry.name] = entry


def source_names() -> list:
    return sorted(SOURCES)


def load_source(name: str, checkpoint: Optional[Path] = None, *, config: ShieldConfig) -> ServedSource:
    """The source `name`, loaded for the shield `config` (with `checkpoint` if it takes one). Raises
    ValueError naming the choices."""
    entry = SOURCES.get(name)
    if entry is None:
        raise ValueError(f"unknown proposal source {name!r}; registered: {', '.join(source_names())}")
    if checkpoint is not None and not entry.takes_checkpoint:
        raise ValueError(f"proposal source {name!r} takes no checkpoint (it is a script), got {checkpoint}")
    if checkpoint is None and entry.takes_checkpoint:
        raise ValueError(f"proposal source {name!r} needs --checkpoint PATH")
    served = entry.load(checkpoint, config)
    if served.oracle != entry.oracle or served.name != name:
        raise ValueError(f"proposal source {name!r}: its loader returned {served.name!r} with oracle={served.oracle}, "
                         f"the registry says oracle={entry.oracle}")
    return served


def source_for_method(method_name: str) -> str:
    """The registered source that serves a `hardware.sources.METHODS` name by default."""
    names = [entry.name for entry in SOURCES.values() if entry.method == method_name]
    if not names:
        raise ValueError(f"no proposal source serves method {method_name!r}; registered: "
                         + ", ".join(f"{e.name} (method {e.method})" for e in SOURCES.values()))
    return names[0]


def method_entry(spec: Method, description: str) -> SourceEntry:
    """The entry that serves a method's own service, named as the method, an oracle iff it is privileged."""
    def load(_checkpoint, config: ShieldConfig) -> ServedSource:
        return per_request(spec.name, spec.privileged, spec.make_service(config), description)

    return SourceEntry(name=spec.name, oracle=spec.privileged, method=spec.name, load=load, description=description)


BUILT_IN = {
    "oracle": "the oracle script: the instructed port, stage schedules scaled for the part's material (privileged)",
    "nonsemantic": "one task-agnostic schedule, the believed port nearest the TCP",
    "energy-tank": "the energy-tank baseline's force-scheduled desired impedance for the workcell's port",
}
for _name, _description in BUILT_IN.items():
    register_source(method_entry(METHODS[_name], _description))
