"""Multi-host readiness on one machine: two CPU processes joined by `maybe_initialize_distributed` (the
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID variables the README documents) run one sharded
batch over their 2 x 2 devices, and the outcomes equal a single-process run's."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from envs.sharding import maybe_initialize_distributed

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "multiprocess_rollout.py"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _env(extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM_", "OMPI_"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **extra)
    return env


@pytest.mark.slow
def test_two_processes_give_the_single_process_outcomes(tmp_path):
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, str(SCRIPT), str(tmp_path / f"multi{i}.npz")],
                              env=_env(dict(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                                            JAX_PROCESS_ID=str(i),
                                            XLA_FLAGS="--xla_force_host_platform_device_count=2")),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    single = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "single.npz")], env=_env({}),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    assert single.returncode == 0, single.stdout
    multi, alone = np.load(tmp_path / "multi0.npz"), np.load(tmp_path / "single.npz")
    assert int(multi["processes"]) == 2 and int(multi["devices"]) == 4 and bool(multi["distributed"])
    assert int(alone["processes"]) == 1 and not bool(alone["distributed"])
    for field in ("success", "failure", "steps", "passivity_violations", "contract_violations", "governor_events"):
        np.testing.assert_array_equal(multi[field], alone[field], err_msg=field)
    for field in ("depth", "lateral_error", "peak_lateral_force"):
        np.testing.assert_allclose(multi[field], alone[field], rtol=1e-5, err_msg=field)


def test_distributed_variables_are_checked_before_anything_starts():
    assert maybe_initialize_distributed({}) is False
    assert maybe_initialize_distributed({"SLURM_NTASKS": "1"}) is False
    assert maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "1",
                                         "JAX_PROCESS_ID": "0"}) is False
    with pytest.raises(ValueError, match="set together"):
        maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"})
    with pytest.raises(ValueError, match="JAX_PROCESS_ID must be in"):
        maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2",
                                      "JAX_PROCESS_ID": "2"})
    with pytest.raises(ValueError, match="must be integers"):
        maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two",
                                      "JAX_PROCESS_ID": "0"})
