"""Table 3 (experiments/table3.py): its settings, its rows and one real run.

* Settings: sizes, the chunk dividing both groups, the checkpoints and the time limit are checked naming the
  field; items are condition-major (group A's conditions, then group B's).
* Rows: the PaCo rows are the learned proposal model ("paco-vla", not privileged) and the oracle script is a
  reference row of its own (privileged), never labelled PaCo-VLA; the oracle has no paper value; the table is
  built from the outcomes as given (McNemar against the PaCo-VLA row on the same instances).
* End to end (the one real run, kept in the CI suite, 3-5 min): `table3.run` on one instance per
  condition, 2 s trials: every condition rolls out (12 chunks), the tables are written, the oracle reaches
  contact, and at trace time neither the learned source nor the direct policies' sensing and projection
  were handed `Observation.truth`, while the oracle was.
"""

import csv
import json

import numpy as np
import pytest

from envs.insertion import Failure
from experiments import table3
from experiments.table3 import GROUPS, Table3Settings
from paco_jax.config import ShieldConfig
from proposals.direct import engine


def fake_checkpoints(folder):
    for policy in ("dp", "act", "octo", "openvla"):
        (folder / f"{policy}.safetensors").write_bytes(b"x")
    return str(folder)


def test_table3_settings_check_sizes_checkpoints_and_time_and_lay_items_out_condition_major(tmp_path):
    checkpoints = fake_checkpoints(tmp_path)
    settings = Table3Settings(openvla_trials=4, matrix_trials=2, chunk=2, checkpoints=checkpoints)
    assert settings.items == 4 * len(GROUPS["openvla"]) + 2 * len(GROUPS["matrix"]) == 32
    plans = [settings.item_plan(i) for i in range(settings.items)]
    assert plans[:5] == [("openvla", "openvla", 0), ("openvla", "openvla", 1), ("openvla", "openvla", 2),
                         ("openvla", "openvla", 3), ("openvla", "openvla+proj", 0)]
    assert plans[8:16] == [("openvla", "paco", i) for i in range(4)] + [("openvla", "oracle", i) for i in range(4)]
    assert plans[16:18] == [("matrix", "dp", 0), ("matrix", "dp", 1)] and plans[-1] == ("matrix", "oracle", 1)
    with pytest.raises(ValueError, match="chunk .* must divide matrix_trials"):
        Table3Settings(openvla_trials=4, matrix_trials=3, chunk=2, checkpoints=checkpoints)
    with pytest.raises(ValueError, match="max_time_s must be None or in"):
        Table3Settings(openvla_trials=2, matrix_trials=2, chunk=2, checkpoints=checkpoints, max_time_s=0.01)
    (tmp_path / "octo.safetensors").unlink()
    with pytest.raises(ValueError, match="octo.safetensors"):
        Table3Settings(openvla_trials=4, matrix_trials=2, chunk=2, checkpoints=checkpoints)


def test_paco_run_table3_sizes_cpu_default_full_and_trials_and_its_place_in_all(capsys, tmp_path):
    from experiments import cli
    parser = cli.build_parser()
    size = lambda *options: cli.table3_settings_from(parser.parse_args(["run", "table3", *options]))  # noqa: E731
    default = size()
    assert (default.openvla_trials, default.matrix_trials, default.chunk, default.items) == (24, 24, 24, 288)
    full = size("--full")
    assert (full.openvla_trials, full.matrix_trials, full.chunk) == (1200, 144, 48)
    assert (size("--trials", "6").items, size("--trials", "6").chunk, size("--trials", "6", "--chunk", "3").chunk) == (
        72, 6, 3)
    in_all = cli.table3_settings_from(parser.parse_args(["run", "all", "--trials", "6"]))  # --trials is not table3's
    assert in_all.openvla_trials == 24 and cli.PARTS["all"][-2:] == ("table2", "table3")
    with pytest.raises(SystemExit) as exit_info:  # refused before any table runs
        cli.main(["run", "table3", "--trials", "6", "--chunk", "4", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "chunk (4) must divide openvla_trials (6)" in capsys.readouterr().err


def test_the_paco_rows_are_the_learned_model_and_the_oracle_a_privileged_reference_row():
    paco, oracle = table3.shielded_members(ShieldConfig())
    assert list(table3.SHIELDED) == ["paco", "oracle"]
    assert paco.name.startswith("paco-vla") and not paco.privileged
    assert oracle.name.startswith("oracle") and oracle.privileged
    assert not engine.DIRECT_SOURCE.privileged
    assert "PaCo-VLA" in table3.condition_label("paco")
    assert "VLA" not in table3.condition_label("oracle") and "privileged" in table3.condition_label("oracle")
    assert all(group_conditions[-2:] == ("paco", "oracle") for group_conditions in GROUPS.values())


def test_the_table_reports_the_outcomes_it_is_given_against_the_paco_vla_row(tmp_path):
    settings = Table3Settings(openvla_trials=2, matrix_trials=2, chunk=2, checkpoints=fake_checkpoints(tmp_path))
    n = settings.items
    success = np.zeros(n, bool)
    for item in range(n):  # the oracle inserts everything, PaCo-VLA its first instance, no direct policy anything
        group, condition, instance = settings.item_plan(item)
        success[item] = condition == "oracle" or (condition == "paco" and instance == 0)
    outcomes = {"success": success, "safety_success": np.ones(n, bool),
                "failure": np.where(success, Failure.NONE, Failure.TIMEOUT).astype(np.int32),
                "hard_events": np.zeros(n, np.int32), "part_overload": np.zeros(n, bool),
                "peak_force": np.full(n, 2.0), "peak_held_force": np.full(n, 1.0)}
    rows = {(row[0], row[1]): row for row in table3.table3(settings, outcomes).rows}
    assert len(rows) == len(settings.conditions)
    oracle = rows[(table3.GROUP_TITLES["matrix"], table3.condition_label("oracle"))]
    assert oracle[3].startswith("1.000") and oracle[5] == "1/0, p=1.000" and oracle[9] == "- (no such row)"
    paco = rows[(table3.GROUP_TITLES["matrix"], table3.condition_label("paco"))]
    assert paco[3].startswith("0.500") and paco[5] == "-" and paco[9] == "0.7361 / 1.000 (N=144)"
    dp = rows[(table3.GROUP_TITLES["matrix"], "DP")]
    assert dp[3].startswith("0.000") and dp[5].startswith("0/1,") and dp[10] == "timeout 2"


def test_table3_runs_every_condition_end_to_end_and_no_sensed_source_sees_the_truth(tmp_path, monkeypatch):
    """One instance per condition and group (a binding instance, easy), 2 s trials, the committed
    checkpoints: one real rollout per condition (171-283 s measured on the shared 2-core VM at load 2-7; two
    compiles: the direct closed loop and the shielded switch). The oracle reaches contact in both groups (a
    real plant)."""
    seen = {"paco": [], "oracle": [], "sensing": [], "projection": []}

    def spying(source, key):
        def propose(obs, rng, state):
            seen[key].append(obs.truth is None)
            return source.propose(obs, rng, state)
        return source._replace(propose=propose)

    members = table3.shielded_members
    monkeypatch.setattr(table3, "shielded_members",
                        lambda shield: tuple(spying(s, k) for s, k in zip(members(shield), ("paco", "oracle"))))
    sense, project = engine.sensed_proprio, engine.project_pose_delta

    def sensed_proprio(obs):
        seen["sensing"].append(obs.truth is None)
        return sense(obs)

    def project_pose_delta(delta, obs, *args):
        seen["projection"].append(obs.truth is None)
        return project(delta, obs, *args)

    monkeypatch.setattr(engine, "sensed_proprio", sensed_proprio)
    monkeypatch.setattr(engine, "project_pose_delta", project_pose_delta)
    table3._engine.cache_clear()
    table3._shielded_rollout.cache_clear()
    try:
        settings = Table3Settings(openvla_trials=1, matrix_trials=1, chunk=1, max_time_s=2.0)
        table = table3.run(settings, tmp_path, progress=False)
    finally:
        table3._engine.cache_clear()
        table3._shielded_rollout.cache_clear()
    assert seen["paco"] and all(seen["paco"]), "the learned source was handed the truth"
    assert seen["oracle"] and not any(seen["oracle"]), "the privileged oracle should get the truth"
    assert seen["sensing"] and all(seen["sensing"]) and seen["projection"] and all(seen["projection"])
    assert len(table.rows) == len(settings.conditions) == 12
    assert [row[2] for row in table.rows] == ["1"] * 12
    oracle_peaks = [float(row[7]) for row in table.rows if row[1] == table3.condition_label("oracle")]
    assert len(oracle_peaks) == 2 and min(oracle_peaks) > 1.0, oracle_peaks
    with (tmp_path / "table3.csv").open() as file:
        written = [row for row in csv.reader(line for line in file if not line.startswith("#"))]
    assert written[0] == table3.COLUMNS and len(written) == 13
    timing = json.loads((tmp_path / "table3" / "timing.json").read_text())
    assert timing["computed_chunks"] == 12 and timing["policy_s"] > 0
    print("\n" + table.markdown())
