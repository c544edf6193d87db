"""The proposal model's data from the engine and its source inside the engine: the plan holds out instance
seeds, paraphrases and colour/shape combinations; real camera rollouts become contract rows whose labels are
the truth's and the oracle's; the learned source runs inside the batched rollout without ever receiving the
truth; the closed-loop comparison counts successes per family with Wilson intervals."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import language
from envs.families import family_config, stack_instances
from envs.camera import RolloutCamera
from envs.insertion import InsertionEnv
from envs.rollout import make_batch_rollout
from paco_jax.constants import MATERIAL_REGIME
from proposals.vla import evaluate as evaluate_module
from proposals.vla import train as train_module
from proposals.vla.checkpoint import read_metadata
from proposals.vla.data import INPUT_FIELDS, SPLITS, load_dataset
from proposals.vla.generate import generate
from proposals.vla.rows import INSTANCE_STRIDE, PlanSettings, plan_rollouts
from proposals.vla.source import vla_source
from proposals.vla.synthetic import synthetic_shards

SMALL_PLAN = PlanSettings(instances=(("train", 1), ("test_combination", 1)), families=("binding", "recovery"),
                          difficulties=("hard",), counterfactual_fraction=0.5, paired_fraction=0.5)
TICK_STEPS = 25  # 10 Hz at 250 Hz


def test_the_plan_is_seeded_and_holds_out_seeds_paraphrases_and_combinations():
    """The same settings give the same rollouts; one split's size never changes another's instances; no
    instance id is in two splits; held-out combinations are only targets of "test_combination", held-out
    templates only texts of the paraphrase and combination splits; paired rollouts share their geometry."""
    settings = PlanSettings(instances=(("train", 2), ("test", 1), ("test_paraphrase", 1), ("test_combination", 1)),
                            paired_fraction=0.5)
    plans = plan_rollouts(settings)
    again = plan_rollouts(settings)
    assert [(p.rollout, p.task.text) for p in plans] == [(p.rollout, p.task.text) for p in again]
    bigger = plan_rollouts(PlanSettings(instances=(("train", 3), ("test", 1), ("test_paraphrase", 1),
                                                   ("test_combination", 1)), paired_fraction=0.5))
    held = lambda ps: [(p.rollout, p.task.text) for p in ps if p.split != "train"]  # noqa: E731
    assert held(plans) == held(bigger)
    by_split = {}
    for plan in plans:
        assert plan.instance // INSTANCE_STRIDE == SPLITS.index(plan.split)
        by_split.setdefault(plan.split, set()).add(plan.instance)
    assert sum(len(ids) for ids in by_split.values()) == len(set.union(*by_split.values()))
    test_templates = set(language.template_ids("test"))
    for plan in plans:
        if plan.counterfactual == "different_target":  # names another port of the layout
            continue
        layout, target = plan.task.layout, int(plan.task.params.target_port)
        held_target = language.is_held_out_target(layout.colours[target], layout.shapes[target])
        assert held_target == (plan.split == "test_combination"), (plan.split, plan.task.text)
        assert (plan.task.instruction.template in test_templates) == (plan.split in ("test_paraphrase",
                                                                                        "test_combination"))
    pairs = {}
    for plan in plans:
        pairs.setdefault(plan.instance, []).append(plan)
    paired = [group for group in pairs.values() if len(group) == 2]
    assert paired and any(p.counterfactual != "none" for group in paired for p in group)
    for first, second in paired:
        np.testing.assert_array_equal(first.task.params.port_pos, second.task.params.port_pos)
        assert first.task.text != second.task.text
    assert {bool(p.task.params.instruction_valid) for p in plans} == {True, False}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("vla-generated")
    manifest = generate(out, SMALL_PLAN, size=16, chunk=8, embedding="bag-of-words", num_steps=3 * TICK_STEPS,
                        progress=False)
    return out, manifest


@pytest.mark.slow  # ~6 min on the loaded 2-core VM (one compile of the camera rollout)
def test_camera_rollouts_become_contract_rows_labelled_by_the_truth_and_the_oracle(generated):
    """Real rollouts with the camera (a hard binding and recovery instance per split, paired counterfactuals):
    one row per camera tick, the shards load against the contract, the manifest carries the camera geometry
    and the plan; each row's target is its instance's truth where the instruction is valid (-1 where not),
    its regime the material's, and the frames show the scene."""
    out, manifest = generated
    plans = plan_rollouts(SMALL_PLAN)
    dataset = load_dataset(out)
    assert len(dataset) == 3 * len(plans)  # three ticks per rollout, none finished
    assert manifest["camera_geometry"]["overview"]["height"] == 16 and manifest["plan"]["seed"] == 2026
    assert set(manifest["counts"]) == {"train", "test_combination"}
    arrays = dataset.arrays
    for index, plan in enumerate(plans):
        rows = slice(3 * index, 3 * index + 3)
        assert np.all(dataset.instance[rows] == plan.instance)
        valid = bool(plan.task.params.instruction_valid)
        assert np.all(arrays["valid"][rows] == valid)
        assert np.all(arrays["target_slot"][rows] == (int(plan.task.params.target_port) if valid else -1))
        assert np.all(arrays["regime"][rows] == MATERIAL_REGIME[int(plan.task.params.material)])
        np.testing.assert_array_equal(arrays["port_present"][rows], np.broadcast_to(plan.task.params.port_present,
                                                                                    (3, 6)))
    assert np.all(arrays["stage"][::3] == 0) and np.all(arrays["frames_age_s"] == 0)
    assert np.ptp(arrays["overview_rgb"]) > 50 and np.ptp(arrays["wrist_depth"]) > 0.005


@pytest.mark.slow  # ~190 s; in CI the learned source runs in the batched rollout in tests/test_table3.py (which
# checks it never sees the truth) and tests/test_table1_controllers.py (its outcomes alone = inside the switch)
def test_the_learned_source_runs_in_the_batched_rollout_without_the_truth(tmp_path):
    """A checkpoint trained a few steps at 32 x 32, run as the "paco-vla" source through
    envs.rollout.make_batch_rollout on family instances with the rollout camera: every observation it is
    traced with has frames and no truth, and the rollout completes with the model's proposals."""
    data = synthetic_shards(tmp_path / "data", 96, 0, rows_per_shard=96)
    result = train_module.train(data, tmp_path / "run", "tiny", steps=2, batch_size=16, threads=1, progress=False)
    env = InsertionEnv(family_config(camera=RolloutCamera(width=32, height=32, rate_hz=10.0)))
    inner = vla_source(result["checkpoint"], env.config.shield)
    seen = []

    def propose(obs, key, state):
        seen.append((obs.truth is None, obs.frames is not None))  # at trace time: what the runner hands it
        return inner.propose(obs, key, state)

    source = inner._replace(propose=propose)
    assert not source.privileged
    plans = plan_rollouts(PlanSettings(instances=(("test", 1),), families=("binding",), difficulties=("easy",)))
    params = jax.tree.map(jnp.asarray, stack_instances([p.task for p in plans[:1]] * 2))
    outcome, _ = make_batch_rollout(env, source, num_steps=2 * TICK_STEPS)(params, jax.random.split(jax.random.key(0), 2))
    assert seen and all(no_truth and frames for no_truth, frames in seen)
    assert np.asarray(outcome.steps).tolist() == [2 * TICK_STEPS] * 2


@pytest.mark.slow
def test_the_closed_loop_compares_the_source_with_the_oracle_per_family(generated, tmp_path):
    """`paco eval proposal --closed-loop`'s function on a checkpoint trained briefly on generated rows: both
    sources run the same held-out instances; per family and overall it reports successes, Wilson 95%
    intervals that contain the rate, and the paired counts; the Markdown names every family."""
    out, _ = generated
    result = train_module.train(out, tmp_path / "run", "tiny", steps=2, batch_size=2, threads=1, progress=False)
    assert read_metadata(result["checkpoint"])["embedding"] == "bag-of-words"
    loop = evaluate_module.closed_loop(result["checkpoint"], splits=("test",), instances=1, families=("binding",),
                                       difficulties=("easy", "hard"), chunk=2, num_steps=2 * TICK_STEPS,
                                       progress=False)
    entry = loop["families"]["test/binding"]
    assert entry["instances"] == 2 and loop["families"]["test/all"]["instances"] == 2
    for name in ("oracle", "paco-vla"):
        low, high = entry[name]["wilson95"]
        assert low <= entry[name]["success"] <= high
    assert "| test | binding | 2 |" in evaluate_module.markdown(loop)
    report = evaluate_module.evaluate_splits(result["checkpoint"], out)
    assert set(report["splits"]) == {"test_combination"} and "binding" in report["splits"]["test_combination"]
    assert json.dumps(report, default=float)
    assert Path(result["checkpoint"]).is_file() and set(INPUT_FIELDS) <= set(load_dataset(out).arrays)
