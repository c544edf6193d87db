"""The robot side imports no JAX: every `hardware` module (and the twin's C MuJoCo path) in a fresh interpreter."""

from __future__ import annotations

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = """
import sys
import hardware.shield_np, hardware.admittance_np
import hardware.kwr75b, hardware.ft_emulator, hardware.calibration
import hardware.aubo, hardware.aubo_emulator
import hardware.recorder, hardware.report, hardware.trial_audit
import hardware.twin, hardware.sources, hardware.loop, hardware.robot_runs
from paco_jax.config import ShieldConfig
config = ShieldConfig()
state = hardware.shield_np.shield_init(config)
proposal = hardware.shield_np.missing_proposal()
import numpy as np
from paco_jax.audit import AuditSample, audit_sample  # the one auditor, in numpy on the robot
zero = np.zeros(6)
audit_sample(config, AuditSample(state.theta, state.theta, state.tank_energy, state.tank_energy, 1.0, config.dt_s,
                                 zero, zero, zero, zero, zero, False, True, True))
hardware.twin.Twin().step(4)  # the twin's C MuJoCo path imports no JAX either
print(sorted(name for name in sys.modules if name == "jax" or name.startswith(("jax.", "jaxlib"))))
"""


def test_hardware_modules_import_no_jax():
    result = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", f"JAX modules pulled in: {result.stdout.strip()}"
