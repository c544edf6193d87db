"""`paco robot calibrate|run|report` end to end on the twin, and every bad option refused before any work."""

from __future__ import annotations

import io

import numpy as np
import pytest

import mujoco  # noqa: E402, F401  (the dev extra installs it: missing, the run fails rather than skips)

from experiments import cli as paco_cli  # noqa: E402
from experiments.cli import robot as robot_cli  # noqa: E402
from hardware import robot_runs  # noqa: E402
from hardware.calibration import Calibration  # noqa: E402
from hardware.recorder import read_trial  # noqa: E402
from hardware.report import build_table4  # noqa: E402


def run_cli(*argv) -> str:
    out = io.StringIO()
    assert robot_cli.main(list(argv), out=out) == 0
    return out.getvalue()


def test_calibrate_on_the_twin_writes_a_calibration_that_loads(tmp_path):
    text = run_cli("calibrate", "--robot", "twin", "--direct", "--out", str(tmp_path))
    calibration = Calibration.load(tmp_path / robot_runs.CALIBRATION_FILE)
    assert calibration.pose_count == 7 and "mass 0.05" in text
    assert calibration.mass_kg == pytest.approx(0.05, rel=0.03)


def test_run_two_direct_trials_per_method_then_report_prints_table4(tmp_path, capsys):
    assert paco_cli.main(["robot", "run", "--robot", "twin", "--direct", "--trials", "2", "--out", str(tmp_path)]) == 0
    records = sorted((tmp_path / "trials").glob("*.trial"))
    assert [path.name for path in records] == ["energy_tank-000.trial", "energy_tank-001.trial",
                                               "nonsemantic_shield-000.trial", "nonsemantic_shield-001.trial",
                                               "oracle-000.trial", "oracle-001.trial"]
    trials = [read_trial(path) for path in records]
    assert all(not trial.cut for trial in trials)
    pair_ids = {trial.header["pair_id"] for trial in trials}
    assert pair_ids == {"seed2026-pair000", "seed2026-pair001"}  # each pair shared by the three methods
    by_pair = {}
    for trial in trials:
        by_pair.setdefault(trial.header["pair_id"], set()).add(repr(trial.header["task"]))
    assert all(len(tasks) == 1 for tasks in by_pair.values())  # same task within a pair
    assert (tmp_path / robot_runs.CALIBRATION_FILE).exists()  # calibrated on the twin first
    capsys.readouterr()
    assert paco_cli.main(["robot", "report", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "Table 4" in printed
    for label in ("Oracle script (privileged)", "Nonsemantic shielded controller", "Energy-tank baseline"):
        assert label in printed
    assert "lower in" in printed  # the paired reductions
    assert (tmp_path / "report" / "table4_real_robot.md").exists()


def test_a_trial_through_the_real_sdk_and_kwr75b_drivers_gives_a_record_and_a_table4_row(tmp_path):
    run_cli("calibrate", "--robot", "twin", "--direct", "--out", str(tmp_path))  # saves time: loaded by run
    text = run_cli("run", "--robot", "twin", "--method", "oracle", "--trials", "1", "--max-overruns", "25",
                   "--out", str(tmp_path))
    assert "calibration loaded" in text
    trial = read_trial(tmp_path / "trials" / "oracle-000.trial")
    assert "pyaubo_sdk" in trial.header["robot"] and trial.header["pace"] == "realtime"
    assert trial.outcome is not None and trial.num_samples > 10
    assert np.all(np.isfinite(trial.samples["wrench"]))  # frames through the KWR75B parser
    assert trial.outcome["sensor_counters"]["frames"] > trial.num_samples  # 1 kHz frames, 250 Hz loop
    table = build_table4(tmp_path / "trials")
    assert [row[0] for row in table.rows] == ["Oracle script (privileged)"]


def test_second_run_never_overwrites_earlier_records(tmp_path):
    for _ in range(2):
        run_cli("run", "--robot", "twin", "--direct", "--method", "oracle", "--trials", "1", "--out", str(tmp_path))
    assert sorted(path.name for path in (tmp_path / "trials").glob("*.trial")) == ["oracle-000-1.trial", "oracle-000.trial"]


@pytest.mark.parametrize("argv, message", [
    (["run", "--robot", "ur5://10.0.0.2"], "--robot 'ur5://10.0.0.2' is not understood; accepted: twin or aubo://HOST"),
    (["run", "--robot", "aubo://10.0.0.2:99999", "--ft", "tcp://10.0.0.3"], "--robot .*port must be an integer"),
    (["run", "--robot", "aubo://10.0.0.2"], "--ft is required with --robot aubo"),
    (["run", "--robot", "aubo://10.0.0.2", "--ft", "twin"], "--ft twin needs --robot twin"),
    (["run", "--ft", "serial:///dev/ttyUSB0"], "with --robot twin use --ft twin"),
    (["run", "--ft", "usb://sensor"], "--ft: sensor URL 'usb://sensor'.*accepted: serial://"),
    (["run", "--robot", "aubo://10.0.0.2", "--ft", "tcp://10.0.0.3"], "--site FILE is required"),
    (["run", "--method", "vanilla"], "--method: unknown method 'vanilla'; choose one of: oracle, nonsemantic, energy-tank"),
    (["run", "--trials", "0"], r"--trials must be an integer in \[1, 10000\], got 0"),
    (["run", "--trials", "ten"], "--trials must be an integer"),
    (["run", "--seed", "-3"], "--seed must be an integer"),
    (["run", "--max-time", "nan"], "--max-time must be a number of seconds"),
    (["run", "--max-overruns", "0"], "--max-overruns must be an integer"),
    (["run", "--fast"], "--fast needs --direct"),
    (["run", "--direct", "--robot", "aubo://h", "--ft", "tcp://h"], "--direct applies to --robot twin only"),
    (["calibrate", "--site", "site.json"], "--site applies to --robot aubo"),
])
def test_bad_options_are_refused_naming_the_option_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_info:
        robot_cli.main(argv + ["--out", str(out)])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.startswith("paco robot: error: ")
    import re
    assert re.search(message, error), error
    assert not out.exists()  # nothing was created: the check came first


def test_site_file_fields_are_checked_by_name(tmp_path, capsys):
    site = tmp_path / "site.json"
    site.write_text('{"workspace_low": [0, 0, 0], "workspace_high": [1, 1, 1], "port_position": [0, 0],'
                    ' "task_rotation_vector": [0, 0, 0], "home_pose": [0, 0, 0, 0, 0, 0], "sensor_offset_in_tcp_m": [0, 0, 0]}')
    with pytest.raises(SystemExit):
        robot_cli.main(["run", "--robot", "aubo://10.0.0.2", "--ft", "tcp://10.0.0.3", "--site", str(site),
                        "--out", str(tmp_path / "out")])
    assert "port_position must be 3 finite numbers" in capsys.readouterr().err


def test_report_without_records_says_what_to_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        robot_cli.main(["report", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "run `paco robot run` first" in capsys.readouterr().err
