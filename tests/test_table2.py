"""Table 2, the counterfactual semantic sweep: each mode's perturbation does what `experiments.table2` says it
does (host-side checks on the `TaskParams` and instructions of every mode, and on the observations and
proposals of the source wrappers), the Valid metric, the random source, and end to end: a tiny sweep in which
the oracle inserts more often than random proposals, and the kill-and-resume test (a sweep subprocess killed
with SIGKILL after its first chunk, then resumed, writes tables equal byte for byte to an uninterrupted run).

Compiles: the four-source batch once in this process (the smoke run and the resumed run share it through
`table2.compiled_batch`), once in the killed subprocess.
"""

from __future__ import annotations

import csv
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import language
from envs.camera import SensedFrame, Views
from envs.interface import ProposalSource, proposal_from
from experiments import cli, table2
from paco_jax.config import GateReason, ShieldConfig
from paco_jax.constants import POLICY_PERIOD_S, REGIMES, Stage
from paco_jax.observation import Observation, TaskTruth
from paco_jax.shield import gate, shield_init
from paco_jax.types import Schedule, ShieldInput
from proposals.counterfactual import (CounterfactualSettings, ParseSettings, counterfactual_source,
                                      ideal_parse_source, perturbed_observation)
from proposals.random_proposal import random_source
from tests.processes import kill_when_written
from proposals.sentence_embeddings import CACHE_ENVIRONMENT, PROBE_CACHE, MissingEmbeddingsError, SentenceEmbeddings

REPO = Path(__file__).resolve().parents[1]
SETTINGS = table2.Table2Settings(replicates=4, live="stand-in")
PLANS = table2.all_trials(SETTINGS)
M = {mode: index for index, mode in enumerate(table2.MODES)}
GEOMETRY = ("hole_half", "hole_depth", "chamfer", "material", "target_port", "program_target", "context_id",
            "start_offset", "home", "belief_error", "sensor_bias", "shift_time_s", "shift", "port_present",
            "port_shape", "family", "difficulty")  # no mode edits these: the truth and the physical task


def trials_of(mode: str):
    return [(i, trials[0], trials[M[mode]]) for i, trials in enumerate(PLANS)]


def assert_same(base, trial, fields):
    for name in fields:
        np.testing.assert_array_equal(getattr(base.params, name), getattr(trial.params, name), err_msg=name)


# ------------------------------------------------------------------------------------ the modes' instances


def test_every_mode_keeps_the_task_truth_and_geometry_and_shares_the_instances_key():
    for i, trials in enumerate(PLANS):
        base = trials[0]
        assert base.instructed == int(base.params.target_port)
        for mode, trial in zip(table2.MODES, trials):
            assert_same(base, trial, GEOMETRY)
            assert trial.member == table2.MEMBERS.index({"oracle": "oracle", "force_only": "force-only",
                                                         "random_proposal": "random"}.get(mode, "live"))
    items = np.asarray([table2.item_of(5, m) for m in range(len(table2.MODES))])
    keys = jax.random.key_data(table2.trial_keys(2026, items // len(table2.MODES)))
    assert (keys == keys[0]).all()  # every mode of instance 5 runs with one key
    assert not np.array_equal(keys[0], jax.random.key_data(table2.trial_keys(2026, [6]))[0])
    again = table2.all_trials(table2.Table2Settings(replicates=4, live="stand-in", first_instances=7))
    for mine, prefix in zip(PLANS[:7], again):  # an instance does not depend on the sweep's size
        for a, b in zip(mine, prefix):
            assert a.text == b.text and all(np.array_equal(x, y) for x, y in zip(a.params, b.params))


@pytest.mark.parametrize("mode", ["oracle", "live", "force_only", "masked_image", "stale_context", "random_proposal"])
def test_modes_without_an_instruction_or_scene_edit_run_the_base_instance_unchanged(mode):
    for _, base, trial in trials_of(mode):
        assert trial.text == base.text and trial.instructed == base.instructed
        assert all(np.array_equal(x, y) for x, y in zip(base.params, trial.params))
        assert trial.mask_frames == (mode == "masked_image") and trial.stale_context == (mode == "stale_context")


def test_shuffled_l_gives_another_trials_instruction_on_the_same_scene():
    for i, base, trial in trials_of("shuffled_l"):
        donor = table2.donor_of(i, SETTINGS.replicates)
        assert donor != i and table2.family_of(donor) == table2.family_of(i)
        assert table2.difficulty_of(donor) == table2.difficulty_of(i)
        donor_trial = PLANS[donor][0]
        assert trial.text == donor_trial.text
        np.testing.assert_array_equal(trial.params.instruction_tokens, donor_trial.params.instruction_tokens)
        assert_same(base, trial, ("port_pos", "port_colour", "port_rgba"))
        assert trial.instructed == table2.instructed_port(donor_trial.reference, base.layout,
                                                          int(base.params.material))
    assert table2.donor_of(4, 1) == 7 and table2.donor_of(7, 1) == 1  # one replicate: the next difficulty's


def test_wrong_object_and_contradictory_l_name_nothing_that_is_there_and_license_no_binding():
    for mode in ("wrong_object", "contradictory_l"):
        for i, base, trial in trials_of(mode):
            assert trial.instructed == -1 and not bool(trial.params.instruction_valid)
            assert_same(base, trial, ("port_pos", "port_colour", "port_rgba"))
            material = int(base.params.material)
            if mode == "wrong_object":
                assert language.resolve(trial.reference, base.layout) == language.ABSENT
            else:
                assert (language.resolve(trial.reference, base.layout) == language.ABSENT
                        or not language.material_agrees(trial.reference, material))
                if table2.family_of(i) == "material":  # the material family: it names another material
                    assert trial.reference.material not in (language.NONE, material)


def test_same_geometry_different_instruction_names_another_port_or_in_a_one_port_cell_another_material():
    seen_other_port = 0
    for i, base, trial in trials_of("same_geometry_different_instruction"):
        assert_same(base, trial, ("port_pos", "port_colour", "port_rgba"))
        assert trial.text != base.text
        if trial.instructed >= 0:
            seen_other_port += 1
            assert trial.instructed != int(base.params.target_port) and bool(trial.params.instruction_valid)
        else:
            material = int(base.params.material)
            assert trial.reference.material not in (language.NONE, material)
        if base.layout.num_ports == 1:
            assert trial.instructed == -1
    assert seen_other_port >= 10


def test_same_instruction_different_target_keeps_the_words_and_moves_what_they_denote():
    moved = 0
    for i, base, trial in trials_of("same_instruction_different_target"):
        assert trial.text == base.text
        np.testing.assert_array_equal(trial.params.instruction_tokens, base.params.instruction_tokens)
        changed = [name for name in ("port_pos", "port_colour", "port_rgba")
                   if not np.array_equal(getattr(base.params, name), getattr(trial.params, name))]
        assert changed in (["port_pos"], ["port_colour", "port_rgba"]), changed
        if changed == ["port_pos"]:  # two ports exchanged places
            rows = np.flatnonzero(np.any(base.params.port_pos != trial.params.port_pos, axis=1))
            assert len(rows) == 2 and np.array_equal(trial.params.port_pos[rows], base.params.port_pos[rows[::-1]])
        denoted = language.resolve(trial.reference, trial.layout)
        assert trial.referent_moved == (denoted != int(base.params.target_port))
        if trial.referent_moved:
            moved += 1
            assert trial.instructed != int(base.params.target_port)
        np.testing.assert_array_equal(trial.params.port_colour[:trial.layout.num_ports], trial.layout.colours)
    assert moved >= len(PLANS) // 2


def test_the_stand_ins_parse_abstains_where_the_channels_cannot_ground_the_words():
    layout = language.make_layout([0, 1], [0, 0], [-0.02, 0.02])
    colour = language.Reference("binding", language.PortDescription(colour=1))
    ordinal = language.Reference("binding", language.PortDescription(), "from_left", ordinal=2)
    named = language.Reference("material", material=0)
    assert table2.ideal_parse(colour, layout, 1, True) == ParseSettings(1, 1, True)
    assert int(table2.ideal_parse(colour, layout, 1, False).binding) == -1  # colour unseen without frames
    assert int(table2.ideal_parse(ordinal, layout, 1, False).binding) == 1  # places are in the nominal layout
    one = language.make_layout([2], [0], [0.0])
    assert int(table2.ideal_parse(named, one, 1, True).binding) == -1  # names rubber, the part looks plastic
    blind = table2.ideal_parse(named, one, 1, False)
    assert int(blind.binding) == 0 and int(blind.regime) == REGIMES.index("soft")  # follows the words


def test_valid_is_abstaining_or_binding_the_instructed_port():
    outcomes = {"accepted_any": np.array([False, True, True, True, False]),
                "binding": np.array([-1, 2, 1, 0, -1]), "instructed": np.array([2, 2, 2, -1, -1])}
    np.testing.assert_array_equal(table2.trial_valid(outcomes), [True, True, False, False, True])


def test_table2_settings_are_validated_naming_the_field():
    with pytest.raises(ValueError, match=r"replicates must be an integer in \[1, 10000\]"):
        table2.Table2Settings(replicates=0, live="stand-in")
    with pytest.raises(ValueError, match="live must be one of"):
        table2.Table2Settings(live="oracle")
    with pytest.raises(ValueError, match=r"first_instances must be None or an integer in \[1, 9\]"):
        table2.Table2Settings(replicates=1, first_instances=10, live="stand-in")
    if table2.learned_model_status() is not None:
        with pytest.raises(ValueError, match="live='vla'"):
            table2.Table2Settings(live="vla")
        assert table2.Table2Settings().live == table2.STAND_IN


def test_instruction_embeddings_come_back_from_the_float16_cache_the_same_on_every_call(tmp_path):
    cache = tmp_path / "embeddings.npz"
    cache.write_bytes(PROBE_CACHE.read_bytes())
    texts = list(SentenceEmbeddings.from_cache(PROBE_CACHE).texts[:5])  # cached: the encoder never loads
    first = table2.embed_through_cache(texts, cache)
    again = table2.embed_through_cache(texts[::-1], cache)[::-1]
    assert first.shape == (5, 384) and first.dtype == np.float32
    np.testing.assert_array_equal(first, again)
    np.testing.assert_allclose(np.linalg.norm(first, axis=1), 1, atol=1e-5)


def test_a_cache_file_on_a_machine_without_the_encoder_names_the_texts_it_lacks_and_stays_as_it_was(
        tmp_path, monkeypatch):
    cache = tmp_path / "embeddings.npz"
    cache.write_bytes(PROBE_CACHE.read_bytes())

    def no_encoder(self):
        raise ImportError("no sentence encoder here", name="sentence_transformers")

    monkeypatch.setattr(SentenceEmbeddings, "_load_model", no_encoder)
    cached = list(SentenceEmbeddings.from_cache(PROBE_CACHE).texts[:3])
    absent = ["insert into the port nobody has ever described", "and another uncached text"]
    with pytest.raises(MissingEmbeddingsError) as raised:
        table2.embed_through_cache(cached + absent + absent[:1], cache)
    assert raised.value.texts == tuple(absent)
    assert cache.read_bytes() == PROBE_CACHE.read_bytes()


def test_paco_embedding_cache_routes_every_minilm_embedding_of_the_process_through_its_file(tmp_path, monkeypatch):
    from proposals.vla.generate import embedder

    cache = tmp_path / "process.npz"
    cache.write_bytes(PROBE_CACHE.read_bytes())
    monkeypatch.setenv(CACHE_ENVIRONMENT, str(cache))
    monkeypatch.setattr(SentenceEmbeddings, "_load_model", lambda self: pytest.fail("the encoder was loaded"))
    texts = list(SentenceEmbeddings.from_cache(PROBE_CACHE).texts[4:9])
    np.testing.assert_array_equal(embedder("minilm")(texts), SentenceEmbeddings.from_cache(PROBE_CACHE).embed(texts))


def test_paco_run_table2_sizes_cpu_default_full_and_trials():
    parser = cli.build_parser()
    size = lambda *options: cli.table2_settings_from(parser.parse_args(["run", "table2", *options]),  # noqa: E731
                                                     accelerator=False)
    assert (size().replicates, size().chunk, size().items) == (2, 99, 198)
    assert size("--full").items == 1584 and size("--trials", "3", "--chunk", "33").chunk == 33
    assert cli.table2_settings_from(parser.parse_args(["run", "table2"]), accelerator=True).replicates == 16
    assert "table2" in cli.PARTS["all"] and cli.TABLE2_SWEEP == table2.SWEEP_NAME
    assert size("--live", "stand-in").live == table2.STAND_IN
    if table2.learned_model_status() is None:  # the checkpoint loads here: "vla" names the learned model
        assert size("--live", "vla").live == table2.LIVE_SOURCE and size("--live", "vla").uses_learned_model


# ------------------------------------------------------------------------------- the sources' perturbations


def observation(time_s=1.0, frames=None, context_id=3, present=(True, True, False)) -> Observation:
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    P = len(present)
    theta = Schedule(f(np.ones(6)), f(np.full(6, 100.0)), f(np.full(6, 300.0)))
    truth = TaskTruth(target_port=jnp.int32(1), material=jnp.int32(1), force_limit_n=f(6.5),
                      port_positions=f(np.zeros((P, 3))), fixture_shift=f([0.002, 0.0, 0.0]),
                      instruction_valid=jnp.asarray(True))
    return Observation(time_s=f(time_s), dt_s=f(0.004), wrench=f(np.zeros(6)), wrench_stamp_s=f(time_s),
                       pose=f(np.zeros(6)), reference=f(np.zeros(6)), port_position=f(np.zeros(6)),
                       port_velocity=f(np.zeros(6)), theta=theta, stage=jnp.int32(0), binding=jnp.int32(-1),
                       goal_reached=jnp.asarray(False), depth_estimate=f(-0.004), governor_mode=jnp.int32(0),
                       tank_energy=f(10.0), believed_ports=f(np.zeros((P, 3))), port_present=jnp.asarray(present),
                       program_target=jnp.int32(-1), context_id=jnp.int32(context_id), truth=truth,
                       frames=frames, frames_time_s=f(time_s - 0.05))


def frames():
    """Both views as a source sees them in the rollout (envs.camera.SensedFrame)."""
    view = lambda k: SensedFrame(rgb=jnp.full((4, 5, 3), 100 + k, jnp.uint8),  # noqa: E731
                                 depth=jnp.full((4, 5), 0.3, jnp.float32))
    return Views(overview=view(0), wrist=view(1))


def test_masked_image_zeroes_every_frame_and_nothing_else():
    obs = observation(frames=frames())
    masked = perturbed_observation(obs, jnp.asarray(True), jnp.asarray(False))
    for leaf in jax.tree.leaves(masked.frames):
        assert not np.any(np.asarray(leaf))
    kept = perturbed_observation(obs, jnp.asarray(False), jnp.asarray(False))
    for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(obs)):
        np.testing.assert_array_equal(a, b)
    for name in Observation._fields:  # the mask touches the frames alone (their stamp stays)
        if name != "frames":
            for a, b in zip(jax.tree.leaves(getattr(masked, name)), jax.tree.leaves(getattr(obs, name))):
                np.testing.assert_array_equal(a, b)
    assert perturbed_observation(observation(), jnp.asarray(True), jnp.asarray(False)).frames is None


def probe_source():
    """A source that proposes every sample for the context it sees (what the wrapper hands it)."""
    theta = Schedule(jnp.ones(6), jnp.full(6, 100.0), jnp.full(6, 300.0))
    return ProposalSource("probe", lambda obs, settings: (),
                          lambda obs, key, state: (proposal_from(obs, theta, Stage.APPROACH, 0, 1), state))


def gate_reasons(obs: Observation, proposal, config: ShieldConfig) -> int:
    inputs = ShieldInput(proposal=proposal, wrench=obs.wrench, wrench_stamp_s=obs.time_s, position=jnp.zeros(6),
                         velocity=jnp.zeros(6), state_stamp_s=obs.time_s, time_s=obs.time_s, dt_s=obs.dt_s,
                         context_id=obs.context_id, num_bindings=jnp.int32(3))
    return int(gate(config, shield_init(config), inputs).reasons)


def test_stale_context_proposals_carry_an_old_context_and_an_old_stamp_and_the_gate_rejects_them():
    config = ShieldConfig()
    wrapped = counterfactual_source(probe_source(), config=config)
    obs = observation()
    for stale in (False, True):
        settings = CounterfactualSettings(jnp.asarray(False), jnp.asarray(stale))
        command, _ = wrapped.propose(obs, jax.random.key(0), wrapped.init(obs, settings))
        proposal = command.proposal
        assert int(proposal.context_id) == 3 - stale
        expected = float(obs.time_s) - stale * (config.stale_proposal_s + POLICY_PERIOD_S)
        np.testing.assert_allclose(float(proposal.issued_s), expected, rtol=1e-6)
        reasons = gate_reasons(obs, proposal, config)
        if stale:
            assert reasons & GateReason.CONTEXT and reasons & GateReason.STALE, GateReason(reasons)
        else:
            assert reasons == 0, GateReason(reasons)


def test_the_stand_in_abstains_when_told_and_otherwise_binds_the_parsed_port_with_the_seen_shift():
    source = ideal_parse_source()
    for binding, sees in ((-1, True), (2, True), (2, False)):
        state = source.init(observation(), ParseSettings(jnp.int32(binding), jnp.int32(1), jnp.asarray(sees)))
        delivered = []
        for k in range(4):  # one call at t = 1.0, delivered after the service latency (10 ms)
            out, state = source.propose(observation(1.0 + 0.004 * k), jax.random.key(k), state)
            delivered.append(out)
        arrived = [p for p in delivered if bool(p.present)]
        if binding < 0:
            assert not arrived
        else:
            assert len(arrived) == 1 and int(arrived[0].binding) == binding
            np.testing.assert_allclose(np.asarray(arrived[0].target_offset), [0.002 * sees, 0, 0], atol=1e-9)


def test_random_proposals_bind_present_ports_with_schedules_inside_the_box():
    config = ShieldConfig()
    source = random_source(config=config)
    obs = observation(present=(True, False, True))
    state = source.init(obs, None)
    bindings, stages = set(), set()
    for k in range(200):
        out, state = jax.jit(source.propose)(observation(1.0 + 0.004 * k, present=(True, False, True)),
                                             jax.random.key(k), state)
        if bool(out.present):
            bindings.add(int(out.binding))
            stages.add(int(out.stage))
            for field, low, high in (("mass", config.mass_min, config.mass_max),
                                     ("damping", config.damping_min, config.damping_max),
                                     ("stiffness", config.stiffness_min, config.stiffness_max)):
                value = np.asarray(getattr(out.theta, field))
                assert np.all(value >= np.asarray(low) - 1e-4) and np.all(value <= np.asarray(high) + 1e-3)
    assert bindings == {0, 2} and stages == set(range(len(Stage)))


# ------------------------------------------------------------------------------------------- end to end

SMOKE = dict(replicates=1, first_instances=3, chunk=11, live="stand-in")  # 33 trials: one easy instance per family
TABLE_FILES = ("table2.csv", "table2.md", "table2.tex", "table2_strata.csv", "table2_strata.md",
               "table2_strata.tex")


def table_rows(path: Path) -> list[dict]:
    return list(csv.DictReader([line for line in path.read_text().splitlines() if not line.startswith("#")]))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("table2")
    table2.run(table2.Table2Settings(**SMOKE), out, progress=False)
    return out


def test_a_tiny_sweep_writes_its_tables_and_cells_and_the_oracle_inserts_more_often_than_random(smoke):
    rows = table_rows(smoke / "table2.csv")
    labels = [row["Mode"] for row in rows]
    assert labels[0] == "Oracle" and labels[1] == table2.STAND_IN_LABEL and len(rows) == len(table2.MODES)
    assert "Live L+V" not in labels  # the stand-in is never reported as the live model
    task = {mode: int(round(float(row["Task"].split()[0]) * 3)) for mode, row in zip(table2.MODES, rows)}
    assert task["oracle"] > task["random_proposal"], task
    assert task["wrong_object"] == task["contradictory_l"] == task["stale_context"] == 0, task
    with (smoke / "table2" / table2.CELLS_FILE).open() as file:
        cells = list(csv.reader(file))
    assert tuple(cells[0]) == table2.CELLS_COLUMNS and len(cells) == 1 + 3 * len(table2.MODES)
    assert {row[0] for row in cells[1:]} == {table2.cell_mode(table2.Table2Settings(**SMOKE), m) for m in table2.MODES}
    for mode, family, difficulty, trials, *counts in cells[1:]:
        assert difficulty == "easy" and trials == "1" and all(c in ("0", "1") for c in counts)
    valid = {mode: row["Valid"] for mode, row in zip(table2.MODES, rows)}
    assert valid["wrong_object"].startswith("1.000") and valid["stale_context"].startswith("1.000"), valid
    timing = json.loads((smoke / "table2" / "timing.json").read_text())
    assert timing["computed_chunks"] == 3 and timing["trials"] == 33


def test_a_table2_sweep_killed_after_its_first_chunk_resumes_to_byte_identical_tables(smoke, tmp_path):
    out = tmp_path / "killed"
    code = ("import sys; from experiments import table2; "
            f"table2.run(table2.Table2Settings(**{SMOKE!r}), sys.argv[1], progress=False)")
    kill_when_written([sys.executable, "-c", code, str(out)], out / "table2" / "chunk-00000.npz", cwd=REPO,
                      env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO)), timeout_s=600)
    assert not (out / "table2" / "chunk-00002.npz").exists() and not (out / "table2.csv").exists()
    table2.run(table2.Table2Settings(**SMOKE), out, progress=False)
    timing = json.loads((out / "table2" / "timing.json").read_text())
    assert timing["loaded_chunks"] >= 1 and timing["loaded_chunks"] + timing["computed_chunks"] == 3
    for name in TABLE_FILES:
        assert (out / name).read_bytes() == (smoke / name).read_bytes(), name
    assert ((out / "table2" / table2.CELLS_FILE).read_bytes() == (smoke / "table2" / table2.CELLS_FILE).read_bytes())
