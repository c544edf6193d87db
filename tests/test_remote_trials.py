"""Trials with the proposal server in another process (`python -m hardware.serve_cli`), on loopback: the
server killed mid-trial (the shield holds, the arm gets only finite targets, the record says why), and
`paco robot run --vla` through the real drivers and emulators into Table 4 (with the server started as
`paco serve proposal`, `python -m experiments.cli serve proposal`)."""

from __future__ import annotations

import dataclasses
import io
import os
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mujoco  # noqa: F401  (the dev extra installs it: missing, the run fails rather than skips)

from experiments.cli import robot as robot_cli  # noqa: E402
from hardware import robot_runs  # noqa: E402
from hardware.recorder import read_trial  # noqa: E402
from hardware.remote_service import RemoteAsyncClient, RemoteService, RemoteSettings, open_remote_services  # noqa: E402
from hardware.report import build_table4  # noqa: E402
from hardware.serve_cli import READY_PREFIX  # noqa: E402
from hardware.sources import METHODS  # noqa: E402
from paco_jax.config import CandidateKind, GateReason  # noqa: E402
from tests.test_loop import SETTINGS, Rig, assert_safe, calibration  # noqa: E402,F401 - the fixture

ROOT = Path(__file__).resolve().parents[1]


class ServerProcess:
    """`python -m hardware.serve_cli proposal --port 0 ...` in a child process (`module`: or through the `paco`
    command, `experiments.cli serve ...`); `url` from its ready line."""

    def __init__(self, *sources, extra=(), module=("hardware.serve_cli",)):
        argv = [sys.executable, "-m", *module, "proposal", "--port", "0", "--quiet", *extra]
        for source in sources:
            argv += ["--source", source]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.process = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        ready, _, _ = select.select([self.process.stdout], [], [], 30.0)
        line = self.process.stdout.readline() if ready else ""
        if not line.startswith(READY_PREFIX):
            self.process.kill()
            raise AssertionError(f"the server did not start: {line!r} {self.process.stderr.read()}")
        self.url = line[len(READY_PREFIX):].split()[0]

    def kill(self):
        self.process.kill()  # SIGKILL: no close frame, the robot sees the TCP connection drop

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.process.poll() is None:
            self.process.terminate()
        self.process.wait(10)
        self.process.stdout.close()
        self.process.stderr.close()


def test_the_server_killed_mid_trial_leaves_the_shield_holding_and_the_record_says_why(calibration, tmp_path):  # noqa: F811
    kill_at = 40  # samples: 0.16 s in, after the first proposals were accepted
    # what is tested is the link, not the timing: this VM is shared, so overruns must not end the trial
    settings = dataclasses.replace(SETTINGS, max_time_s=1.5, max_consecutive_overruns=10**6)
    switch_interval = sys.getswitchinterval()
    robot_runs.prefer_the_loop_thread()  # as `paco robot run` does
    with ServerProcess("oracle") as server:
        remote = RemoteService(server.url, "oracle", settings=RemoteSettings(backoff_max_s=0.5)).start()
        assert remote.wait_connected(10.0), remote.state()
        try:
            rig = Rig(calibration, settings=settings, realtime=True)
            spec = METHODS["oracle"]
            client = RemoteAsyncClient(remote, source_id=spec.source_id, context_id=0)

            def on_sample(k):
                if k == kill_at:
                    server.kill()

            result, trial = rig.run(tmp_path, "oracle", client=client, on_sample=on_sample)
        finally:
            remote.close()
            sys.setswitchinterval(switch_interval)
    s = trial.samples
    killed_s = s["time_s"][kill_at]
    before, after = s["time_s"] < killed_s, s["time_s"] > killed_s + 0.05
    assert s["accepted"][before].sum() >= 2  # the link worked
    assert not s["proposal_present"][after].any() and not s["accepted"][after].any()  # nothing delivered
    assert np.all(s["gate_reasons"][after] & int(GateReason.MISSING))
    latched_window = after & (s["time_s"] < killed_s + 0.25)
    assert np.all(s["candidate"][latched_window] != int(CandidateKind.FRESH))
    held = s["time_s"] > killed_s + 0.40  # past the 0.30 s stale limit: recovery (or the governor), never a proposal
    assert held.sum() > 50
    assert np.all(np.isin(s["candidate"][held], [int(CandidateKind.RECOVERY), int(CandidateKind.GOVERNOR)]))
    assert len(set(s["stage"][after].tolist())) == 1  # the stage froze
    assert np.all(np.isfinite(s["damping"])) and np.all(np.isfinite(s["stiffness"]))
    assert_safe(rig.twin.targets, rig.task)  # only finite targets inside the box reached the arm
    lost = [event for event in trial.events if event.kind == "vla_link_lost"]
    assert len(lost) == 1 and lost[0].time_s >= killed_s and "connection" in lost[0].data["reason"]
    link = trial.outcome["client_counters"]["link"]
    assert link["disconnects"] == 1 and link["unavailable"] >= 1 and link["replies"] >= 2
    assert trial.outcome["client_counters"]["link_state"]["connected"] is False
    assert result.stop_reason == trial.outcome["stop_reason"]


def test_robot_run_with_vla_through_the_drivers_records_remote_trials_that_table4_labels(tmp_path):
    import pyaubo_sdk  # noqa: F401  (the hardware extra: missing, the run fails rather than skips)

    out = io.StringIO()
    assert robot_cli.main(["calibrate", "--robot", "twin", "--direct", "--out", str(tmp_path)], out=out) == 0
    with ServerProcess("oracle", "nonsemantic", module=("experiments.cli", "serve")) as server:
        assert robot_cli.main(["run", "--robot", "twin", "--vla", server.url, "--method", "all", "--trials", "1",
                               "--max-overruns", "10000", "--out", str(tmp_path)], out=out) == 0
    printed = out.getvalue()
    assert f"energy-tank  proposals in-process: the server at {server.url} does not serve 'energy-tank'" in printed
    trials = {path.name: read_trial(path) for path in sorted((tmp_path / "trials").glob("*.trial"))}
    assert sorted(trials) == ["energy_tank-000.trial", "nonsemantic_shield-000.trial", "oracle-000.trial"]
    for name, source, oracle in (("oracle-000.trial", "oracle", True), ("nonsemantic_shield-000.trial", "nonsemantic",
                                                                         False)):
        trial = trials[name]
        assert "pyaubo_sdk" in trial.header["robot"] and trial.header["pace"] == "realtime"
        service = trial.header["proposal_service"]
        assert (service["transport"], service["source"], service["oracle"], service["url"]) == (
            "remote", source, oracle, server.url)
        assert trial.header["privileged"] is oracle  # the truth went only to the oracle
        assert trial.outcome is not None and trial.samples["accepted"].sum() >= 5
        assert trial.outcome["client_counters"]["link"]["replies"] >= 5
    assert trials["energy_tank-000.trial"].header["proposal_service"] == {"transport": "in-process",
                                                                          "method": "energy-tank"}
    assert len({trial.header["pair_id"] for trial in trials.values()}) == 1
    table = build_table4(tmp_path / "trials")
    assert [row[0] for row in table.rows] == ["Nonsemantic shielded controller (remote)", "Energy-tank baseline",
                                              "Oracle script (privileged) (remote)"]
    assert table.rows[2][-1] == "reference" and "lower in" in table.rows[0][-1]  # paired against the remote oracle
    assert any(f"proposals from oracle at {server.url}" in note for note in table.notes)


def test_robot_run_refuses_a_named_method_the_server_does_not_serve(tmp_path, capsys):
    with ServerProcess("nonsemantic") as server:
        with pytest.raises(SystemExit) as exit_info:
            robot_cli.main(["run", "--robot", "twin", "--direct", "--realtime", "--vla", server.url, "--method",
                            "oracle", "--trials", "1", "--out", str(tmp_path)], out=io.StringIO())
    assert exit_info.value.code == 2
    assert "no connection for source 'oracle'" in capsys.readouterr().err
    assert not list((tmp_path / "trials").glob("*.trial"))


def test_robot_run_refuses_bad_vla_options_before_any_work(tmp_path, capsys):
    for argv, message in [(["--vla", "http://127.0.0.1:8765"], "not understood"),
                          (["--vla", "ws://127.0.0.1:8765", "--direct", "--fast"], "real-time pacing"),
                          (["--vla", "ws://10.9.8.7:8765"], "requires a token"),
                          (["--vla-source", "oracle"], "go with --vla"),
                          (["--vla", "ws://127.0.0.1:8765", "--vla-source", "oracle", "--method", "all"],
                           "exactly one --method")]:
        with pytest.raises(SystemExit) as exit_info:
            robot_cli.main(["run", "--robot", "twin", "--out", str(tmp_path), *argv], out=io.StringIO())
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "trials").exists()


def test_a_server_that_cannot_be_reached_is_a_clear_error_naming_the_url_and_the_source():
    with pytest.raises(ValueError, match=r"--vla ws://127\.0\.0\.1:9: no connection for source 'oracle' within "
                                         r"0\.3 s: .*(refused|Errno)"):
        open_remote_services("ws://127.0.0.1:9", {"oracle": "oracle"}, timeout_s=0.3)
