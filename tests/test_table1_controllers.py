"""Table 1 (bottom) through the `paco` CLI: a smoke run of `paco run table1` (both halves; the table's shape,
the oracle script with zero passivity and contract violations), matched trials (the same instance and key for every
controller, independent of chunking), and the kill-and-resume test: a `paco run controllers` subprocess
killed with SIGKILL after its first chunk file appears, then run again to completion, writes table files
equal byte for byte to those of the uninterrupted run.

Compiles: the all-controller batch once in this process (shared by the smoke run and the resumed run through
`controllers.compiled_batch`), once in the killed subprocess.
"""

import csv
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from envs.families import FAMILY_SCENE
from experiments import cli, controllers
from tests.processes import kill_when_written
from proposals import DISPLAY_NAMES, TABLE1_CONTROLLERS

REPO = Path(__file__).resolve().parents[1]
TRIALS, CHUNK = 3, 8  # 21 rollouts in chunks of 8: the last chunk is padded with 3 repeats
RUN_OPTIONS = ["--trials", str(TRIALS), "--chunk", str(CHUNK), "--device", "cpu"]
CONTRACT_OPTIONS = ["--n", "64", "--scale-n", "0", "--sequences", "0"]
TABLE_FILES = ("table1_bottom.csv", "table1_bottom.md", "table1_bottom.tex")


def run_cli(argv) -> int:
    """`paco ...` in this process; `--device cpu` sets JAX_PLATFORMS for later children, so it is restored."""
    previous = os.environ.get("JAX_PLATFORMS")
    try:
        return cli.main(argv)
    finally:
        if previous is None:
            os.environ.pop("JAX_PLATFORMS", None)
        else:
            os.environ["JAX_PLATFORMS"] = previous


def table_rows(folder: Path) -> list[dict]:
    lines = [line for line in (folder / "table1_bottom.csv").read_text().splitlines() if not line.startswith("#")]
    return list(csv.DictReader(lines))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """`paco run table1` at a small size: (output folder, printed text, wall seconds)."""
    out = tmp_path_factory.mktemp("table1")
    started = time.perf_counter()
    assert run_cli(["run", "table1", *RUN_OPTIONS, *CONTRACT_OPTIONS, "--out", str(out)]) == 0
    return out, time.perf_counter() - started


def test_paco_run_table1_prints_and_writes_both_halves_with_the_bottoms_shape(smoke, capsys):
    out, _ = smoke
    for name in ("table1_top", "table1_bottom"):
        for suffix in ("csv", "md", "tex"):
            assert (out / f"{name}.{suffix}").stat().st_size > 0
    rows = table_rows(out)
    assert [row["Controller"] for row in rows] == [DISPLAY_NAMES[name] for name in TABLE1_CONTROLLERS]
    assert list(rows[0]) == controllers.COLUMNS
    assert all(row["N"] == str(TRIALS) for row in rows)
    for row in rows:
        for column in ("Task", "Safe", "Viol.", "Contract"):
            rate, interval = row[column].split(" ", 1)
            low, high = (float(v) for v in interval.strip("[]").split(", "))
            assert 0 <= low <= float(rate) <= high <= 1, (row["Controller"], column, row[column])
    by_name = dict(zip(TABLE1_CONTROLLERS, rows))
    assert by_name["oracle"]["Task vs Oracle: b/c, exact McNemar"] == "-"
    for name in TABLE1_CONTROLLERS[:-1]:
        b, rest = by_name[name]["Task vs Oracle: b/c, exact McNemar"].split("/", 1)
        c, p = rest.split(", ")
        assert int(b) + int(c) <= TRIALS and p.startswith("p=")
    assert by_name["fixed-admittance"]["Paper Task / Safe / Viol."] == "0.000 / 0.979 / 0.000"
    assert by_name["nonsemantic"]["Paper Task / Safe / Viol."] == "-"
    provenance = {row[0]: row[1] for row in csv.reader((out / "table1_bottom.csv").read_text().splitlines())
                  if row and row[0].startswith("#")}
    assert provenance["# seed"] == "2026" and provenance["# git"] and provenance["# device"].startswith("cpu")
    assert "# utc" not in provenance and "# command" not in provenance  # no wall clock in the table files
    timing = json.loads((out / "table1_bottom" / "timing.json").read_text())
    assert timing["computed_chunks"] == 3 and timing["loaded_chunks"] == 0 and len(timing["chunk_s"]) == 3
    assert 0 <= timing["compile_s"] <= timing["total_s"] and timing["compile_share"] is not None


def test_the_oracle_script_has_zero_passivity_and_zero_contract_violations_under_the_full_shield(smoke):
    oracle = dict(zip(TABLE1_CONTROLLERS, table_rows(smoke[0])))["oracle"]
    assert oracle["Viol."].startswith("0.000 [") and oracle["Contract"].startswith("0.000 ["), oracle


def test_matched_trials_share_instances_and_keys_across_controllers_and_chunkings():
    scene = FAMILY_SCENE
    tasks = controllers.trial_tasks(2026, 7, scene)
    again = controllers.trial_tasks(2026, 7, scene)
    fewer = controllers.trial_tasks(2026, 4, scene)  # a prefix of the instances is the same instances
    for full, same, prefix in zip(jax.tree.leaves(tasks), jax.tree.leaves(again), jax.tree.leaves(fewer)):
        np.testing.assert_array_equal(full, same)
        np.testing.assert_array_equal(full[:4], prefix)
    assert [controllers.family_of(i) for i in range(6)] == ["binding", "material", "recovery"] * 2
    assert [controllers.difficulty_of(i) for i in range(9)] == ["easy"] * 3 + ["medium"] * 3 + ["hard"] * 3
    np.testing.assert_array_equal(tasks.family, [0, 1, 2, 0, 1, 2, 0])
    other_seed = controllers.trial_tasks(2027, 7, scene)
    assert not np.array_equal(tasks.start_offset, other_seed.start_offset)
    keys = jax.random.key_data(controllers.trial_keys(2026, [0, 1, 5]))
    np.testing.assert_array_equal(keys[2], jax.random.key_data(controllers.trial_keys(2026, [5]))[0])
    assert not np.array_equal(keys[0], keys[1])
    assert controllers.item_of(5, 2, 7) == 37  # instance-major: a chunk holds whole matched sets


def test_controller_settings_are_validated_naming_the_field():
    with pytest.raises(ValueError, match=r"trials must be an integer in \[1, 1000000\]"):
        controllers.ControllerSettings(trials=0)
    with pytest.raises(ValueError, match=r"chunk must be an integer in \[1, 1000000\]"):
        controllers.ControllerSettings(chunk=0)
    with pytest.raises(ValueError, match="seed must be an integer"):
        controllers.ControllerSettings(seed=-1)
    with pytest.raises(ValueError, match="unknown \\['pid'\\]"):
        controllers.ControllerSettings(controllers=("oracle", "pid"))
    with pytest.raises(ValueError, match="must not repeat"):
        controllers.ControllerSettings(controllers=("oracle", "oracle"))
    assert controllers.ControllerSettings().controllers == TABLE1_CONTROLLERS
    assert cli.CONTROLLER_SWEEP == controllers.SWEEP_NAME


def test_a_stored_sweep_with_other_settings_is_refused_before_any_work(smoke, capsys):
    out, _ = smoke
    top_written = (out / "table1_top.csv").stat().st_mtime_ns
    with pytest.raises(SystemExit) as exit_info:
        run_cli(["run", "table1", "--trials", "4", "--chunk", str(CHUNK), "--device", "cpu", *CONTRACT_OPTIONS,
                  "--out", str(out)])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert "trials (this run 4, stored 3)" in error and "--fresh" in error
    assert not (out / "table1_bottom" / "chunk-00003.npz").exists()
    assert (out / "table1_top.csv").stat().st_mtime_ns == top_written  # not even the contract half ran


@pytest.mark.slow  # the same resumable sweep (experiments.sweep) is killed and resumed in CI by tests/test_table2.py
def test_a_sweep_killed_after_its_first_chunk_resumes_to_byte_identical_tables(smoke, tmp_path):
    reference, _ = smoke
    out = tmp_path / "killed"
    kill_when_written([sys.executable, "-m", "experiments.cli", "run", "controllers", *RUN_OPTIONS, "--out", str(out)],
                      out / "table1_bottom" / "chunk-00000.npz", cwd=REPO, env=dict(os.environ, JAX_PLATFORMS="cpu"),
                      timeout_s=400)
    finished = sorted(p.name for p in (out / "table1_bottom").glob("chunk-*.npz"))
    assert "chunk-00002.npz" not in finished and not (out / "table1_bottom.csv").exists()
    assert run_cli(["run", "controllers", *RUN_OPTIONS, "--out", str(out)]) == 0
    timing = json.loads((out / "table1_bottom" / "timing.json").read_text())
    assert timing["loaded_chunks"] >= 1 and timing["loaded_chunks"] + timing["computed_chunks"] == 3
    for name in TABLE_FILES:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def view(folder: Path, trial: str, capsys) -> str:
    assert run_cli(["view", "--trial", trial, "--sweep", str(folder / "table1_bottom"), "--no-open", "--no-camera",
                    "--device", "cpu"]) == 0
    return capsys.readouterr().out


def stored_row(folder: Path, controller: str, instance: int) -> dict:
    from experiments.sweep import finished_item

    index = TABLE1_CONTROLLERS.index(controller)
    return finished_item(folder / "table1_bottom", controllers.item_of(instance, index, len(TABLE1_CONTROLLERS)))


def check_view_reruns_the_sweeps_trial(folder: Path, controller: str, instance: int, capsys):
    printed = view(folder, f"{controller}:{instance}", capsys)
    stored = stored_row(folder, controller, instance)
    assert "the rerun matches the sweep's stored outcome bit for bit" in printed, printed
    assert f"samples={int(stored['steps'])}" in printed and f"success={bool(stored['success'])}" in printed
    path = folder / "table1_bottom" / f"trial-{controller}-{instance}.rrd"
    assert f"wrote {path}" in printed and path.stat().st_size > 0


@pytest.mark.slow  # ~200 s; `paco view`'s recording path runs in CI in tests/test_recording.py, its refusals in
# tests/test_cli_view.py
def test_paco_view_replays_one_sweep_trial_bit_for_bit_with_its_records(smoke, capsys):
    check_view_reruns_the_sweeps_trial(smoke[0], "oracle", 1, capsys)


DISCRETE = ("success", "safety_success", "failure", "passivity_violations", "contract_violations")


def check_alone_matches_switch(folder: Path, controller: str):
    """The controller's own source (`proposals.make_source`) over the sweep's instances and keys gives the
    sweep's discrete outcomes. Floats are compared loosely: another program rounds differently, and contact
    transients (the peak lateral force above all) amplify rounding."""
    from envs.rollout import make_batch_rollout
    from proposals import make_source

    env, _, _ = controllers.compiled_batch(TABLE1_CONTROLLERS, controllers.ControllerSettings().env_config)
    tasks = controllers.trial_tasks(2026, TRIALS, env.config.scene)
    alone, _ = make_batch_rollout(env, make_source(controller, env.config.shield))(
        jax.tree.map(jax.numpy.asarray, tasks), controllers.trial_keys(2026, range(TRIALS)))
    for instance in range(TRIALS):
        stored = stored_row(folder, controller, instance)
        for field in DISCRETE:
            assert np.asarray(getattr(alone, field))[instance] == stored[field], (controller, instance, field)
        assert abs(float(alone.depth[instance]) - float(stored["depth"])) < 2e-4, (controller, instance)


# ~150 s a controller on a 2-core CPU: CI runs the learned model's (the switch source's newest member, with the
# camera and the model inside the scan); `-m slow` runs the other seven
@pytest.mark.parametrize("controller", [name if name == "paco-vla" else pytest.param(name, marks=pytest.mark.slow)
                                        for name in TABLE1_CONTROLLERS])
def test_every_controller_alone_gives_the_outcomes_it_has_inside_the_switch_source(smoke, controller):
    check_alone_matches_switch(smoke[0], controller)


@pytest.mark.slow
@pytest.mark.parametrize("controller", TABLE1_CONTROLLERS[:-1])
def test_paco_view_replays_every_controllers_trials_bit_for_bit(smoke, controller, capsys):
    for instance in range(TRIALS):
        check_view_reruns_the_sweeps_trial(smoke[0], controller, instance, capsys)
