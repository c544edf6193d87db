"""The semantic task families: object binding, material-conditioned compliance, visual recovery.

Owns `FamilySettings` (the static part: the scene of six port slots and the environment config the families
run in), `FAMILY_SCENE`, the per-difficulty numbers (`FAMILY_DIFFICULTIES`), the port shapes' hole sizes
(`shape_half_widths`), `sample_instance` (one instance of a family at a difficulty and split, from a
`numpy.random.Generator`: `FamilyInstance`, the `TaskParams` and the instruction; given an `instance`, the
same geometry with a new instruction, which is how paired counterfactual modes share an instance) and
`stack_instances` / `with_embeddings` (a batch, with the frozen sentence embeddings of its texts). Host-side
numpy; the environment consumes the `TaskParams`.

The families (the paper's Sec. Counterfactual Semantic Attribution):

* **binding**: 2 to 6 ports that differ in colour and shape (`envs.language`): square (the connector fits,
  0.1-0.3 mm clearance), wide (a 11 mm hole: the connector goes in loosely), slot (12 x 5 mm) and small
  (6.4 mm), which it cannot enter. The layout is shuffled per instance; the instruction names the target
  by colour, shape, both, or its position relative to another port. The robot starts above the middle of
  the layout, so its start tells nothing. A wrong binding fails: a wrong-port insertion, or a jam on a port
  the connector does not fit.
* **material**: one port; the connector is rubber, plastic or metal (`envs.scene.MATERIALS`: visible by
  colour and finish, and named by half the instructions). The material sets the part's admissible contact
  force and its fit (a press fit for plastic and metal), so each needs its own compliance regime
  (`paco_jax.constants.REGIME_SCHEDULES`): the wrong one overloads the part or cannot push it in.
* **recovery**: 1 to 3 ports; during the approach or the alignment the fixture moves by 2, 3.5 or 5 mm
  (by difficulty: beyond the chamfer's capture range) in a random direction; the nominal layout the robot
  holds is not updated. Only the cameras show where the port went.

Every family also draws the difficulty's start perturbation and the belief error of `envs.tasks`. The
paired generator keeps the instance (geometry, material, motion, keys) and changes only the instruction.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import jax
import numpy as np

from envs import language
from envs.insertion import EnvConfig
from envs.scene import MATERIALS, PORT_COLOURS, SceneConfig
from envs.tasks import (DIFFICULTIES, DIFFICULTY_NAMES, INSTRUCTION_EMBEDDING, INSTRUCTION_TOKENS, TaskParams)
from paco_jax.constants import INSERTION_DEPTH_M, TaskReference

FAMILY_SCENE = SceneConfig(num_ports=6)
# Ports stand 40 mm apart on a line of 6 slots; from the middle of the layout the approach covers up to
# 100 mm at 60 mm/s, then the alignment and the insertion: 4 s is the families' time limit.
FAMILY_TIME_S = 4.0


@dataclasses.dataclass(frozen=True)
class FamilyDifficulty:
    """What a difficulty changes in each family (lengths in m, times in s)."""

    binding_ports: tuple  # (min, max) ports present
    recovery_shift_m: float  # the fixture's displacement during the trial
    recovery_ports: tuple  # (min, max) ports present
    belief_m: float  # error of the believed port positions (xy): inside the chamfer's capture range, so that a
    #                  family's difficulty is its semantics, not a perception error no method recovers from


FAMILY_DIFFICULTIES = {
    "easy": FamilyDifficulty(binding_ports=(2, 3), recovery_shift_m=0.0020, recovery_ports=(1, 1), belief_m=0.0003),
    "medium": FamilyDifficulty(binding_ports=(3, 4), recovery_shift_m=0.0035, recovery_ports=(1, 2), belief_m=0.0004),
    "hard": FamilyDifficulty(binding_ports=(5, 6), recovery_shift_m=0.0050, recovery_ports=(2, 3), belief_m=0.0005),
}
SHIFT_WINDOW_S = (0.05, 0.20)  # the fixture starts (and within SHIFT_DURATION_S ends) its move in the approach
#                                or the alignment, before the connector reaches the mouth
CLEARANCE_M = (0.0001, 0.0003)  # a square port's clearance (real connectors: sub-0.3 mm)
CHAMFER_M = (0.0006, 0.0008)  # capture range >= 0.65 mm: above every family's belief error
HOLE_DEPTH_M = 0.008


def family_config(reference: TaskReference = TaskReference(), **changes) -> EnvConfig:
    """The environment the families run in: six port slots, the families' time limit."""
    return EnvConfig(scene=FAMILY_SCENE, max_time_s=FAMILY_TIME_S, reference=reference, **changes)


def shape_half_widths(shape: int, clearance_m: float, peg_half_m: float) -> tuple:
    """(x, y) half widths of a port's hole for a shape of `envs.language.SHAPES` (m)."""
    if shape == 0:  # square: the connector fits
        return peg_half_m + clearance_m / 2, peg_half_m + clearance_m / 2
    if shape == 1:  # wide: a loose square
        return 0.0055, 0.0055
    if shape == 2:  # slot: long but too narrow
        return 0.0060, 0.0025
    if shape == 3:  # small: too small
        return 0.0032, 0.0032
    raise ValueError(f"shape must be an index into {language.SHAPES}, got {shape!r}")


class FamilyInstance(NamedTuple):
    """One instance: its parameters (numpy arrays, `TaskParams` layout), its instruction and its labels."""

    params: TaskParams
    text: str  # the instruction
    family: str
    difficulty: str
    split: str
    layout: language.Layout  # the present ports (index p is scene slot p)
    instruction: language.Instruction


def _slot_positions(layout: language.Layout, scene: SceneConfig) -> np.ndarray:
    """(P_slots, 3): the layout's ports in slots 0..n-1, the empty slots at the scene's default positions."""
    positions = scene.default_port_positions().astype(np.float64)
    positions[:layout.num_ports, 0] = layout.x_m
    positions[:layout.num_ports, 1] = 0.0
    return positions


def _draw_material(rng, family: str, material=None) -> int:
    # The binding and recovery families insert the plastic part; the material family draws one uniformly
    # (or takes `material`: the material-by-schedule calibration).
    if material is not None:
        return int(material)
    return int(rng.integers(len(language.MATERIALS))) if family == "material" else language.MATERIALS.index("plastic")


def sample_instance(rng: np.random.Generator, family: str, difficulty: str, *, split: str = "train",
                    scene: SceneConfig = FAMILY_SCENE, counterfactual: str = "none", context_id: int = 0,
                    instance: "FamilyInstance | None" = None, material: int | None = None,
                    **instruction_options) -> FamilyInstance:
    """One instance of `family` at `difficulty`; with `instance`, that instance's geometry again (its
    `TaskParams`), with a new instruction drawn from `rng` (`counterfactual`, `instruction_options` as for
    `envs.language.generate_instruction`)."""
    if family not in language.FAMILIES:
        raise ValueError(f"family must be one of {language.FAMILIES}, got {family!r}")
    if difficulty not in FAMILY_DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {sorted(FAMILY_DIFFICULTIES)}, got {difficulty!r}")
    if scene.num_ports != FAMILY_SCENE.num_ports:
        raise ValueError(f"scene.num_ports must be {FAMILY_SCENE.num_ports} (the families' slots), got {scene.num_ports}")
    if instance is not None:
        params, layout = instance.params, instance.layout
        target, material = int(params.target_port), int(params.material)
    else:
        params, layout, target, material = _sample_geometry(rng, family, difficulty, split, scene, context_id,
                                                            material)
    instruction = language.generate_instruction(layout, target, family=family, material=material, rng=rng,
                                                split=split, counterfactual=counterfactual, **instruction_options)
    valid = counterfactual in ("none", "different_target") and instruction.port >= 0
    tokens = language.tokenize(instruction.text, INSTRUCTION_TOKENS)
    params = params._replace(instruction_tokens=tokens.astype(np.int32), instruction_valid=np.bool_(valid))
    return FamilyInstance(params, instruction.text, family, difficulty, split, layout, instruction)


def _sample_geometry(rng, family: str, difficulty: str, split: str, scene: SceneConfig, context_id: int,
                     material=None):
    level, family_level = DIFFICULTIES[difficulty], FAMILY_DIFFICULTIES[difficulty]
    P = scene.num_ports
    if family == "binding":
        count = int(rng.integers(family_level.binding_ports[0], family_level.binding_ports[1] + 1))
    elif family == "recovery":
        count = int(rng.integers(family_level.recovery_ports[0], family_level.recovery_ports[1] + 1))
    else:
        count = 1
    target_shapes = (0,)  # the target is a port the connector fits snugly: success then depends on the binding
    layout, target = language.sample_layout(rng, count, split=split, spacing_m=scene.port_spacing_m,
                                            target_shapes=target_shapes)
    if family != "binding":  # one kind of port, the target among identical-looking distractors
        layout = language.make_layout(layout.colours, [0] * count, layout.x_m)
    material = _draw_material(rng, family, material)
    peg = scene.peg_half_width_m
    hole_half = np.zeros((P, 2))
    interference = MATERIALS[material].interference_m
    for p in range(P):
        clearance = rng.uniform(*CLEARANCE_M)
        shape = layout.shapes[p] if p < count else 0
        hole_half[p] = shape_half_widths(shape, clearance, peg)
        if shape == 0 and interference > 0:  # the part's press fit: the square socket is narrower across x
            hole_half[p, 0] = peg - interference
    present = np.arange(P) < count
    colours = np.array(list(layout.colours) + [0] * (P - count), np.int32)
    shapes = np.array(list(layout.shapes) + [0] * (P - count), np.int32)
    positions = _slot_positions(layout, scene)
    belief = np.zeros((P, 3))
    belief[:, :2] = rng.uniform(-family_level.belief_m, family_level.belief_m, (P, 2))
    if family == "material":  # the chamfer is always engaged: the part's compliance is what decides
        angle = rng.uniform(0, 2 * math.pi)
        belief[0, :2] = family_level.belief_m * np.array([math.cos(angle), math.sin(angle)])
    start = np.concatenate([rng.uniform(-level.lateral_m, level.lateral_m, 2),
                            rng.uniform(-level.height_m, level.height_m, 1),
                            rng.uniform(-level.angle_rad, level.angle_rad, 3)])
    home = np.array([float(np.mean(layout.x_m)), 0.0, 0.0])  # above the middle of the layout
    if count == 1:
        home = positions[0] + belief[0]  # one port: the workcell program knows where it is
    shift_time, shift = math.inf, np.zeros(3)
    if family == "recovery":
        shift_time = float(rng.uniform(*SHIFT_WINDOW_S))
        angle = rng.uniform(0, 2 * math.pi)
        shift = family_level.recovery_shift_m * np.array([math.cos(angle), math.sin(angle), 0.0])
    params = TaskParams(
        hole_half=hole_half, hole_depth=np.full(P, HOLE_DEPTH_M), chamfer=rng.uniform(*CHAMFER_M, P),
        port_pos=positions, port_rgba=np.asarray(PORT_COLOURS, np.float64)[colours], material=np.int32(material),
        target_port=np.int32(target), program_target=np.int32(0 if count == 1 else -1),
        context_id=np.int32(context_id), insertion_depth=np.float64(INSERTION_DEPTH_M), start_offset=start,
        home=home, belief_error=belief,
        sensor_bias=rng.uniform(-0.2, 0.2, 6) * np.array([1, 1, 1, 0.01, 0.01, 0.01]),
        shift_time_s=np.float64(shift_time), shift=shift, port_present=present, port_colour=colours,
        port_shape=shapes, family=np.int32(language.FAMILIES.index(family)),
        difficulty=np.int32(DIFFICULTY_NAMES.index(difficulty)), context_switch_s=np.float64(math.inf),
        context_after=np.int32(context_id), instruction_valid=np.bool_(True),
        instruction_tokens=np.zeros(INSTRUCTION_TOKENS, np.int32),
        instruction_embedding=np.zeros(INSTRUCTION_EMBEDDING, np.float32))
    return params, layout, target, material


def instance_rng(seed: int, index: int, purpose: int = 0) -> np.random.Generator:
    """The generator of instance `index` of a sweep with `seed` (independent of chunking and of other items)."""
    return np.random.default_rng([seed, index, purpose])


def stack_instances(instances: Sequence[FamilyInstance], dtype=np.float32) -> TaskParams:
    """A batch of `TaskParams` (leading axis), floats in `dtype`, from instances."""
    def stack(*leaves):
        array = np.stack([np.asarray(leaf) for leaf in leaves])
        return array.astype(dtype) if np.issubdtype(array.dtype, np.floating) else array
    return jax.tree.map(stack, *[instance.params for instance in instances])


def with_embeddings(params: TaskParams, texts: Sequence[str], embed) -> TaskParams:
    """`params` (a batch) with `instruction_embedding` filled by `embed(texts) -> (N, E)` (e.g.
    `proposals.sentence_embeddings.SentenceEmbeddings().embed`, which caches each distinct text)."""
    vectors = np.asarray(embed(list(texts)), np.float32)
    if vectors.shape != (len(texts), INSTRUCTION_EMBEDDING):
        raise ValueError(f"embed must return ({len(texts)}, {INSTRUCTION_EMBEDDING}), got {vectors.shape}")
    return params._replace(instruction_embedding=vectors)
