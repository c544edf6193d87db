"""Shield configuration: the paper's default runtime parameters, validated in one place.

Owns `ShieldConfig` (a frozen, hashable dataclass of plain Python floats, so it stays static under `jit`)
and the integer codes the shield writes into its trace (`GovernorMode`, `GateReason`, `GovernorEvent`,
`CandidateKind`). It imports neither JAX nor NumPy, so the numpy port in `hardware/` shares it on the robot.

Defaults cite the paper's Table "Default runtime parameters" and App. Runtime Gate. Values the paper does
not give (impulse window, dwell times, recovery targets, state limits, envelope pads) are marked
"(ours)" and chosen for a 250 Hz connector-insertion port; every one can be overridden.

Axis order everywhere: (x, y, z, rx, ry, rz) in the tool frame, z the insertion axis; translations in m,
rotations in rad (small-angle rotation vector), forces in N, torques in N m.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import numbers
from typing import Tuple

NUM_AXES = 6
Axes = Tuple[float, float, float, float, float, float]


class GovernorMode(enum.IntEnum):
    """Force/torque governor state h_k, ordered by severity (a higher value wins)."""

    SAFE = 0
    SOFT = 1  # soft force/torque threshold: velocity scale 0.40
    IMPACT = 2  # impact rate threshold: velocity scale 0.30
    RETREAT = 3  # impulse threshold (a sustained jam): back off under recovery
    HOLD = 4  # stale or non-finite wrench: hold position
    STOP = 5  # hard threshold, invalid state/dt, or a hold that outlasts the command timeout: absorbing


class GovernorEvent(enum.IntFlag):
    """Bits of the governor's per-sample event mask (several can fire in one sample)."""

    NONE = 0
    SOFT_FORCE = 1
    SOFT_TORQUE = 2
    HARD_FORCE = 4
    HARD_TORQUE = 8
    FORCE_IMPULSE = 16
    TORQUE_IMPULSE = 32
    IMPACT = 64
    WRENCH_STALE = 128  # stale, future-dated or non-finite timestamp
    WRENCH_NONFINITE = 256
    STATE_INVALID = 512  # non-finite, stale, or outside the configured state limits
    DT_INVALID = 1024  # dt <= 0, non-finite, or longer than the stale-command limit
    HOLD_TIMEOUT = 2048  # held longer than the stale-command limit


class GateReason(enum.IntFlag):
    """Bits of the proposal gate's rejection mask (Alg. 1); zero means accepted."""

    NONE = 0
    MISSING = 1  # no proposal this sample (and, for the latch, no fresh cached one)
    NONFINITE = 2  # any non-finite schedule entry, target offset or timestamp
    STALE = 4  # older than the stale-proposal limit (0.30 s)
    TIMING = 8  # not causal (issued after received, or received in the future) or slower than the service timeout
    BINDING = 16  # binding not valid, out of range, a switch after the binding locked, or a target offset too large
    CONTEXT = 32  # context id differs from the task's, or stage out of range


class CandidateKind(enum.IntEnum):
    """Where the candidate schedule theta^0_k came from (recorded in the trace)."""

    FRESH = 0  # the proposal received this sample, accepted by the gate
    LATCHED = 1  # the cached accepted proposal, reused while still fresh: continuity, not a new forward
    RECOVERY = 2  # recovery map R(theta_{k-1}, z_k) after a gate rejection
    GOVERNOR = 3  # recovery map R(theta_{k-1}, z_k, h_k) for hold, retreat or stop


def _axes(value, name: str) -> Axes:
    """A scalar or 6 numbers -> a tuple of 6 floats (hashable, so the config stays static)."""
    if isinstance(value, numbers.Real):  # Python or NumPy scalar
        values = (float(value),) * NUM_AXES
    else:
        values = tuple(float(v) for v in value)
    if len(values) != NUM_AXES:
        raise ValueError(f"ShieldConfig.{name}: expected a scalar or {NUM_AXES} values, got {len(values)}")
    for axis, v in enumerate(values):
        if not math.isfinite(v):
            raise ValueError(f"ShieldConfig.{name}[{axis}] must be finite, got {v}")
    return values


def _is_int(value) -> bool:
    """An integer that is not a bool (True would otherwise pass as 1)."""
    return isinstance(value, int) and not isinstance(value, bool)


_AXIS_FIELDS = (
    "mass_min", "mass_max", "damping_min", "damping_max", "stiffness_min", "stiffness_max",
    "position_limit", "velocity_limit", "position_pad", "velocity_pad",
    "recovery_mass", "recovery_damping", "recovery_stiffness",
    "hold_mass", "hold_damping", "hold_stiffness",
)


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """Static shield parameters. Construct with keywords; every field is checked in `__post_init__`."""

    # Timing (Table "Default runtime parameters").
    control_rate_hz: float = 250.0
    service_timeout_s: float = 0.20  # VLA service timeout: issue-to-receive latency limit
    stale_proposal_s: float = 0.30
    stale_wrench_s: float = 0.05  # stale force/torque sample
    stale_command_s: float = 0.30  # stale compliance command: longest allowed dt and longest hold
    stale_state_s: float = 0.05  # (ours) pose/velocity estimate age limit, as for the F/T sample

    # Parameter boxes Theta_box, per axis (Table "Default runtime parameters").
    mass_min: Axes = 0.1
    mass_max: Axes = 10.0
    damping_min: Axes = 5.0
    damping_max: Axes = 500.0
    stiffness_min: Axes = 0.0
    stiffness_max: Axes = 2000.0
    d_margin: float = 2.0  # passivity margin, Eq. 3

    # Energy tank (Alg. 3, Eq. 4).
    tank_min: float = 0.5
    tank_max: float = 20.0
    tank_initial: float = 10.0
    alpha: float = 1.2

    # Switching-state envelopes (A3): x_bar = |x| + position_pad, v_bar = |v| + velocity_pad (ours); a
    # state beyond position_limit / velocity_limit is out of range and stops the governor (ours).
    position_limit: Axes = (0.10, 0.10, 0.10, 0.5, 0.5, 0.5)
    velocity_limit: Axes = (1.0, 1.0, 1.0, 3.0, 3.0, 3.0)
    position_pad: Axes = (1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2)
    velocity_pad: Axes = (1e-2, 1e-2, 1e-2, 5e-2, 5e-2, 5e-2)

    # Force/torque governor (App. Runtime Gate). Lateral force = |(Fx, Fy)|, torque = |(Tx, Ty, Tz)|.
    soft_lateral_force_n: float = 15.0
    hard_lateral_force_n: float = 25.0
    soft_torque_nm: float = 1.0
    hard_torque_nm: float = 2.0
    lateral_impulse_ns: float = 6.0
    torque_impulse_nms: float = 1.2
    impact_rate_n_per_s: float = 6000.0
    impulse_window_s: float = 1.0  # (ours) time constant of the leaky impulse integral
    soft_velocity_scale: float = 0.40
    impact_velocity_scale: float = 0.30
    retreat_velocity_scale: float = 0.30  # (ours) back off as slowly as after an impact
    soft_dwell_s: float = 0.10  # (ours) how long a mode is held after its last triggering sample
    impact_dwell_s: float = 0.10  # (ours)
    retreat_dwell_s: float = 0.20  # (ours)

    # Recovery map R (Sec. Guarded Execution), ours: targets approached at a rate per sample; R never
    # raises mass or stiffness and never lowers damping, so it injects no active storage.
    recovery_mass: Axes = 1.0
    recovery_damping: Axes = 150.0
    recovery_stiffness: Axes = (300.0, 300.0, 300.0, 10.0, 10.0, 10.0)
    recovery_rate: float = 0.25  # fraction of the way to the target per sample after a gate rejection
    hold_mass: Axes = 1.0
    hold_damping: Axes = 300.0
    hold_stiffness: Axes = (100.0, 100.0, 100.0, 5.0, 5.0, 5.0)
    hold_rate: float = 1.0  # governor interventions reach the hold schedule at once

    # Task context (ours): number of task stages, the first stage at which the binding is locked, and the
    # largest target correction (per axis) a proposal may bind: a bigger one is not a plausible view of the
    # nominal layout, and the gate rejects it as an invalid binding.
    num_stages: int = 4
    binding_lock_stage: int = 1
    max_target_offset_m: float = 0.01

    # Pipeline switches for the ablations of Table 1 (all on is PaCo + Proj.).
    enable_gate: bool = True
    enable_box: bool = True
    enable_margin: bool = True
    enable_tank: bool = True  # False: beta = 1, E still booked (credit, then - alpha A), unclamped
    # False removes the tank entirely: beta = 1 and E_k = E_{k-1} (no credit, no charge booked), so E never
    # leaves its bounds but a switch's active storage goes unpaid (Eq. 7). Needs enable_tank=False.
    enable_tank_accounting: bool = True

    def __post_init__(self):
        for name in _AXIS_FIELDS:
            object.__setattr__(self, name, _axes(getattr(self, name), name))
        self._validate()

    @property
    def dt_s(self) -> float:
        """Nominal control period in seconds."""
        return 1.0 / self.control_rate_hz

    def replace(self, **changes) -> "ShieldConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def _validate(self):
        def fail(name, limit, value):
            raise ValueError(f"ShieldConfig.{name} must be {limit}, got {value}")

        scalar_fields = [f.name for f in dataclasses.fields(self) if f.name not in _AXIS_FIELDS]
        for name in scalar_fields:
            value = getattr(self, name)
            if isinstance(value, numbers.Real) and not math.isfinite(value):
                fail(name, "finite", value)
        for name in ("control_rate_hz", "service_timeout_s", "stale_proposal_s", "stale_wrench_s", "max_target_offset_m",
                     "stale_command_s", "stale_state_s", "impulse_window_s", "lateral_impulse_ns",
                     "torque_impulse_nms", "impact_rate_n_per_s", "soft_lateral_force_n", "soft_torque_nm"):
            if not getattr(self, name) > 0:
                fail(name, "> 0", getattr(self, name))
        for name in ("soft_dwell_s", "impact_dwell_s", "retreat_dwell_s"):
            if not getattr(self, name) >= 0:
                fail(name, ">= 0", getattr(self, name))
        if self.stale_command_s < self.dt_s:
            fail("stale_command_s", f">= the control period {self.dt_s}", self.stale_command_s)
        if not self.d_margin >= 0:
            fail("d_margin", ">= 0", self.d_margin)
        for axis in range(NUM_AXES):
            for low, high, positive in (("mass_min", "mass_max", True), ("damping_min", "damping_max", True),
                                        ("stiffness_min", "stiffness_max", False)):
                lo, hi = getattr(self, low)[axis], getattr(self, high)[axis]
                if positive and not lo > 0:
                    fail(f"{low}[{axis}]", "> 0 (A2: positive mass and damping boxes)", lo)
                if not positive and not lo >= 0:
                    fail(f"{low}[{axis}]", ">= 0 (A2: nonnegative stiffness box)", lo)
                if not hi >= lo:
                    fail(f"{high}[{axis}]", f">= {low}[{axis}] = {lo}", hi)
            if not self.damping_min[axis] >= self.d_margin:
                fail(f"damping_min[{axis}]", f">= d_margin = {self.d_margin} (A2: margin feasibility)",
                     self.damping_min[axis])
            for name in ("position_limit", "velocity_limit"):
                if not getattr(self, name)[axis] > 0:
                    fail(f"{name}[{axis}]", "> 0", getattr(self, name)[axis])
            for name in ("position_pad", "velocity_pad"):
                if not getattr(self, name)[axis] >= 0:
                    fail(f"{name}[{axis}]", ">= 0", getattr(self, name)[axis])
            for prefix in ("recovery", "hold"):
                for quantity, low, high in (("mass", "mass_min", "mass_max"), ("damping", "damping_min", "damping_max"),
                                            ("stiffness", "stiffness_min", "stiffness_max")):
                    name = f"{prefix}_{quantity}"
                    value = getattr(self, name)[axis]
                    lo, hi = getattr(self, low)[axis], getattr(self, high)[axis]
                    if not lo <= value <= hi:
                        fail(f"{name}[{axis}]", f"inside the box [{lo}, {hi}]", value)
        if not self.tank_min >= 0:
            fail("tank_min", ">= 0", self.tank_min)
        if not self.tank_max > self.tank_min:
            fail("tank_max", f"> tank_min = {self.tank_min}", self.tank_max)
        if not self.tank_min <= self.tank_initial <= self.tank_max:
            fail("tank_initial", f"inside the tank [{self.tank_min}, {self.tank_max}]", self.tank_initial)
        if not self.alpha >= 1:
            fail("alpha", ">= 1 (Alg. 3 tank charge factor)", self.alpha)
        if not self.hard_lateral_force_n >= self.soft_lateral_force_n:
            fail("hard_lateral_force_n", f">= soft_lateral_force_n = {self.soft_lateral_force_n}",
                 self.hard_lateral_force_n)
        if not self.hard_torque_nm >= self.soft_torque_nm:
            fail("hard_torque_nm", f">= soft_torque_nm = {self.soft_torque_nm}", self.hard_torque_nm)
        for name in ("soft_velocity_scale", "impact_velocity_scale", "retreat_velocity_scale"):
            if not 0 <= getattr(self, name) <= 1:
                fail(name, "in [0, 1]", getattr(self, name))
        for name in ("recovery_rate", "hold_rate"):
            if not 0 < getattr(self, name) <= 1:
                fail(name, "in (0, 1]", getattr(self, name))
        if not (_is_int(self.num_stages) and self.num_stages >= 1):
            fail("num_stages", "an integer >= 1", self.num_stages)
        if not (_is_int(self.binding_lock_stage) and 0 <= self.binding_lock_stage <= self.num_stages):
            fail("binding_lock_stage", f"an integer in [0, num_stages = {self.num_stages}]", self.binding_lock_stage)
        for name in ("enable_gate", "enable_box", "enable_margin", "enable_tank", "enable_tank_accounting"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "a bool", getattr(self, name))
        if self.enable_tank and not self.enable_tank_accounting:
            fail("enable_tank_accounting", "True while enable_tank is True (a tank that scales by beta books its "
                 "energy)", self.enable_tank_accounting)


DEFAULT_CONFIG = ShieldConfig()
