"""The semantic task families: what each instance holds, and that each family separates a source that knows
the task's semantics from one that does not, in real rollouts.

The generator checks are host-side numpy. The end-to-end check runs `experiments.families` at its smallest
size (one instance per family and difficulty, one per material and difficulty): the oracle (privileged)
against the nonsemantic shield on the same instances, and the oracle forced into each compliance regime.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from envs import language
from envs.families import (CLEARANCE_M, FAMILY_DIFFICULTIES, FAMILY_SCENE, SHIFT_WINDOW_S, instance_rng,
                           sample_instance, stack_instances)
from envs.scene import MATERIALS
from envs.tasks import INSTRUCTION_TOKENS

PEG = FAMILY_SCENE.peg_half_width_m


def draw(family, difficulty, index=0, **options):
    return sample_instance(instance_rng(7, index), family, difficulty, **options)


def test_the_same_seed_and_index_give_the_same_instance_and_another_index_another():
    a, b, c = draw("binding", "hard", 3), draw("binding", "hard", 3), draw("binding", "hard", 4)
    assert a.text == b.text
    for x, y in zip(a.params, b.params):
        np.testing.assert_array_equal(x, y)
    assert a.text != c.text or not np.array_equal(a.params.port_pos, c.params.port_pos)


@pytest.mark.parametrize("difficulty", ["easy", "medium", "hard"])
def test_binding_instances_shuffle_distinct_ports_and_the_instruction_names_the_target(difficulty):
    low, high = FAMILY_DIFFICULTIES[difficulty].binding_ports
    targets_x = []
    for i in range(40):
        inst = draw("binding", difficulty, i)
        p = inst.params
        count = int(p.port_present.sum())
        assert low <= count <= high and p.port_present[:count].all()
        target = int(p.target_port)
        assert p.port_shape[target] == 0  # the target is a port the connector fits snugly
        clearance = 2 * (p.hole_half[target] - PEG)
        assert CLEARANCE_M[0] - 1e-12 <= clearance[1] <= CLEARANCE_M[1] + 1e-12  # a real connector's clearance
        np.testing.assert_allclose(clearance[0], -2 * MATERIALS[int(p.material)].interference_m)  # its press fit
        assert language.resolve(inst.instruction.reference, inst.layout) == target
        assert bool(p.instruction_valid) and p.instruction_tokens.shape == (INSTRUCTION_TOKENS,)
        # the start is above the middle of the layout: it tells nothing about which port is meant
        np.testing.assert_allclose(p.home[0], p.port_pos[:count, 0].mean(), atol=1e-12)
        targets_x.append(p.port_pos[target, 0] - p.home[0])
    assert np.std(targets_x) > 0.01  # the target is anywhere in the layout


def test_the_material_family_draws_every_material_with_its_fit():
    seen = set()
    for i in range(30):
        p = draw("material", "medium", i).params
        material = int(p.material)
        seen.add(material)
        assert int(p.port_present.sum()) == 1
        interference = MATERIALS[material].interference_m
        if interference > 0:  # a press fit: the socket is narrower than the connector across x
            np.testing.assert_allclose(p.hole_half[0, 0], PEG - interference)
        else:
            assert p.hole_half[0, 0] > PEG
        # the believed port sits on the chamfer, at the difficulty's distance, never on the axis
        np.testing.assert_allclose(np.hypot(*p.belief_error[0, :2]), FAMILY_DIFFICULTIES["medium"].belief_m)
    assert seen == {0, 1, 2}


@pytest.mark.parametrize("difficulty", ["easy", "medium", "hard"])
def test_recovery_moves_the_fixture_beyond_the_chamfer_during_the_approach(difficulty):
    for i in range(20):
        p = draw("recovery", difficulty, i).params
        np.testing.assert_allclose(np.linalg.norm(p.shift), FAMILY_DIFFICULTIES[difficulty].recovery_shift_m)
        assert p.shift[2] == 0 and SHIFT_WINDOW_S[0] <= p.shift_time_s <= SHIFT_WINDOW_S[1]
        assert np.linalg.norm(p.shift) > p.chamfer.max()  # past the capture range: a blind source misses


def test_a_paired_instance_keeps_the_geometry_and_changes_only_the_instruction():
    base = draw("binding", "hard", 5)
    other = sample_instance(instance_rng(7, 99), "binding", "hard", instance=base, counterfactual="wrong_object")
    for name, x, y in zip(base.params._fields, base.params, other.params):
        if name not in ("instruction_tokens", "instruction_valid"):
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert not bool(other.params.instruction_valid) and other.text != base.text


def test_bad_family_difficulty_or_scene_name_the_field():
    with pytest.raises(ValueError, match="family must be one of"):
        draw("colour", "easy")
    with pytest.raises(ValueError, match="difficulty must be one of"):
        draw("binding", "extreme")
    from envs.scene import SceneConfig
    with pytest.raises(ValueError, match="scene.num_ports must be 6"):
        draw("binding", "easy", scene=SceneConfig(num_ports=3))


def test_stacking_keeps_integers_and_casts_floats():
    batch = stack_instances([draw("binding", "easy", i) for i in range(3)])
    assert batch.port_pos.shape == (3, FAMILY_SCENE.num_ports, 3) and batch.port_pos.dtype == np.float32
    assert batch.target_port.dtype == np.int32 and batch.port_present.dtype == np.bool_
    assert math.isinf(float(stack_instances([draw("binding", "easy")]).shift_time_s[0]))


@pytest.fixture(scope="module")
def smallest_sweep(tmp_path_factory):
    from experiments import families
    out = tmp_path_factory.mktemp("families")
    settings = families.FamiliesSettings(trials=1, matrix_trials=1, chunk=64)
    tables = families.run(settings, out, progress=False)
    return settings, out, tables


def test_each_family_separates_the_oracle_from_the_nonsemantic_shield(smallest_sweep):
    _, out, (table, matrix) = smallest_sweep
    assert (out / "families.md").exists() and (out / "material_matrix.md").exists()
    overall = {row[0]: row for row in table.rows if row[1] == "all"}
    assert set(overall) == set(language.FAMILIES)
    for family, row in overall.items():
        b, c = (int(v) for v in row[7].split(",")[0].split("/"))
        assert b > c, f"{family}: the oracle should insert where the nonsemantic shield fails ({row})"


def test_the_material_matrix_needs_the_right_regime(smallest_sweep):
    _, _, (_, matrix) = smallest_sweep
    # each material: the diagonal (its own regime) inserts at least as often as every other regime
    from paco_jax.constants import MATERIAL_REGIME
    for m, row in enumerate(matrix.rows):
        rates = [float(cell.split()[0]) for cell in row[3:]]
        own = MATERIAL_REGIME[m]
        assert rates[own] > 0 and all(rates[own] > r for i, r in enumerate(rates) if i != own), row


def test_a_finished_sweep_resumes_from_its_chunks(smallest_sweep):
    from experiments import families
    settings, out, (table, _) = smallest_sweep
    again, _ = families.run(settings, out, progress=False)
    assert again.rows == table.rows
