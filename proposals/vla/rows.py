"""The proposal model's rows from the engine: which instances and rollouts, who drives them, and the labels.

Owns what the data generator (`generate.py`) needs that does not render: the plan of a data set
(`plan_rollouts`: instances per split, family and difficulty, their paired counterfactual instructions, who
drives each rollout and its rollout key, all from the seed), the data-collection source (`collection_source`:
the oracle, the oracle perturbed, or the nonsemantic shield, per rollout), and `rows_from_ticks`: a batch of
camera ticks (the FULL `Observation` at the first sample of each camera tick, truth attached: the harness's
record, never a source's input) -> contract rows (`data.py`).

Sensed inputs come from the observation without its truth through the very function the deployed source
uses (`source.inputs_from_observation`), so training rows and live inputs cannot drift apart. Labels:

* `target_slot`: `truth.target_port` where `truth.instruction_valid`, else -1; `valid`: that flag;
* `regime`: the compliance regime the part's material needs (`MATERIAL_REGIME[truth.material]`);
* `shift`: `truth.fixture_shift` (the fixture's displacement at the target port now);
* `next_stage` and `recovery`: the oracle's proposal function (`proposals.oracle.oracle_proposal`) evaluated
  on that full observation (its stage and recovery cue), whatever source drove the rollout.

Splits (`data.SPLITS`) and what they hold out: "train", "val" and "test" are instance seeds of the same
distribution (envs.language split "train" for layout and text); "test_paraphrase" draws the geometry as
"train" and the instruction with the language's held-out templates and paraphrases (`sample_instance(...,
split="test", instance=...)`); "test_combination" draws held-out target colour/shape pairs
(`envs.language.HELD_OUT_TARGETS`; layout and text both "test", so its texts are held-out templates too).
Instance `split_index * INSTANCE_STRIDE + k` is drawn from `envs.families.instance_rng(seed, id)` alone,
k running over replicate, then family, then difficulty, so one split's size never changes another's.

Who drives a rollout (`collection_source`, privileged: it is a data-collection harness that reads the truth,
never a source under test): the oracle script (nominal trajectories), the oracle perturbed (its binding is a
wrong present port until a drawn time, its stage advance held back at random each call, its fixture
correction off for half of them, its INSERT regime a wrong one for some), so that off-nominal states, wrong
commitments, contact overloads and recovery cues are in the data; and the nonsemantic shield (no language,
no vision). The labels never change with the driver: the row says what the oracle would propose there.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import language
from envs.families import instance_rng, sample_instance
from envs.interface import ProposalSource
from envs.tasks import DIFFICULTY_NAMES
from paco_jax.constants import MATERIAL_REGIME, REGIMES
from paco_jax.observation import Observation
from proposals.nonsemantic import nonsemantic_proposal
from proposals.oracle import oracle_proposal, regime_of, schedule_for
from proposals.service import at_policy_rate
from proposals.vla.config import NUM_SLOTS
from proposals.vla.data import INPUT_FIELDS, SPLITS
from proposals.vla.geometry import CameraGeometry
from proposals.vla.source import inputs_from_observation

INSTANCE_STRIDE = 10**7  # instance ids: split index * stride + k
DRIVERS = ("oracle", "perturbed", "nonsemantic")
COUNTERFACTUALS = ("wrong_object", "contradictory", "different_target")
# (layout split, instruction split) of envs.language per data split
LANGUAGE_SPLITS = {"train": ("train", "train"), "val": ("train", "train"), "test": ("train", "train"),
                   "test_paraphrase": ("train", "test"), "test_combination": ("test", "test")}


@dataclasses.dataclass(frozen=True)
class PlanSettings:
    """How many instances and what kind of rollouts (`plan_rollouts`)."""

    instances: tuple = (("train", 8), ("val", 2), ("test", 2), ("test_paraphrase", 2), ("test_combination", 2))
    #   (split, instances per family and difficulty)
    seed: int = 2026
    families: tuple = language.FAMILIES
    difficulties: tuple = DIFFICULTY_NAMES
    counterfactual_fraction: float = 0.15  # an instance's own instruction is a counterfactual (abstain label)
    paired_fraction: float = 0.3  # an instance gets a second rollout: same geometry, a counterfactual text
    drivers: tuple = (0.5, 0.35, 0.15)  # probabilities of DRIVERS

    def __post_init__(self):
        def fail(name, limit):
            raise ValueError(f"PlanSettings.{name} must be {limit}, got {getattr(self, name)!r}")

        if not (isinstance(self.instances, tuple) and self.instances and all(
                isinstance(item, tuple) and len(item) == 2 and item[0] in SPLITS and isinstance(item[1], int)
                and not isinstance(item[1], bool) and 0 <= item[1] < INSTANCE_STRIDE // 100 for item in self.instances)):
            fail("instances", f"a non-empty tuple of (split in {SPLITS}, count >= 0) pairs")
        if len({split for split, _ in self.instances}) != len(self.instances):
            fail("instances", "pairs with distinct splits")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            fail("seed", "an integer in [0, 2^32)")
        if not (self.families and set(self.families) <= set(language.FAMILIES)):
            fail("families", f"a non-empty subset of {language.FAMILIES}")
        if not (self.difficulties and set(self.difficulties) <= set(DIFFICULTY_NAMES)):
            fail("difficulties", f"a non-empty subset of {DIFFICULTY_NAMES}")
        for name in ("counterfactual_fraction", "paired_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                fail(name, "in [0, 1]")
        if not (len(self.drivers) == len(DRIVERS) and all(p >= 0 for p in self.drivers)
                and abs(sum(self.drivers) - 1) < 1e-9):
            fail("drivers", f"{len(DRIVERS)} probabilities of {DRIVERS} summing to 1")


class DriverSettings(NamedTuple):
    """Per rollout: who drives it and how the oracle is perturbed (arrays; a batch has a leading axis)."""

    driver: np.ndarray  # int32 index into DRIVERS
    forced_regime: np.ndarray  # int32 INSERT regime, -1: the material's
    wrong_port: np.ndarray  # int32 a wrong present port the perturbed oracle binds first, -1: none
    wrong_until_s: np.ndarray  # float32 until when
    hold_probability: np.ndarray  # float32 chance per call that the perturbed oracle holds its stage
    correct_shift: np.ndarray  # bool: the perturbed oracle corrects the fixture shift


class PlannedRollout(NamedTuple):
    instance: int  # the geometry's id (the row's `instance`)
    rollout: int  # the rollout's id (its key is fold_in(key(seed), rollout))
    split: str
    family: str
    difficulty: str
    counterfactual: str  # "none" or a COUNTERFACTUALS entry
    task: object  # envs.families.FamilyInstance
    driver: DriverSettings  # scalars


def _instruction(rng, family, difficulty, language_split, counterfactual, base):
    """`sample_instance` with `counterfactual`; a "different_target" text moves the truth's target to the
    port it names. Falls back to the base instruction where the layout has no such counterfactual."""
    try:
        task = sample_instance(rng, family, difficulty, split=language_split, counterfactual=counterfactual,
                               instance=base)
    except ValueError:
        if counterfactual == "none":
            raise
        return _instruction(rng, family, difficulty, language_split, "none", base)
    if counterfactual == "different_target":
        task = task._replace(params=task.params._replace(target_port=np.int32(task.instruction.port)))
    return task, counterfactual


def _driver(rng: np.random.Generator, settings: PlanSettings, task) -> DriverSettings:
    driver = int(rng.choice(len(DRIVERS), p=np.asarray(settings.drivers)))
    present = np.flatnonzero(np.asarray(task.params.port_present))
    target = int(task.params.target_port)
    others = present[present != target]
    wrong = int(rng.choice(others)) if len(others) else -1
    true_regime = MATERIAL_REGIME[int(task.params.material)]
    forced = -1
    if rng.random() < 0.3:
        forced = int(rng.choice([r for r in range(len(REGIMES)) if r != true_regime]))
    return DriverSettings(np.int32(driver), np.int32(forced if driver == 1 else -1),
                          np.int32(wrong if driver == 1 else -1), np.float32(rng.uniform(0.2, 1.0)),
                          np.float32(rng.uniform(0.0, 0.9) if driver == 1 else 0.0),
                          np.bool_(rng.random() < 0.5 or driver != 1))


def plan_rollouts(settings: PlanSettings) -> list:
    """Every rollout of the data set, in a fixed order (split, replicate, family, difficulty, pair)."""
    plans = []
    for split, count in settings.instances:
        layout_split, text_split = LANGUAGE_SPLITS[split]
        cells = [(f, d) for f in settings.families for d in settings.difficulties]
        for k in range(count * len(cells)):
            family, difficulty = cells[k % len(cells)]
            instance = SPLITS.index(split) * INSTANCE_STRIDE + k
            rng = instance_rng(settings.seed, instance)
            own = "none"
            if rng.random() < settings.counterfactual_fraction:
                own = str(rng.choice(COUNTERFACTUALS[:2]))
            base = sample_instance(rng, family, difficulty, split=layout_split)
            task, own = _instruction(rng, family, difficulty, text_split, own, base)
            texts = [(task, own)]
            if rng.random() < settings.paired_fraction:
                texts.append(_instruction(rng, family, difficulty, text_split, str(rng.choice(COUNTERFACTUALS)), base))
            for pair, (paired, counterfactual) in enumerate(texts):
                plans.append(PlannedRollout(instance, 2 * instance + pair, split, family, difficulty, counterfactual,
                                            paired, _driver(rng, settings, paired)))
    return plans


# --------------------------------------------------------------------------------------- the collection source


def perturbed_oracle_proposal(obs: Observation, key, settings: DriverSettings):
    """The oracle with its perturbations (see the module docstring); reads the truth."""
    truth = obs.truth
    dtype = obs.time_s.dtype
    regime = jnp.where(settings.forced_regime >= 0, settings.forced_regime, regime_of(truth.material))
    base = oracle_proposal(obs, regime)
    hold = jax.random.uniform(key, (), dtype) < settings.hold_probability
    stage = jnp.where(hold, obs.stage, base.stage).astype(jnp.int32)
    early = (obs.time_s < settings.wrong_until_s) & (settings.wrong_port >= 0)
    binding = jnp.where(early, settings.wrong_port, truth.target_port).astype(jnp.int32)
    offset = jnp.where(settings.correct_shift, truth.fixture_shift, jnp.zeros_like(truth.fixture_shift))
    return base._replace(stage=stage, theta=schedule_for(stage, regime, dtype), binding=binding,
                         target_offset=offset.astype(dtype))


def collection_source(**service) -> ProposalSource:
    """The data-collection source (privileged), per rollout the driver of its `DriverSettings`, as a
    policy-rate service (`service`: `at_policy_rate`'s options)."""

    def init(obs, settings):
        if settings is None:
            settings = DriverSettings(*(np.asarray(v) for v in (0, -1, -1, 0.0, 0.0, True)))
        return jax.tree.map(jnp.asarray, settings)

    def propose(obs, key, settings: DriverSettings):
        regime = jnp.where(settings.forced_regime >= 0, settings.forced_regime, regime_of(obs.truth.material))
        outs = (oracle_proposal(obs, regime), perturbed_oracle_proposal(obs, key, settings),
                nonsemantic_proposal(obs._replace(truth=None)))
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[settings.driver], *outs)
        return chosen, settings

    return at_policy_rate(ProposalSource("collection", init, propose, privileged=True), **service)


def stack_drivers(plans: Sequence[PlannedRollout]) -> DriverSettings:
    return DriverSettings(*(np.stack(values) for values in zip(*(plan.driver for plan in plans))))


# ------------------------------------------------------------------------------------------------------ rows


def _flatten(tree, leading: int):
    return jax.tree.map(lambda x: jnp.reshape(jnp.asarray(x), (leading,) + jnp.shape(x)[2:]), tree)


@jax.jit
def _oracle_labels(obs: Observation):
    proposal = jax.vmap(oracle_proposal)(obs)
    return proposal.stage, proposal.recovery_cue


def rows_from_ticks(ticks: Observation, geometry: CameraGeometry, *, instance: np.ndarray, split: np.ndarray) -> dict:
    """Contract rows (`data.py`) of camera ticks with leading axes (rollouts B, ticks T): the FULL
    observations (truth attached, frames of `geometry`'s resolution). `instance` (B,) and `split` (B,) are
    each rollout's. Ticks of a finished trial (its clock no longer advances) are dropped."""
    if ticks.truth is None or ticks.frames is None:
        raise ValueError("rows_from_ticks needs the full observations of the camera ticks: truth and frames "
                         "attached (make_batch_rollout(..., record_frames=True)'s ticks)")
    time_s = np.asarray(ticks.time_s)
    if time_s.ndim != 2:
        raise ValueError(f"ticks must have leading axes (rollouts, ticks); time_s has shape {time_s.shape}")
    B, T = time_s.shape
    if np.asarray(ticks.port_present).shape[-1] != NUM_SLOTS:
        raise ValueError(f"the scene must have {NUM_SLOTS} port slots (envs.families.FAMILY_SCENE), got "
                         f"{np.asarray(ticks.port_present).shape[-1]}")
    instance, split = np.asarray(instance, np.int64), np.asarray(split)
    if instance.shape != (B,) or split.shape != (B,):
        raise ValueError(f"instance and split must have shape ({B},), got {instance.shape} and {split.shape}")
    keep = np.ones((B, T), bool)
    keep[:, 1:] = time_s[:, 1:] > time_s[:, :-1]
    flat = _flatten(ticks, B * T)
    sensed = flat._replace(truth=None)
    inputs = jax.jit(jax.vmap(lambda obs: inputs_from_observation(obs, geometry)))(sensed)
    rows = {name: np.asarray(inputs[name][:, 0]) for name in INPUT_FIELDS}
    stage, cue = _oracle_labels(flat._replace(frames=None))
    truth = flat.truth
    valid = np.asarray(truth.instruction_valid, bool)
    rows.update({
        "target_slot": np.where(valid, np.asarray(truth.target_port), -1).astype(np.int32),
        "regime": np.asarray(MATERIAL_REGIME, np.int32)[np.asarray(truth.material)],
        "next_stage": np.asarray(stage, np.int32), "recovery": np.asarray(cue, bool), "valid": valid,
        "shift": np.asarray(truth.fixture_shift, np.float32),
        "split": np.repeat(split, T), "instance": np.repeat(instance, T),
    })
    mask = keep.reshape(-1)
    return {name: value[mask] for name, value in rows.items()}

