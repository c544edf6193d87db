"""What the simulator and the robot share: task stages, the task reference, method schedules and gains, timing.

Owns, once for every runtime (the MJX environment in `envs/`, the JAX sources in `proposals/`, the robot loop
and its services in `hardware/`), as MuJoCo Playground keeps its ALOHA constants in one module:

* `Stage`, the task stages every source proposes and every runtime commits;
* `INSERTION_DEPTH_M` and `TaskReference`, the frozen stage-goal geometry and speeds of the task reference
  (embedded by `envs.insertion.EnvConfig` and `hardware.loop.LoopSettings`, as both embed `ShieldConfig`);
* the policy rate and service latency of a proposal service (`POLICY_PERIOD_S`, `SERVICE_LATENCY_S`);
* the scripted methods' schedules and gains: the oracle script (`ORACLE_SCHEDULES`, `RECOVERY_CUE_FRACTION`)
  and the compliance regimes the materials need (`REGIMES`, `TASK_REGIMES`, `REGIME_SCHEDULES`, `MATERIAL_REGIME`),
  the EV charging gun's task reference (`EV_GUN_REFERENCE`, `TASK_REFERENCES` by task name), the nonsemantic shield (`NONSEMANTIC_SCHEDULE`), the energy-tank baseline
  (`ENERGY_TANK_*`), the nominal source's `COMPLIANT` and `STIFF` schedules;
* `SOURCE_IDS`, the one table of the integer ids a proposal carries (recorded in every trace, never trusted).

Schedules are `(mass, damping, stiffness)` triples of 6-tuples, axes (x, y, z, rx, ry, rz). This module imports
neither JAX nor NumPy, so the robot imports it too.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from types import MappingProxyType

from paco_jax.types import Schedule


class Stage(enum.IntEnum):
    """Task stages of a connector insertion, in the order a trial passes them."""

    APPROACH = 0  # to the hover point above the believed port
    ALIGN = 1  # down to just above the mouth
    INSERT = 2  # push along -z past the target depth
    DONE = 3  # hold the reference


INSERTION_DEPTH_M = 0.0045  # the paper's connector protocol: 4.5 mm below the mouth counts as inserted


@dataclasses.dataclass(frozen=True)
class TaskReference:
    """The task reference both runtimes move: stage goals above/into the committed port, and its speeds.

    Lengths in m, speeds in m/s (angular in rad/s). APPROACH goes to `hover_height_m` above the believed
    mouth, ALIGN to `mouth_gap_m` above it, INSERT to `push_depth_m` below the insertion depth; a goal counts
    as reached within `goal_tolerance_m`; success needs the lateral error at depth within `lateral_tolerance_m`.
    """

    hover_height_m: float = 0.004
    mouth_gap_m: float = 0.0005
    push_depth_m: float = 0.010
    approach_speed: float = 0.06
    align_speed: float = 0.01
    insert_speed: float = 0.008
    retreat_speed: float = 0.005
    angular_speed: float = 0.2
    goal_tolerance_m: float = 0.0002
    lateral_tolerance_m: float = 0.0005
    insertion_depth_m: float = INSERTION_DEPTH_M

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"TaskReference.{field.name} must be a finite number > 0, got {value!r}")

    def stage_speed(self, stage: int) -> float:
        """The reference's speed in a stage (m/s)."""
        return {Stage.APPROACH: self.approach_speed, Stage.ALIGN: self.align_speed}.get(stage, self.insert_speed)


# A proposal service (the paper's Table "Default runtime parameters": policy proposals at 50 Hz) and the
# latency the simulator and the robot's lock-step twin give its replies.
POLICY_PERIOD_S = 0.02
SERVICE_LATENCY_S = 0.01

_MASS = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1)

# The nominal scripted source's schedules: COMPLIANT is soft laterally, so a chamfer can steer the connector;
# STIFF is the stiffest the boxes allow, which jams on a misaligned chamfer.
COMPLIANT = Schedule(_MASS, (120.0, 120.0, 150.0, 5.0, 5.0, 5.0), (300.0, 300.0, 300.0, 5.0, 5.0, 5.0))
STIFF = Schedule(_MASS, (500.0, 500.0, 500.0, 50.0, 50.0, 50.0), (2000.0,) * 6)

# The oracle script (privileged: it reads the true target and material), per stage. APPROACH tracks
# (moderately stiff), ALIGN is COMPLIANT, INSERT is softer still laterally and in tilt so the chamfer steers the
# connector (the oracle replaces it with the regime the material needs, REGIME_SCHEDULES below), and a recovery
# cue is raised when the lateral contact force passes RECOVERY_CUE_FRACTION of the part's admissible force.
ORACLE_SCHEDULES = MappingProxyType({
    Stage.APPROACH: Schedule(_MASS, (200.0, 200.0, 200.0, 8.0, 8.0, 8.0), (800.0, 800.0, 800.0, 20.0, 20.0, 20.0)),
    Stage.ALIGN: COMPLIANT,
    Stage.INSERT: Schedule(_MASS, (100.0, 100.0, 150.0, 5.0, 5.0, 5.0), (150.0, 150.0, 400.0, 2.0, 2.0, 2.0)),
})
RECOVERY_CUE_FRACTION = 0.6

# The nonsemantic shielded controller: one task-agnostic schedule for every stage, no language, no cue.
NONSEMANTIC_SCHEDULE = Schedule(_MASS, (300.0, 300.0, 300.0, 10.0, 10.0, 10.0), (1500.0, 1500.0, 1500.0, 30.0, 30.0, 30.0))

# The energy-tank baseline (Califano et al. 2022): K_i = K_free,i / (1 + |F_i| / F_scale,i), M = M_0,
# D_i = max(2 zeta sqrt(K_i M_i), the damping box's floor).
ENERGY_TANK_FREE_STIFFNESS = (1500.0, 1500.0, 1200.0, 30.0, 30.0, 30.0)
ENERGY_TANK_FORCE_SCALE_N = (1.0, 1.0, 2.0, 0.05, 0.05, 0.05)  # stiffness halves at this contact force/torque
ENERGY_TANK_MASS = _MASS
ENERGY_TANK_DAMPING_RATIO = 0.9

# The compliance regimes a part's material needs (envs.scene.MATERIALS: rubber, plastic, metal), for the
# INSERT stage; APPROACH and ALIGN use ORACLE_SCHEDULES'. Soft: a fragile part (rubber) tolerates little
# force, and on a chamfer a stiff lateral spring turns into a large axial one (friction 0.8); medium: a press
# fit (plastic) needs some axial push but little viscous force; stiff: a tight press fit (metal) needs a
# stiff axial push. Calibrated in README "Material-conditioned compliance" (the material-by-schedule matrix).
REGIMES = ("soft", "medium", "stiff")  # the connector materials' regimes (the families' material matrix)
# "plug": the EV charging gun (envs.scene.EV_GUN_SCENE), a 1 kg nose in a press fit: soft laterally so the
# shroud's chamfer steers it, the stiffest axial spring the box allows: ~40 N to break the press fit in, 28 mm of travel.
TASK_REGIMES = REGIMES + ("plug",)
REGIME_SCHEDULES = MappingProxyType({
    "soft": Schedule(_MASS, (60.0, 60.0, 80.0, 5.0, 5.0, 5.0), (150.0, 150.0, 150.0, 2.0, 2.0, 2.0)),
    "medium": Schedule(_MASS, (150.0, 150.0, 60.0, 5.0, 5.0, 5.0), (1200.0, 1200.0, 500.0, 5.0, 5.0, 5.0)),
    "stiff": Schedule(_MASS, (400.0, 400.0, 500.0, 10.0, 10.0, 10.0), (2000.0, 2000.0, 1800.0, 20.0, 20.0, 20.0)),
    "plug": Schedule(_MASS, (150.0, 150.0, 300.0, 10.0, 10.0, 10.0), (300.0, 300.0, 2000.0, 10.0, 10.0, 10.0)),
})
MATERIAL_REGIME = (0, 1, 2, 3)  # the regime (index into TASK_REGIMES) each material needs, envs.scene.MATERIALS order

# The EV charging gun's task reference: the same stage goals around a deeper insertion (the pins 8 mm into
# their holes: 28 mm below the shroud's mouth), a faster push over the longer travel and a deeper push goal,
# so that the stiffest axial spring of the box (2000 N/m) pushes ~58 N where the nose breaks into its press fit
# (14 mm) and still ~30 N at full depth.
EV_GUN_REFERENCE = TaskReference(insert_speed=0.02, push_depth_m=0.015, insertion_depth_m=0.028)
TASK_REFERENCES = MappingProxyType({"connector": TaskReference(), "ev-gun": EV_GUN_REFERENCE})

# Every source's id, carried in its proposals and recorded in the trace (`Proposal.source_id`).
SOURCE_IDS = MappingProxyType({
    "nominal": 1,
    "oracle": 10,
    "nonsemantic": 11,
    "energy-tank": 12,
    "fixed-admittance": 20,
    "rule-admittance": 21,
    "passivity-observer": 22,
    "force-scheduling": 24,
    "paco-vla": 30,  # the learned vision-language proposal model
    "ideal-parse": 31,  # Table 2's stand-in for it: a perfect parse of the channels a mode leaves (privileged)
    "random": 40,  # Table 2's random proposal control
})
