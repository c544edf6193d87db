"""paco_jax: the PaCo-VLA passivity shield and admittance port as pure JAX functions.

Owns the shield (gate, governor, recovery, projection, energy tank, `shield_step`), the admittance port
(Eq. 1) and its energy functions (`energy`: Eq. 3, 4, 6), the unshielded runtime of the baselines (`direct`),
and what the simulator and the robot share without JAX: the configuration (`config`), the data types
(`types`), the constants of the methods and the task reference (`constants`), the observation a source sees
(`observation`) and the reporting of results (`reporting`: statistics and table files, the one module here
that writes files). Imports nothing from the other project folders. The JAX modules load on first use of a
name below.
"""

import importlib

_LAZY = {
    "ShieldConfig": "config", "DEFAULT_CONFIG": "config", "GovernorMode": "config", "GovernorEvent": "config",
    "GateReason": "config", "CandidateKind": "config",
    "Schedule": "types", "Proposal": "types", "ShieldInput": "types", "ShieldState": "types", "Trace": "types",
    "AdmittanceResult": "types",
    "shield_init": "shield", "shield_step": "shield", "missing_proposal": "shield", "gate": "shield",
    "governor_step": "shield", "recovery": "shield", "project": "shield", "tank_update": "shield",
    "margin": "energy", "active_storage": "energy", "storage": "energy", "damping_credit": "energy",
    "clip_to_box": "energy", "fixed_parameter_residual": "energy",
    "admittance_step": "admittance",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"paco_jax.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'paco_jax' has no attribute {name!r}")
