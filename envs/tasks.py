"""Per-instance task parameters and the initial-state distribution (easy, medium, hard).

Owns `TaskParams` (one insertion instance: port geometry and layout, material, target, the start pose, the
error of the believed port position, the sensor bias, a scheduled fixture displacement), `DIFFICULTIES`
and `sample_task`, a pure function of a key that `vmap` turns into a batch. `nominal_task` builds one
instance by hand for tests and examples. Every field is an array, so a batch is a `TaskParams` with a
leading axis and slices with `jax.tree.map`.

Difficulty levels follow App. Simulation Visual Validation in spirit: the start pose's lateral, angular
and height perturbations and the error of the believed port position grow from easy to hard; the numbers
are ours, chosen against an 8 mm connector with a 0.4-0.8 mm lead-in chamfer and 0.3-0.6 mm clearance,
whose capture range (chamfer + half the clearance) is 0.55-1.1 mm: hard belief errors reach past it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import CONNECTOR_MATERIALS, MATERIALS, PORT_COLOURS, SceneConfig
from paco_jax.constants import INSERTION_DEPTH_M

PLASTIC = 1  # envs.scene.MATERIALS: the default part of a plain insertion


class TaskParams(NamedTuple):
    """One instance. P = `SceneConfig.num_ports`; lengths in m, angles in rad, times in s."""

    hole_half: jax.Array  # (P, 2) half widths of each hole (peg half width + clearance / 2, or a shape)
    hole_depth: jax.Array  # (P,)
    chamfer: jax.Array  # (P,) lead-in chamfer size (ignored by an unchamfered scene)
    port_pos: jax.Array  # (P, 3) mouth centre of each port at the start
    port_rgba: jax.Array  # (P, 4)
    material: jax.Array  # int32 index into `envs.scene.MATERIALS`
    target_port: jax.Array  # int32: the port the instruction names (privileged truth)
    program_target: jax.Array  # int32: the workcell program's fixed target (a one-port cell), -1 where only the
    #                            instruction tells which port (sensed: what the workcell nominally knows)
    context_id: jax.Array  # int32: the task context proposals must match
    insertion_depth: jax.Array  # depth that counts as inserted
    start_offset: jax.Array  # (6,) start tip pose relative to `home`
    home: jax.Array  # (3,) the mouth-height point the trial starts above (the believed target of a one-port
    #                  cell; the middle of the layout in the semantic families, so the start tells nothing)
    belief_error: jax.Array  # (P, 3) believed port position minus true position (what the reference aims at)
    sensor_bias: jax.Array  # (6,) constant F/T bias, removed by calibration only if the caller does
    shift_time_s: jax.Array  # when the fixture starts to move (inf: never)
    shift: jax.Array  # (3,) fixture displacement, applied over `SHIFT_DURATION_S`
    # The semantic families (envs.families); a plain insertion keeps the defaults of `semantic_defaults`.
    port_present: jax.Array  # (P,) bool: the slot holds a port (the nominal layout says so: sensed)
    port_colour: jax.Array  # (P,) int32 colour index (envs.language.COLOURS); port_rgba is its colour
    port_shape: jax.Array  # (P,) int32 shape index (envs.language.SHAPES)
    family: jax.Array  # int32 index into envs.language.FAMILIES, -1 for a plain insertion
    difficulty: jax.Array  # int32 index into DIFFICULTY_NAMES
    context_switch_s: jax.Array  # when the task context changes to `context_after` (inf: never)
    context_after: jax.Array  # int32
    instruction_valid: jax.Array  # bool: the instruction names something present and consistent (truth)
    instruction_tokens: jax.Array  # (L,) int32 word ids (envs.language.tokenize), zeros without one
    instruction_embedding: jax.Array  # (E,) float32 sentence embedding of the instruction, zeros without one


SHIFT_DURATION_S = 0.2
INSTRUCTION_TOKENS = 36  # envs.language.MAX_TOKENS
INSTRUCTION_EMBEDDING = 384  # all-MiniLM-L6-v2's width


def semantic_defaults(P: int, *, difficulty: int = 0, context_id: int = 0, dtype=jnp.float32) -> dict:
    """The semantic fields of a plain insertion: every slot a present square port in its own colour, no
    family, no context switch, no instruction."""
    return dict(port_present=jnp.ones(P, bool), port_colour=jnp.arange(P, dtype=jnp.int32),
                port_shape=jnp.zeros(P, jnp.int32), family=jnp.int32(-1), difficulty=jnp.int32(difficulty),
                context_switch_s=jnp.asarray(jnp.inf, dtype), context_after=jnp.int32(context_id),
                instruction_valid=jnp.asarray(True), instruction_tokens=jnp.zeros(INSTRUCTION_TOKENS, jnp.int32),
                instruction_embedding=jnp.zeros(INSTRUCTION_EMBEDDING, dtype))


@dataclasses.dataclass(frozen=True)
class Difficulty:
    """Half-widths of uniform perturbations (m, rad)."""

    name: str
    lateral_m: float  # start xy offset
    height_m: float  # start height offset
    angle_rad: float  # start tilt about x and y, and yaw
    belief_m: float  # error of the believed port position (perception), xy


DIFFICULTY_NAMES = ("easy", "medium", "hard")
DIFFICULTIES = {
    "easy": Difficulty("easy", 0.0005, 0.001, 0.005, 0.0002),
    "medium": Difficulty("medium", 0.0015, 0.002, 0.015, 0.0006),
    "hard": Difficulty("hard", 0.0030, 0.003, 0.030, 0.0012),
}


def nominal_task(scene: SceneConfig, *, clearance_m: float = 0.0004, chamfer_m: float = 0.0005,
                 hole_depth_m: float = 0.008, material: int = PLASTIC, target_port: int = 0, context_id: int = 0,
                 belief_error_m=(0.0, 0.0, 0.0), start_offset=(0.0,) * 6, sensor_bias=(0.0,) * 6,
                 shift_time_s: float = float("inf"), shift=(0.0, 0.0, 0.0), port_pos=None,
                 dtype=jnp.float32) -> TaskParams:
    """One instance with every port alike; arguments are validated here, at the boundary."""
    P = scene.num_ports
    if not 0 <= target_port < P:
        raise ValueError(f"target_port must be in [0, num_ports = {P}), got {target_port}")
    materials = len(MATERIALS) if scene.pins else len(CONNECTOR_MATERIALS)  # the EV gun's part needs its scene
    if not 0 <= material < materials:
        raise ValueError(f"material must be in [0, {materials}), got {material}")
    if not 0 < hole_depth_m <= scene.max_hole_depth_m:
        raise ValueError(f"hole_depth_m must be in (0, {scene.max_hole_depth_m}], got {hole_depth_m}")
    wall = scene.block_half_width_m - scene.peg_half_width_m  # block half width left around the peg
    if not 0 < clearance_m < 2 * wall:
        raise ValueError(f"clearance_m must be in (0, {2 * wall:g}) so the block walls stand, got {clearance_m}")
    if scene.chamfered:
        chamfer_limit = min(hole_depth_m, wall - clearance_m / 2)
        if not 0 < chamfer_m < chamfer_limit:
            raise ValueError(f"chamfer_m must be in (0, {chamfer_limit:g}): below the hole depth and inside the "
                             f"block wall left by clearance_m = {clearance_m}, got {chamfer_m}")
    half = scene.peg_half_width_m + clearance_m / 2
    positions = scene.default_port_positions() if port_pos is None else np.asarray(port_pos, float)
    if positions.shape != (P, 3):
        raise ValueError(f"port_pos must have shape ({P}, 3), got {positions.shape}")
    belief = np.zeros((P, 3))
    belief[target_port] = belief_error_m
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return TaskParams(
        hole_half=f(np.full((P, 2), half)), hole_depth=f(np.full(P, hole_depth_m)), chamfer=f(np.full(P, chamfer_m)),
        port_pos=f(positions), port_rgba=f(np.asarray(PORT_COLOURS[:P])), material=jnp.int32(material),
        target_port=jnp.int32(target_port), program_target=jnp.int32(target_port if P == 1 else -1),
        context_id=jnp.int32(context_id), insertion_depth=f(INSERTION_DEPTH_M),
        start_offset=f(start_offset), home=f(positions[target_port] + belief[target_port]),
        belief_error=f(belief), sensor_bias=f(sensor_bias),
        shift_time_s=f(shift_time_s), shift=f(shift), **semantic_defaults(P, context_id=context_id, dtype=dtype))


def sample_task(key, scene: SceneConfig, difficulty: str = "easy", *, clearance_m=(0.0003, 0.0006),
                chamfer_m=(0.0004, 0.0008), bias_n: float = 0.2, shuffle_layout: bool = True,
                random_material: bool = False, dtype=jnp.float32) -> TaskParams:
    """One random instance (vmap over keys for a batch). Clearance and chamfer are uniform in their ranges;
    with several ports the target and the colours are shuffled so geometry alone cannot tell the target.
    `random_material` draws the part's material uniformly from the connector's three (`CONNECTOR_MATERIALS`; else
    rigid plastic); it uses its
    own stream, so the other draws do not change with it."""
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {sorted(DIFFICULTIES)}, got {difficulty!r}")
    level = DIFFICULTIES[difficulty]
    P = scene.num_ports
    keys = jax.random.split(key, 9)
    u = lambda k, shape, lo, hi: jax.random.uniform(k, shape, dtype, lo, hi)  # noqa: E731
    clearance = u(keys[0], (P,), *clearance_m)
    half = scene.peg_half_width_m + clearance / 2
    start = jnp.concatenate([
        u(keys[1], (2,), -level.lateral_m, level.lateral_m),
        u(keys[2], (1,), -level.height_m, level.height_m),
        u(keys[3], (3,), -level.angle_rad, level.angle_rad),
    ])
    belief = jnp.concatenate([u(keys[4], (P, 2), -level.belief_m, level.belief_m), jnp.zeros((P, 1), dtype)], axis=1)
    colour_index = jnp.arange(P, dtype=jnp.int32)
    target = jnp.int32(0)
    material = (jax.random.randint(jax.random.fold_in(key, 9), (), 0, len(CONNECTOR_MATERIALS)).astype(jnp.int32)
                if random_material else jnp.int32(PLASTIC))
    if shuffle_layout and P > 1:
        colour_index = jax.random.permutation(keys[5], P).astype(jnp.int32)
        target = jax.random.randint(keys[6], (), 0, P).astype(jnp.int32)
    colours = jnp.asarray(np.asarray(PORT_COLOURS), dtype)[colour_index]
    semantics = semantic_defaults(P, difficulty=DIFFICULTY_NAMES.index(difficulty), dtype=dtype)
    semantics["port_colour"] = colour_index
    return TaskParams(
        hole_half=jnp.stack([half, half], axis=1), hole_depth=jnp.full((P,), 0.008, dtype),
        chamfer=u(keys[7], (P,), *chamfer_m), port_pos=jnp.asarray(scene.default_port_positions(), dtype),
        port_rgba=colours, material=material, target_port=target, program_target=jnp.int32(0 if P == 1 else -1),
        context_id=jnp.int32(0),
        insertion_depth=jnp.asarray(INSERTION_DEPTH_M, dtype), start_offset=start,
        home=(jnp.asarray(scene.default_port_positions(), dtype) + belief)[target], belief_error=belief,
        sensor_bias=u(keys[8], (6,), -bias_n, bias_n) * jnp.asarray([1, 1, 1, 0.01, 0.01, 0.01], dtype),
        shift_time_s=jnp.asarray(jnp.inf, dtype), shift=jnp.zeros(3, dtype), **semantics)


def sample_tasks(key, count: int, scene: SceneConfig, difficulty: str = "easy", **options) -> TaskParams:
    """A batch of `count` instances from `count` independent keys."""
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    return jax.vmap(lambda k: sample_task(k, scene, difficulty, **options))(jax.random.split(key, count))
