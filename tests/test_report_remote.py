"""Table 4 with trials whose proposals came from a proposal server: their own rows, labelled remote, paired by
pair id with the in-process ones, and the link's counters in the notes."""

from __future__ import annotations

from hardware.report import REMOTE_SUFFIX, build_table4, group_by_method, link_totals, load_trials, row_key
from tests.test_recorder import synthetic_trial

REMOTE = {"transport": "remote", "url": "ws://127.0.0.1:8765", "source": "oracle", "oracle": True}


def outcome(lateral_mm, link=None):
    result = {"task_success": True, "physical_success": True, "stop_reason": "inserted",
              "final_lateral_error_m": lateral_mm * 1e-3, "final_depth_m": 4.6e-3}
    if link is not None:
        result["client_counters"] = {"calls": 10, "link": link}
    return result


def test_remote_trials_get_their_own_row_paired_with_the_in_process_ones_and_their_link_counted(tmp_path):
    link = {"connects": 0, "disconnects": 1, "timeouts": 2, "replies": 40, "garbage_replies": 1, "error_codes": {}}
    for pair in (1, 2):
        synthetic_trial(tmp_path / f"oracle-{pair}.trial", method="oracle", pair_id=pair, rows=5,
                        outcome=outcome(0.1 * pair), proposal_service={"transport": "in-process"})
        synthetic_trial(tmp_path / f"oracle-remote-{pair}.trial", method="oracle", pair_id=pair, rows=5,
                        outcome=outcome(0.3 * pair, link), proposal_service=REMOTE)
    trials = load_trials(tmp_path)
    assert sorted(row_key(trial) for trial in trials) == ["oracle"] * 2 + ["oracle" + REMOTE_SUFFIX] * 2
    assert list(group_by_method(trials)) == ["oracle", "oracle (remote)"]
    totals = link_totals(group_by_method(trials)["oracle (remote)"])
    assert totals["counters"]["disconnects"] == 2 and totals["counters"]["replies"] == 80
    assert totals["servers"] == ["oracle at ws://127.0.0.1:8765"]
    table = build_table4(tmp_path)
    assert [row[0] for row in table.rows] == ["Oracle script (privileged)", "Oracle script (privileged) (remote)"]
    assert table.columns[7:9] == ["Proposal update (Hz)", "Proposal updates/trial"]
    assert table.rows[0][-1] == "reference"
    assert table.rows[1][-1].startswith("0.300") and "lower in 2/2 pairs" in table.rows[1][-1]  # remote vs local
    note = next(n for n in table.notes if n.startswith("Oracle script (privileged) (remote): proposals from"))
    assert "2 disconnects" in note and "4 timeouts" in note and "80 replies" in note and "2 garbage replies" in note


def test_with_remote_trials_only_the_remote_reference_is_the_reference(tmp_path):
    for method, lateral in (("oracle", 0.1), ("nonsemantic_shield", 0.3)):
        synthetic_trial(tmp_path / f"{method}.trial", method=method, pair_id=1, rows=5,
                        outcome=outcome(lateral, {"replies": 5}), proposal_service={**REMOTE, "source": method})
    table = build_table4(tmp_path)
    assert [row[0] for row in table.rows] == ["Nonsemantic shielded controller (remote)",
                                              "Oracle script (privileged) (remote)"]
    assert table.rows[1][-1] == "reference" and "lower in 1/1 pairs" in table.rows[0][-1]
