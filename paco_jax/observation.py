"""What a proposal source sees: the sensed observation, and the task's privileged truth kept apart from it.

Owns `Observation` (what a robot can sense and what the workcell nominally knows, at one control sample) and
`TaskTruth` (the task's truth: which port the instruction means, the part's material and admissible force,
where the ports really are). The simulator (`envs/`) fills them with JAX arrays, the robot loop
(`hardware/loop.py`) with numpy values; both are plain NamedTuples, so this module imports neither JAX nor
NumPy.

The split is enforced by the runners, not by convention: `Observation.truth` is None for every source that is
not declared an oracle (`envs.interface.ProposalSource.privileged`, `hardware.sources.Method.privileged`), so
a non-oracle source that reads it fails when it is traced or called. A learned model, a classical controller,
a counterfactual control: all of them see only the sensed fields.

Shapes for one sample; P is the number of port slots of the workcell's nominal layout. The camera and
language fields default to None (a runtime without them); the simulator fills them in its semantic tasks,
the robot's vision client (`hardware.vision_client`) fills `frames` with the views a proposal is about.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

from paco_jax.types import Schedule

Array = Any  # a jax.Array, a numpy.ndarray or a Python scalar


class TaskTruth(NamedTuple):
    """The task's privileged truth (only oracle sources receive it)."""

    target_port: Array  # int32: the port the instruction names, as an index into the layout
    material: Array  # int32: the part's material (index into envs.scene.MATERIALS)
    force_limit_n: Array  # the part's admissible lateral force (N)
    port_positions: Array  # (P, 3) true mouth positions now (the fixture may have moved)
    fixture_shift: Array = None  # (3,) how far the fixture has moved since the start (zeros where it has not)
    instruction_valid: Array = None  # bool: the instruction names something present and consistent


class Observation(NamedTuple):
    """What a proposal source sees at one control sample (robot-sensable, plus the workcell's nominal data)."""

    time_s: Array  # the runtime clock now
    dt_s: Array  # the control period
    wrench: Array  # (6,) measured contact wrench at the TCP, task axes (Fx, Fy, Fz, Tx, Ty, Tz)
    wrench_stamp_s: Array  # when that wrench was sampled
    pose: Array  # (6,) TCP pose: position (m) and small-angle rotation (rad), task frame
    reference: Array  # (6,) the task reference the admittance port moves around
    port_position: Array  # (6,) the admittance port's compliant offset x (Eq. 1)
    port_velocity: Array  # (6,) its velocity v
    theta: Schedule  # the schedule applied over the interval ending now
    stage: Array  # int32 committed task stage
    binding: Array  # int32 committed binding (-1: none yet)
    goal_reached: Array  # bool: the reference is at the committed stage's goal
    depth_estimate: Array  # m below the believed mouth of the committed (or the program's) port
    governor_mode: Array  # int32 GovernorMode
    tank_energy: Array  # J, the shield's tank
    believed_ports: Array  # (P, 3) the workcell's nominal layout: where the robot believes the ports are
    port_present: Array  # (P,) bool: which slots of that layout hold a port
    program_target: Array  # int32: the workcell program's fixed target port, -1 where only the instruction says
    context_id: Array  # int32: the task context a proposal must match
    truth: Optional[TaskTruth] = None  # only for sources declared as oracles
    # What the cameras saw and what the instruction says (None where a runtime has no camera / no language):
    frames: Any = None  # the simulator's `envs.camera` frames, or on the robot role -> hardware.cameras.RGBDFrame
    frames_time_s: Array = float("nan")  # capture time of the oldest view in `frames`
    instruction_tokens: Any = None  # (L,) int32 word ids of the instruction (envs.language.tokenize)
    instruction_embedding: Any = None  # (E,) float32 frozen sentence embedding of the instruction text
    loop_time_s: Array = float("nan")  # the robot's vision client: the loop time of the sample that asked
