"""The robot-side contracts: what a sensor, a robot and a clock look like to the 250 Hz loop.

Owns the sample types (`WrenchSample`, `PoseSample`), the outcome of a robot command (`CommandStatus`,
`CommandOutcome`) and the two device protocols (`ForceTorqueSensor`, `Robot`). The real drivers
(`hardware.kwr75b`, `hardware.aubo`) and the digital twin (`hardware.twin`) implement them, so the loop,
the recorder and the calibration never know which one they talk to.

Conventions, shared with `paco_jax.config`:

* Wrench (Fx, Fy, Fz, Tx, Ty, Tz) in N and N m, in the sensor (tool) frame, acting on the tool.
* Pose (x, y, z, rx, ry, rz): position in m and orientation as a rotation vector in rad, TCP in the robot
  base frame (the AUBO SDK's own pose convention is converted at the driver).
* Every sample carries `stamp_s`, the time it was taken on the loop's clock (`Clock.now`). A clock is any
  zero-argument callable returning seconds: `time.monotonic` on the robot, the twin's simulated time when it
  runs faster than real time.

No JAX here, no I/O.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Callable, Optional, Protocol, runtime_checkable

import numpy as np

Clock = Callable[[], float]


@dataclasses.dataclass(frozen=True)
class WrenchSample:
    """One force/torque reading, already converted to N and N m (bias not removed unless stated)."""

    wrench: np.ndarray  # (6,) float64
    stamp_s: float  # loop-clock time the frame was received
    sequence: int  # running count of good frames, to detect drops


@dataclasses.dataclass(frozen=True)
class PoseSample:
    """The TCP pose (and, where the robot reports it, the TCP velocity)."""

    pose: np.ndarray  # (6,) x, y, z [m], rotation vector [rad]
    velocity: np.ndarray  # (6,) m/s, rad/s (zeros where the robot does not report it)
    stamp_s: float


class CommandStatus(enum.IntEnum):
    """What the loop must do after a robot command. Ordered by severity: a higher value wins."""

    OK = 0  # accepted
    RETRY = 1  # transient (queue full, busy): skip this sample, send the next one; never block
    HOLD = 2  # not applied and not safe to push (IK failure, not in servo mode): hold the last target
    STOP = 3  # safety mode, protective stop, lost connection, repeated failures: leave servo and stop


@dataclasses.dataclass(frozen=True)
class CommandOutcome:
    status: CommandStatus
    code: int = 0  # the device's own return code (0 on success)
    message: str = ""


@runtime_checkable
class ForceTorqueSensor(Protocol):
    """A six-axis F/T sensor streaming in the background; `latest` never blocks."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def latest(self) -> Optional[WrenchSample]:
        """The newest good sample, or None before the first one."""
        ...

    def counters(self) -> dict:
        """Frame statistics: at least `frames`, `corrupt`, `resyncs`, `dropped`."""
        ...


@runtime_checkable
class Robot(Protocol):
    """An arm commanded in Cartesian servo mode at the loop rate."""

    def connect(self) -> None: ...

    def enter_servo(self) -> CommandOutcome: ...

    def leave_servo(self) -> CommandOutcome: ...

    def tcp_pose(self) -> Optional[PoseSample]:
        """The latest TCP pose, or None if it could not be read (the loop then holds)."""
        ...

    def servo_cartesian(self, pose: np.ndarray) -> CommandOutcome:
        """Send one Cartesian servo target; must return within a fraction of a control period."""
        ...

    def stop(self) -> CommandOutcome:
        """Stop the arm now (stopMove), whatever state it is in."""
        ...

    def close(self) -> None: ...


def finite_vector(value, size: int) -> bool:
    """True if `value` is a finite float vector of `size` entries (the loop's admission test for any input)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return array.shape == (size,) and bool(np.all(np.isfinite(array)))
