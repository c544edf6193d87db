"""`paco view --trial CONTROLLER:INDEX`: every bad ID, sweep folder or output is a clear error (exit 2, the
option named) before anything compiles. The sweep is a manifest written by `open_controller_sweep`, no
rollout; compiling is made to fail the test. The replay itself is tested in tests/test_table1_controllers.py
on a real sweep."""

import pytest

from experiments import cli, controllers, view_trial


@pytest.fixture
def sweep_folder(tmp_path):
    """A started (running) controllers sweep of 5 trials per controller: its manifest, no chunks yet."""
    settings = controllers.ControllerSettings(trials=5, chunk=7)
    controllers.open_controller_sweep(settings, tmp_path).close()
    return tmp_path / controllers.SWEEP_NAME


@pytest.fixture(autouse=True)
def no_compiling(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("paco view compiled before rejecting its arguments")

    monkeypatch.setattr(controllers, "compiled_batch", refuse)
    monkeypatch.setattr(view_trial, "rerun_sweep_trial", refuse)


def fails(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("text", ["paco", "paco:", ":3", "paco:-1", "oracle:1.5", "paco:x", "paco 3", "pa co:1", ""])
def test_malformed_ids_are_refused_with_the_expected_form(text, sweep_folder, capsys):
    error = fails(["view", "--trial", text, "--sweep", str(sweep_folder), "--no-open"], capsys)
    assert "--trial must be CONTROLLER:INDEX (e.g. oracle:17)" in error


def test_parse_trial_id_reads_controller_and_index():
    assert view_trial.parse_trial_id("oracle:17") == ("oracle", 17)
    assert view_trial.parse_trial_id("fixed-admittance:0") == ("fixed-admittance", 0)


def test_an_unknown_controller_is_refused_naming_the_sweeps_controllers(sweep_folder, capsys):
    error = fails(["view", "--trial", "pid:1", "--sweep", str(sweep_folder)], capsys)
    assert "controller 'pid' is not in this sweep; it ran fixed-admittance, rule-admittance" in error


def test_an_index_past_the_sweeps_trials_is_refused_with_the_range(sweep_folder, capsys):
    error = fails(["view", "--trial", "oracle:5", "--sweep", str(sweep_folder)], capsys)
    assert "index must be in [0, 5) (the sweep ran 5 trials per controller), got 5" in error


def test_a_folder_without_a_sweep_is_refused(tmp_path, capsys):
    error = fails(["view", "--trial", "oracle:0", "--sweep", str(tmp_path / "nothing")], capsys)
    assert "no sweep in" in error and "manifest.json is missing" in error


def test_a_sweep_of_another_kind_is_refused(tmp_path, capsys):
    from experiments.sweep import open_sweep

    open_sweep(tmp_path, "other", {"table": "something else"}, items=3, chunk_size=3).close()
    error = fails(["view", "--trial", "oracle:0", "--sweep", str(tmp_path / "other")], capsys)
    assert "is not a controllers sweep" in error


def test_a_sweep_made_with_other_settings_than_this_code_builds_is_refused(sweep_folder, capsys):
    import json

    path = sweep_folder / "manifest.json"
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps(dict(manifest, env_config="EnvConfig(max_time_s=9.0)")))
    error = fails(["view", "--trial", "oracle:0", "--sweep", str(sweep_folder)], capsys)
    assert "was made with other code or settings (env_config" in error


@pytest.mark.parametrize("out, message", [("trial.txt", "--out must end in .rrd"),
                                          ("missing/trial.rrd", "--out's folder")])
def test_a_bad_output_path_is_refused(out, message, sweep_folder, tmp_path, capsys):
    error = fails(["view", "--trial", "oracle:0", "--sweep", str(sweep_folder), "--out", str(tmp_path / out)], capsys)
    assert message in error


def test_without_rerun_sdk_view_says_which_extra_to_install(sweep_folder, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a))
    error = fails(["view", "--trial", "oracle:0", "--sweep", str(sweep_folder), "--no-open"], capsys)
    assert "needs rerun-sdk: pip install -e '.[viz]'" in error
