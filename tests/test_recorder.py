"""The trial recorder: every field round-trips, a kill -9 of a recording process leaves a readable file that
lost less than a second, torn or garbage tails are discarded and counted, bad appends name the field."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys

import numpy as np
import pytest

from hardware import shield_np
from hardware.recorder import FILE_MAGIC, FRAME_HEAD, SCHEMA, TrialRecorder, encode_frame, read_trial, trace_fields
from paco_jax.config import CandidateKind, GovernorEvent, ShieldConfig
from paco_jax.types import ShieldInput

ROOT = pathlib.Path(__file__).resolve().parents[1]
DT_S = 0.004


def sample_row(time_s: float, **overrides) -> dict:
    """A valid row for every SCHEMA field: zeros, False, -1 ids, a safe FRESH candidate; `overrides` win."""
    row = {}
    for field in SCHEMA:
        if field.dtype == "<f8":
            row[field.name] = np.zeros(field.shape) if field.shape else 0.0
        elif field.dtype == "<i4":
            row[field.name] = 0
        else:
            row[field.name] = False
    row.update(time_s=time_s, loop_period_s=DT_S, proposal_source_id=-1, binding=-1,
               candidate=int(CandidateKind.FRESH))
    row.update(overrides)
    return row


def synthetic_trial(path, *, method="paco", trial_id=None, pair_id=None, rows=10, dt_s=DT_S, row_overrides=None,
                    outcome=None, **header) -> pathlib.Path:
    """Write one trial of `rows` samples at `dt_s`; `row_overrides(i)` gives the fields that differ from
    `sample_row` in row i. `outcome=None` leaves the trial cut (closed without a footer). Rows are flushed
    in blocks of 4 only (the clock is frozen), so the frames are H, S(4), S(4), ..., S(rest) [, F]."""
    path = pathlib.Path(path)
    header = {"trial_id": trial_id or path.stem, "method": method, **header}
    if pair_id is not None:
        header["pair_id"] = pair_id
    recorder = TrialRecorder(path, header, flush_every_samples=4, fsync_interval_s=None, clock=lambda: 0.0)
    for i in range(rows):
        recorder.append(**sample_row(i * dt_s, **(row_overrides(i) if row_overrides else {})))
    recorder.close(outcome)
    return path


def random_row(rng: np.random.Generator, i: int) -> dict:
    """Distinct values in every field, so a swapped or shifted column cannot read back equal."""
    row = {}
    for field in SCHEMA:
        if field.dtype == "<f8":
            row[field.name] = rng.normal(size=field.shape) if field.shape else float(rng.normal())
        elif field.dtype == "<i4":
            row[field.name] = int(rng.integers(-5, 1 << 20))
        else:
            row[field.name] = bool(rng.integers(0, 2))
    row["time_s"] = i * DT_S
    return row


OUTCOME = {"task_success": True, "physical_success": True, "stop_reason": "inserted"}


def test_round_trip_keeps_every_field_the_header_events_and_the_outcome(tmp_path):
    rng = np.random.default_rng(2026)
    rows = [random_row(rng, i) for i in range(30)]
    rows[5]["wrench"] = np.array([np.nan, 1, 2, 3, 4, 5.0])
    rows[9]["tank_energy"] = np.inf
    path = tmp_path / "t.trial"
    header = {"trial_id": "t-001", "method": "paco", "pair_id": 7, "seed": 2026, "git": "abc123",
              "config": ShieldConfig(), "calibration": {"bias": [0.1] * 6, "mass_kg": 0.42}}
    with TrialRecorder(path, header, flush_every_samples=7, fsync_interval_s=0.05) as recorder:
        recorder.event("calibration_loaded", 0.0, file="cal.json")
        for row in rows:
            recorder.append(**row)
        recorder.event("stop_reason", rows[-1]["time_s"], reason="inserted")
        recorder.close({**OUTCOME, "final_lateral_error_m": 2e-4, "operator": "A"})

    trial = read_trial(path)
    assert trial.num_samples == 30 and not trial.cut
    assert trial.discarded_bytes == 0 and trial.tail_error is None
    for field in SCHEMA:
        expected = np.array([row[field.name] for row in rows], dtype=field.dtype)
        np.testing.assert_array_equal(trial.samples[field.name], expected, err_msg=field.name)
        assert trial.samples[field.name].shape == (30, *field.shape)
    assert trial.nonfinite_counts() == {"wrench": 1, "tank_energy": 1}
    assert trial.header["pair_id"] == 7 and trial.header["calibration"]["mass_kg"] == 0.42
    assert trial.header["config"]["hard_lateral_force_n"] == 25.0
    assert trial.header["units"]["wrench"].startswith("N")
    assert [(e.kind, e.time_s, e.data) for e in trial.events] == [
        ("calibration_loaded", 0.0, {"file": "cal.json"}), ("stop_reason", rows[-1]["time_s"], {"reason": "inserted"})]
    assert trial.outcome["final_lateral_error_m"] == 2e-4 and trial.outcome["operator"] == "A"
    assert trial.outcome["samples"] == 30


def test_outcome_defaults_come_from_the_recorded_rows(tmp_path):
    hard, soft = int(GovernorEvent.HARD_TORQUE), int(GovernorEvent.SOFT_FORCE | GovernorEvent.SOFT_TORQUE)
    overrides = {1: {"wrench": np.array([3.0, 4.0, 0, 0, 0, 0]), "governor_events": soft},
                 2: {"wrench": np.array([np.nan, 0, 0, 0, 0, 0]), "governor_events": hard | soft},
                 3: {"lateral_error_m": 1.5e-4, "insertion_depth_m": 4.5e-3},
                 4: {"lateral_error_m": np.nan, "insertion_depth_m": np.nan}}
    path = synthetic_trial(tmp_path / "t.trial", rows=5, row_overrides=lambda i: overrides.get(i, {}), outcome=OUTCOME)
    outcome = read_trial(path).outcome
    assert outcome["peak_lateral_force_n"] == 5.0  # the NaN wrench is not a peak
    assert (outcome["hard_violations"], outcome["soft_violations"]) == (1, 2)
    assert (outcome["final_lateral_error_m"], outcome["final_depth_m"]) == (1.5e-4, 4.5e-3)  # last finite ones


CHILD = r"""
import sys, time
from hardware.recorder import TrialRecorder, SCHEMA
mode, path = sys.argv[1], sys.argv[2]
row = {f.name: ([0.0] * f.shape[0] if f.shape else (0.0 if f.dtype == "<f8" else 0 if f.dtype == "<i4" else False))
       for f in SCHEMA}
if mode == "count":  # flushes by count only: the clock never advances
    recorder = TrialRecorder(path, {"trial_id": "kill", "method": "paco"}, flush_every_samples=50, clock=lambda: 0.0)
else:  # the defaults, on the real clock
    recorder = TrialRecorder(path, {"trial_id": "kill", "method": "paco"})
print("ready", flush=True)
i = 0
while True:
    now = time.monotonic()
    row["time_s"] = i * 0.004 if mode == "count" else now
    recorder.append(**row)
    i += 1
    print(i, repr(row["time_s"]), flush=True)
    time.sleep(0.004)
"""


def record_and_kill(path, mode: str, run_s: float = 1.5):
    """Run the recording child, SIGKILL it once it has recorded `run_s` of samples; return its last printed
    (rows appended, time_s) and the trial read back."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, mode, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        first_wall = None
        for line in child.stdout:
            wall = float(line.split()[1]) if mode == "clock" else int(line.split()[0]) * 0.004
            first_wall = wall if first_wall is None else first_wall
            if wall - first_wall >= run_s:
                break
        os.kill(child.pid, signal.SIGKILL)
        rest, errors = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL, errors
    printed = [line.split() for line in ([line] + rest.splitlines()) if len(line.split()) == 2]
    count, stamp = int(printed[-1][0]), float(printed[-1][1])
    return count, stamp, read_trial(path)


def test_a_recorder_killed_by_sigkill_leaves_a_readable_file_missing_less_than_a_flush_block(tmp_path):
    count, _stamp, trial = record_and_kill(tmp_path / "count.trial", "count")
    assert trial.cut and trial.header["trial_id"] == "kill"
    # Each block of 50 rows was written before the append that filled it returned, hence before the print.
    assert count - 49 <= trial.num_samples <= count + 1
    np.testing.assert_array_equal(trial.samples["time_s"], np.arange(trial.num_samples) * 0.004)


def test_a_recorder_killed_by_sigkill_on_the_real_clock_loses_less_than_the_last_second(tmp_path):
    _count, stamp, trial = record_and_kill(tmp_path / "clock.trial", "clock")
    assert trial.cut and trial.num_samples > 0
    assert trial.samples["time_s"][-1] >= stamp - 1.0  # rows up to within 1 s of the last one the child recorded
    assert np.all(np.diff(trial.samples["time_s"]) > 0)


def frame_offsets(data: bytes) -> list:
    """Start offset of every frame in a well-formed file."""
    offsets, offset = [], len(FILE_MAGIC)
    while offset < len(data):
        offsets.append(offset)
        offset += FRAME_HEAD.size + FRAME_HEAD.unpack_from(data, offset)[2]
    return offsets


@pytest.mark.parametrize("keep", [1, FRAME_HEAD.size - 1, FRAME_HEAD.size + 5])
def test_a_torn_last_frame_is_discarded_and_its_bytes_counted(tmp_path, keep):
    path = synthetic_trial(tmp_path / "t.trial", rows=10)  # frames: H, S(4), S(4), S(2); no footer
    data = path.read_bytes()
    last = frame_offsets(data)[-1]
    path.write_bytes(data[:last + keep])
    trial = read_trial(path)
    assert trial.num_samples == 8 and trial.cut
    assert trial.discarded_bytes == keep and "torn" in trial.tail_error


def test_garbage_after_the_last_frame_is_discarded_and_counted(tmp_path):
    path = synthetic_trial(tmp_path / "t.trial", rows=10)
    garbage = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    with open(path, "ab") as file:
        file.write(garbage)
    trial = read_trial(path)
    assert trial.num_samples == 10 and trial.discarded_bytes == 300 and trial.tail_error


def test_a_corrupted_frame_fails_its_crc_and_ends_the_readable_part(tmp_path):
    path = synthetic_trial(tmp_path / "t.trial", rows=10)
    data = bytearray(path.read_bytes())
    second_block = frame_offsets(bytes(data))[2]
    data[second_block + FRAME_HEAD.size + 3] ^= 0xFF
    path.write_bytes(bytes(data))
    trial = read_trial(path)
    assert trial.num_samples == 4 and "CRC" in trial.tail_error
    assert trial.discarded_bytes == len(data) - second_block


def test_bytes_after_the_footer_are_discarded_and_the_outcome_kept(tmp_path):
    path = synthetic_trial(tmp_path / "t.trial", rows=3, outcome=OUTCOME)
    extra = encode_frame(b"S", b"")
    with open(path, "ab") as file:
        file.write(extra)
    trial = read_trial(path)
    assert trial.outcome["stop_reason"] == "inserted" and trial.discarded_bytes == len(extra)


def test_a_file_that_is_not_a_record_or_lost_its_header_is_refused_naming_the_path(tmp_path):
    stranger = tmp_path / "notes.trial"
    stranger.write_bytes(b"hello")
    with pytest.raises(ValueError, match="notes.trial.*not a trial record"):
        read_trial(stranger)
    headless = tmp_path / "headless.trial"
    headless.write_bytes(FILE_MAGIC + b"\x00" * 5)
    with pytest.raises(ValueError, match="headless.trial.*header"):
        read_trial(headless)


BAD_APPENDS = [
    ("wrench", {"wrench": np.zeros(5)}, "shape"),
    ("mass", {"mass": [[1.0] * 6]}, "shape"),
    ("time_s", {"time_s": "now"}, "real numbers"),
    ("beta", {"beta": True}, "real numbers"),
    ("stage", {"stage": 1.5}, "integer"),
    ("gate_reasons", {"gate_reasons": 1 << 40}, "int32"),
    ("accepted", {"accepted": 1}, "bool"),
]


@pytest.mark.parametrize("name, change, words", BAD_APPENDS, ids=[case[0] for case in BAD_APPENDS])
def test_a_bad_value_raises_naming_the_field_and_records_nothing(tmp_path, name, change, words):
    path = tmp_path / "t.trial"
    recorder = TrialRecorder(path, {"trial_id": "t", "method": "paco"}, fsync_interval_s=None)
    recorder.append(**sample_row(0.0))
    with pytest.raises(ValueError, match=f"'{name}'.*{words}"):
        recorder.append(**{**sample_row(DT_S), **change})
    recorder.close(OUTCOME)
    assert read_trial(path).num_samples == 1


def test_missing_or_unknown_fields_are_named(tmp_path):
    with TrialRecorder(tmp_path / "t.trial", {"trial_id": "t", "method": "paco"}, fsync_interval_s=None) as recorder:
        row = sample_row(0.0)
        del row["beta"]
        with pytest.raises(ValueError, match=r"missing fields \['beta'\], unknown fields \['betta'\]"):
            recorder.append(**row, betta=1.0)


@pytest.mark.parametrize("header, words", [({"method": "paco"}, "trial_id"), ({"trial_id": "t"}, "method"),
                                           ({"trial_id": "t", "method": "paco", "schema": []}, "schema"),
                                           ({"trial_id": "t", "method": "paco", "rig": object()}, "rig")])
def test_a_bad_header_is_refused_naming_the_key(tmp_path, header, words):
    with pytest.raises(ValueError, match=words):
        TrialRecorder(tmp_path / "t.trial", header)
    assert not (tmp_path / "t.trial").exists()


def test_an_existing_trial_file_is_never_overwritten(tmp_path):
    path = synthetic_trial(tmp_path / "t.trial", rows=2, outcome=OUTCOME)
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        TrialRecorder(path, {"trial_id": "t", "method": "paco"})
    assert path.read_bytes() == before


@pytest.mark.parametrize("outcome, words", [({"physical_success": True, "stop_reason": "x"}, "task_success"),
                                            ({**OUTCOME, "task_success": 1}, "task_success"),
                                            ({**OUTCOME, "stop_reason": None}, "stop_reason")])
def test_a_bad_outcome_raises_and_leaves_the_recorder_open(tmp_path, outcome, words):
    recorder = TrialRecorder(tmp_path / "t.trial", {"trial_id": "t", "method": "paco"}, fsync_interval_s=None)
    recorder.append(**sample_row(0.0, lateral_error_m=1e-4, insertion_depth_m=4e-3))
    with pytest.raises(ValueError, match=words):
        recorder.close(outcome)
    recorder.append(**sample_row(DT_S))
    recorder.close(OUTCOME)
    assert read_trial(tmp_path / "t.trial").num_samples == 2


def test_an_outcome_without_a_recorded_lateral_error_must_be_given(tmp_path):
    recorder = TrialRecorder(tmp_path / "t.trial", {"trial_id": "t", "method": "paco"}, fsync_interval_s=None)
    recorder.append(**sample_row(0.0, lateral_error_m=np.nan))
    with pytest.raises(ValueError, match="final_lateral_error_m"):
        recorder.close(OUTCOME)
    recorder.close({**OUTCOME, "final_lateral_error_m": 3e-4})
    assert read_trial(tmp_path / "t.trial").outcome["final_lateral_error_m"] == 3e-4


def test_leaving_the_with_block_on_an_error_reads_as_a_cut_trial_with_the_reason(tmp_path):
    path = tmp_path / "t.trial"
    with pytest.raises(RuntimeError):
        with TrialRecorder(path, {"trial_id": "t", "method": "paco"}, fsync_interval_s=None) as recorder:
            recorder.append(**sample_row(0.25))
            raise RuntimeError("servo lost")
    trial = read_trial(path)
    assert trial.cut and trial.num_samples == 1
    assert trial.events[-1].kind == "recorder_closed_without_outcome"
    assert trial.events[-1].time_s == 0.25 and "servo lost" in trial.events[-1].data["reason"]
    with pytest.raises(RuntimeError, match="closed"):
        recorder.append(**sample_row(0.3))


def test_trace_fields_of_a_numpy_shield_step_fill_the_shield_part_of_a_row(tmp_path):
    config = ShieldConfig()
    state = shield_np.shield_init(config)
    inputs = ShieldInput(proposal=shield_np.missing_proposal(), wrench=np.zeros(6), wrench_stamp_s=0.0,
                         position=np.zeros(6), velocity=np.zeros(6), state_stamp_s=0.0, time_s=0.0,
                         dt_s=config.dt_s, context_id=np.int32(0), num_bindings=np.int32(1))
    _state, trace = shield_np.shield_step(config, state, inputs)
    fields = trace_fields(trace)
    with TrialRecorder(tmp_path / "t.trial", {"trial_id": "t", "method": "paco"}, fsync_interval_s=None) as recorder:
        recorder.append(**{**sample_row(0.0), **fields})
        recorder.close({**OUTCOME, "final_lateral_error_m": 0.0})
    trial = read_trial(tmp_path / "t.trial")
    np.testing.assert_array_equal(trial.samples["damping"][0], np.asarray(trace.theta.damping))
    assert trial.samples["tank_energy"][0] == float(trace.tank_energy)
    assert trial.samples["candidate"][0] == int(trace.candidate)
    assert json.loads(json.dumps(trial.header))["method"] == "paco"
