"""The provenance of the simulator's tables: the device and JAX version a number was computed with.

Owns `device_description` and `provenance` (seed, git revision, device, jax version, and unless a table
must come out byte for byte the same from a resumed run, the command and the UTC time). The table type,
its files and the statistics are `paco_jax.reporting`, shared with the robot's Table 4.
"""

from __future__ import annotations

import datetime
import sys
from pathlib import Path

from paco_jax.reporting import git_revision


def device_description() -> str:
    """'cpu: cpu x2', 'gpu: NVIDIA H100 80GB HBM3 x1': the backend, the first device's kind, the count."""
    import jax

    device = jax.devices()[0]
    return f"{jax.default_backend()}: {getattr(device, 'device_kind', str(device))} x{jax.device_count()}"


def provenance(seed: int, *, git: str | None = None, command: bool = True, wall_clock: bool = True,
               **extra) -> dict[str, str]:
    """Seed, git revision (`git` overrides the checkout's), device, jax version, and `extra`.

    `command` adds the command line and `wall_clock` the UTC time; a table that must come out byte for
    byte the same from a resumed run leaves both out (its settings, in `extra`, say what the command did).
    """
    import jax

    info = {"seed": str(seed), "git": git_revision() if git is None else git, "device": device_description(),
            "jax": jax.__version__}
    if command:
        info["command"] = " ".join([Path(sys.argv[0]).name] + sys.argv[1:])
    if wall_clock:
        info["utc"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    info.update({key: str(value) for key, value in extra.items()})
    return info


