"""paco_jax: the PaCo-VLA passivity shield and admittance port as pure JAX functions.

Owns the shield (gate, governor, recovery, projection, energy tank, `shield_step`), the admittance port
(Eq. 1 and the residual of Eq. 6), their configuration and their data types. Imports nothing from the
other project folders and does no I/O. `paco_jax.config` and `paco_jax.types` import no JAX, so the numpy
port in `hardware/` shares them; the JAX modules load on first use of a name below.
"""

import importlib

_LAZY = {
    "ShieldConfig": "config", "DEFAULT_CONFIG": "config", "GovernorMode": "config", "GovernorEvent": "config",
    "GateReason": "config", "CandidateKind": "config",
    "Schedule": "types", "Proposal": "types", "ShieldInput": "types", "ShieldState": "types", "Trace": "types",
    "AdmittanceResult": "types",
    "shield_init": "shield", "shield_step": "shield", "missing_proposal": "shield", "gate": "shield",
    "governor_step": "shield", "recovery": "shield", "project": "shield", "tank_update": "shield",
    "margin": "shield", "active_storage": "shield", "storage": "shield",
    "admittance_step": "admittance",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"paco_jax.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'paco_jax' has no attribute {name!r}")
