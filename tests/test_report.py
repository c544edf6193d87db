"""Table 4 from a folder of records: exact rates, means, sample fractions and paired reductions on trials
with known outcomes; cut trials counted, never dropped; bad folders and mixed schemas named."""

from __future__ import annotations

import json
import math

import pytest

from hardware.recorder import FILE_MAGIC, encode_frame, read_trial
from hardware.report import (COLUMNS, build_table4, format_table4, group_by_method, load_trials, main,
                             paired_reduction, summarise_method, t_quantile_975)
from paco_jax.config import CandidateKind, GovernorEvent, ShieldConfig
from paco_jax.reporting import rate_with_interval
from tests.test_recorder import DT_S, synthetic_trial

ROWS = 11  # 10 intervals of 4 ms: 0.04 s of trial each
HARD = int(GovernorEvent.HARD_FORCE)
SOFT_BOTH = int(GovernorEvent.SOFT_FORCE | GovernorEvent.SOFT_TORQUE)


def outcome(lateral_mm, depth_mm, task, physical=True):
    return {"task_success": task, "physical_success": physical, "stop_reason": "done",
            "final_lateral_error_m": lateral_mm * 1e-3, "final_depth_m": depth_mm * 1e-3}


def paco_rows(i):
    """Proposals in rows 0-9, accepted in rows 0-7; one RECOVERY and one GOVERNOR candidate (rows 8, 9)."""
    row = {"proposal_present": i < 10, "accepted": i < 8}
    if i == 8:
        row["candidate"] = int(CandidateKind.RECOVERY)
    if i == 9:
        row["candidate"] = int(CandidateKind.GOVERNOR)
    return row


def shield_rows(i):
    """No proposals; a hard force event in row 2, soft events in rows 3 (both bits) and 4."""
    return {2: {"governor_events": HARD}, 3: {"governor_events": SOFT_BOTH},
            4: {"governor_events": int(GovernorEvent.SOFT_FORCE)}}.get(i, {})


@pytest.fixture
def folder(tmp_path):
    """Oracle: pairs 1-4, lateral 0.1/0.2/0.3/0.2 mm, depth 4.8/4.9/5.0/4.9, task T/T/F/T, physical all.
    Energy tank: pairs 1-3 complete (0.5/0.7/0.6 mm), pair 4 cut with a hard event in it.
    Nonsemantic shield: pairs 1-2 (0.4/0.1 mm), physical F/T, task F/F, violations in pair 1."""
    records = tmp_path / "records"
    (records / "day2").mkdir(parents=True)
    for pair, (lateral, depth, task) in enumerate([(0.1, 4.8, True), (0.2, 4.9, True), (0.3, 5.0, False),
                                                   (0.2, 4.9, True)], start=1):
        synthetic_trial(records / f"oracle_{pair}.trial", method="oracle", pair_id=pair, rows=ROWS,
                        row_overrides=paco_rows, outcome=outcome(lateral, depth, task))
    for pair, lateral in enumerate([0.5, 0.7, 0.6], start=1):
        synthetic_trial(records / "day2" / f"tank_{pair}.trial", method="energy_tank", pair_id=pair, rows=ROWS,
                        outcome=outcome(lateral, 4.0, pair == 1, physical=pair != 3))
    synthetic_trial(records / "day2" / "tank_4.trial", method="energy_tank", pair_id=4, rows=ROWS,
                    row_overrides=lambda i: {"governor_events": HARD} if i == 5 else {}, outcome=None)
    synthetic_trial(records / "shield_1.trial", method="nonsemantic_shield", pair_id=1, rows=ROWS,
                    row_overrides=shield_rows, outcome=outcome(0.4, 4.5, False, physical=False))
    synthetic_trial(records / "shield_2.trial", method="nonsemantic_shield", pair_id=2, rows=ROWS,
                    outcome=outcome(0.1, 4.7, False))
    return records


def summaries_of(folder):
    return {method: summarise_method(method, group) for method, group in group_by_method(load_trials(folder)).items()}


def test_methods_come_in_the_papers_order_and_count_every_record(folder):
    summaries = summaries_of(folder)
    assert list(summaries) == ["nonsemantic_shield", "energy_tank", "oracle"]
    tank = summaries["energy_tank"]
    assert (tank.trials, tank.complete, tank.cut_files) == (4, 3, ("tank_4.trial",))


def test_outcome_columns_are_exact_over_complete_trials(folder):
    s = summaries_of(folder)
    oracle, tank, shield = s["oracle"], s["energy_tank"], s["nonsemantic_shield"]
    assert (oracle.task_successes, oracle.physical_successes, oracle.complete) == (3, 4, 4)
    assert (tank.task_successes, tank.physical_successes, tank.complete) == (1, 2, 3)
    assert (shield.task_successes, shield.physical_successes) == (0, 1)
    assert oracle.lateral_error_mean_mm == pytest.approx(0.2, rel=1e-12)
    assert oracle.lateral_error_sd_mm == pytest.approx(math.sqrt(0.02 / 3), rel=1e-12)  # deviations -0.1, 0, 0.1, 0
    assert tank.lateral_error_mean_mm == pytest.approx(0.6, rel=1e-12)  # the cut trial has no outcome
    assert tank.lateral_error_sd_mm == pytest.approx(0.1, rel=1e-12)
    assert oracle.depth_mean_mm == pytest.approx(4.9, rel=1e-12)
    assert shield.depth_mean_mm == pytest.approx(4.6, rel=1e-12)


def test_sample_columns_are_exact_and_count_the_cut_trial(folder):
    s = summaries_of(folder)
    oracle, tank, shield = s["oracle"], s["energy_tank"], s["nonsemantic_shield"]
    assert (oracle.proposals_accepted, oracle.proposals_present, oracle.samples) == (32, 40, 44)
    assert oracle.duration_s == pytest.approx(4 * 10 * DT_S, rel=1e-12)
    assert oracle.proposal_update_rate_hz == pytest.approx(32 / 0.16, rel=1e-12)
    assert oracle.proposal_updates_per_trial == 8.0
    assert oracle.proposal_accept_fraction == 0.8
    assert oracle.guarded_recovery_fraction == 8 / 44
    assert tank.proposal_update_rate_hz == 0.0 and math.isnan(tank.proposal_accept_fraction)
    assert tank.guarded_recovery_fraction == 0.0 and tank.samples == 44
    assert (tank.hard_violation_samples, tank.soft_violation_samples) == (1, 0)  # in the cut trial
    assert (shield.hard_violation_samples, shield.soft_violation_samples) == (1, 2)
    assert (oracle.hard_violation_samples, oracle.soft_violation_samples) == (0, 0)


def test_paired_reductions_match_pair_ids_and_skip_cut_pairs(folder):
    groups = group_by_method(load_trials(folder))
    tank = paired_reduction(groups["oracle"], groups["energy_tank"])
    # pairs 1-3: 0.5-0.1, 0.7-0.2, 0.6-0.3 = 0.4, 0.5, 0.3 mm; pair 4 is cut on the tank side.
    assert (tank.reference, tank.baseline, tank.pairs, tank.reference_lower, tank.skipped_cut) == (
        "oracle", "energy_tank", 3, 3, 1)
    assert tank.mean_reduction_mm == pytest.approx(0.4, rel=1e-12)
    half = 4.302652729749464 * 0.1 / math.sqrt(3)  # t_0.975 with 2 degrees of freedom, sd 0.1
    assert (tank.ci_low_mm, tank.ci_high_mm) == (pytest.approx(0.4 - half, rel=1e-9), pytest.approx(0.4 + half, rel=1e-9))
    shield = paired_reduction(groups["oracle"], groups["nonsemantic_shield"])
    # pairs 1-2: 0.4-0.1 = 0.3, 0.1-0.2 = -0.1 mm: mean 0.1, sd 0.2 sqrt(2), the oracle lower in one pair.
    assert (shield.pairs, shield.reference_lower, shield.skipped_cut) == (2, 1, 0)
    assert shield.mean_reduction_mm == pytest.approx(0.1, rel=1e-12)
    half = 12.706204736174707 * 0.2 * math.sqrt(2) / math.sqrt(2)
    assert shield.ci_low_mm == pytest.approx(0.1 - half, rel=1e-9)


def test_the_t_quantile_matches_the_printed_table():
    for df, quantile in ((1, 12.7062), (2, 4.3027), (9, 2.2622), (29, 2.0452), (120, 1.9799)):
        assert t_quantile_975(df) == pytest.approx(quantile, abs=5e-5)


def test_the_table_rows_say_what_the_summaries_say_and_name_the_cut_trial(folder):
    table = build_table4(folder)
    assert table.columns == COLUMNS
    rows = {row[0]: dict(zip(COLUMNS, row)) for row in table.rows}
    assert list(rows) == ["Nonsemantic shielded controller", "Energy-tank baseline", "Oracle script (privileged)"]
    paco, tank = rows["Oracle script (privileged)"], rows["Energy-tank baseline"]
    assert paco["Task succ."] == f"3/4 ({rate_with_interval(3, 4)})"
    assert paco["Lat. err. (mm)"] == f"0.200 ± {math.sqrt(0.02 / 3):.3f}"
    assert paco["Proposal update (Hz)"] == "200.0" and paco["Proposal accept"] == "0.800"
    assert paco["Paired lat.-err. reduction (mm)"] == "reference"
    assert (tank["Trials"], tank["Cut"], tank["Hard/soft viol. (samples)"], tank["Proposal accept"]) == ("4", "1", "1/0", "n/a")
    assert tank["Paired lat.-err. reduction (mm)"].startswith("0.400 [")
    assert tank["Paired lat.-err. reduction (mm)"].endswith("lower in 3/3 pairs, 1 skipped (cut)")
    assert any("tank_4.trial" in note and "cut" in note for note in table.notes)
    # These records carry no shield config: not audited for Theorem 1, and the notes say so.
    assert paco["Viol. / Contract (samples audited)"] == "-"
    assert any("4 of 4 records not audited" in note and "no shield config" in note for note in table.notes)


def test_theorem_1_is_audited_from_every_record_that_carries_its_shield_config(folder):
    """A record of zero schedules (below the box, margin 0 < 2 d_margin) with its config: every row but the
    first is audited and breaks the box and the margin; the cell and the notes count them."""
    synthetic_trial(folder / "oracle_5.trial", method="oracle", pair_id=5, rows=ROWS, outcome=outcome(0.2, 4.9, True),
                    config=ShieldConfig(), supervisor="shield")
    table = build_table4(folder)
    rows = {row[0]: dict(zip(COLUMNS, row)) for row in table.rows}
    assert rows["Oracle script (privileged)"]["Viol. / Contract (samples audited)"] == f"{ROWS - 1}/{ROWS - 1} of {ROWS - 1}"
    assert rows["Energy-tank baseline"]["Viol. / Contract (samples audited)"] == "-"
    assert any("4 of 5 records not audited" in note for note in table.notes)
    broken = [note for note in table.notes if note.startswith("Oracle script (privileged): Theorem 1 broken")]
    assert len(broken) == 1 and f"{ROWS - 1} samples (box)" in broken[0] and f"{ROWS - 1} samples (margin)" in broken[0]


def test_format_and_the_command_write_csv_markdown_and_latex(folder, tmp_path, capsys):
    paths = format_table4(build_table4(folder), tmp_path / "out")
    assert sorted(p.suffix for p in paths) == [".csv", ".md", ".tex"]
    assert "Oracle script (privileged)" in (tmp_path / "out" / "table4_real_robot.csv").read_text()
    assert main([str(folder), "--out", str(tmp_path / "cli")]) == 0
    assert "Table 4" in capsys.readouterr().out
    assert "\\begin{tabular}" in (tmp_path / "cli" / "table4_real_robot.tex").read_text()


def test_a_missing_or_empty_folder_is_an_error_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_trials(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty.*no trial records"):
        build_table4(tmp_path / "empty")


def test_a_record_with_another_schema_is_an_error_naming_it_and_the_field(folder):
    header = dict(read_trial(folder / "oracle_1.trial").header)
    header["schema"] = [["depth_m" if name == "insertion_depth_m" else name, *rest]
                        for name, *rest in header["schema"]]
    (folder / "zz_old.trial").write_bytes(FILE_MAGIC + encode_frame(b"H", json.dumps(header).encode()))
    with pytest.raises(ValueError, match=r"zz_old.trial: sample schema differs .*\['depth_m', 'insertion_depth_m'\]"):
        load_trials(folder)


def test_a_pair_id_used_twice_by_one_method_is_an_error_naming_both_files(folder):
    synthetic_trial(folder / "oracle_again.trial", method="oracle", pair_id=2, rows=3, outcome=outcome(0.1, 4.0, True))
    with pytest.raises(ValueError, match="pair_id 2 .*oracle"):
        build_table4(folder)
