"""The Table 1 (top) experiment end to end through the `paco` CLI, the tables' statistics (Wilson intervals,
the exact McNemar test) and the CLI's error handling before any work."""

import csv

import pytest

from experiments import cli
from paco_jax.reporting import binomial_lower_tail_half, format_p, mcnemar_exact, paired_counts, wilson_interval


def test_wilson_interval_matches_known_values():
    low, high = wilson_interval(0, 1000)
    assert low == 0.0 and high == pytest.approx(0.003827, abs=2e-6)
    low, high = wilson_interval(505, 1000)
    assert (low, high) == (pytest.approx(0.4741, abs=1e-4), pytest.approx(0.5359, abs=1e-4))
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(5, 4)


def test_exact_mcnemar_matches_hand_computed_binomial_tails():
    # b + c discordant pairs, min(b, c) ~ Binomial(b + c, 1/2) under the null; p = 2 P(X <= min), capped at 1.
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 2**10, rel=1e-15)  # 0.021484375
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)  # two-sided: symmetric in b and c
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32, rel=1e-15)
    assert mcnemar_exact(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 1024, rel=1e-15)  # 0.109375
    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(3, 3) == 1.0 and mcnemar_exact(4, 5) == 1.0
    assert mcnemar_exact(0, 20) == pytest.approx(2 / 2**20, rel=1e-12)


def test_binomial_tail_in_log_space_agrees_with_the_exact_sum_beyond_the_exact_limit():
    # n = 5001 takes the log-space path; its tail equals the exact integer sum to double precision.
    from math import comb
    exact = sum(comb(5001, i) for i in range(2400)) / 2**5001
    assert binomial_lower_tail_half(2399, 5001) == pytest.approx(exact, rel=1e-9)
    assert binomial_lower_tail_half(-1, 10) == 0.0 and binomial_lower_tail_half(10, 10) == 1.0
    with pytest.raises(ValueError, match="b must be an integer >= 0"):
        mcnemar_exact(-1, 3)


def test_paired_counts_count_each_side_of_the_discordant_pairs_and_refuse_unpaired_input():
    assert paired_counts([1, 1, 0, 0, 1], [1, 0, 1, 0, 0]) == (2, 1)
    with pytest.raises(ValueError, match="lengths 2 and 3"):
        paired_counts([1, 0], [1, 0, 1])
    assert format_p(0.021484375) == "p=0.021" and format_p(0.0004) == "p<0.001"


def test_paco_run_contract_prints_and_writes_table1_top_with_zero_violations_for_the_full_shield(tmp_path, capsys):
    assert cli.main(["run", "contract", "--n", "400", "--scale-n", "3000", "--sequences", "4", "--steps", "150",
                     "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "Table 1 (top)" in printed and "| PaCo + Proj. |" in printed
    for suffix in ("csv", "md", "tex"):
        assert (tmp_path / f"table1_top.{suffix}").stat().st_size > 0
    lines = (tmp_path / "table1_top.csv").read_text().splitlines()
    provenance = {row[0]: row[1] for row in csv.reader(lines) if row[0].startswith("#")}
    assert provenance["# seed"] == "2026" and provenance["# git"] and provenance["# device"]
    rows = list(csv.DictReader([line for line in lines if not line.startswith("#")]))
    by_condition = {row["Condition"]: row for row in rows}
    assert list(by_condition) == ["No Proj.", "PaCo + Proj.", "PaCo w/o margin stage", "PaCo w/o tank",
                                  "PaCo w/o gate", "PaCo + Proj., at scale", "PaCo + Proj., 150-step sequences"]
    assert by_condition["PaCo + Proj., 150-step sequences"]["N"] == "600"
    for label in ("PaCo + Proj.", "PaCo + Proj., at scale", "PaCo + Proj., 150-step sequences"):
        assert by_condition[label]["Contract [95% CI]"].startswith("0.000 ["), by_condition[label]
    assert float(by_condition["No Proj."]["Margin viol. [95% CI]"].split()[0]) > 0.05
    assert float(by_condition["No Proj."]["Box"]) > 0
    assert float(by_condition["PaCo w/o tank"]["Tank bounds"]) > 0
    assert float(by_condition["PaCo w/o margin stage"]["Margin viol. [95% CI]"].split()[0]) > 0.05
    assert "\\begin{tabular}" in (tmp_path / "table1_top.tex").read_text()


@pytest.mark.parametrize("argv, message", [
    (["run", "table9"], "unknown table 'table9'"),
    (["run", "contract", "--n", "0"], "--n must be in [1, 10000000000]"),
    (["run", "contract", "--seed", "-1"], "--seed must be in [0, 4294967295]"),
    (["run", "contract", "--steps", "ten"], "--steps must be an integer"),
    (["run", "contract", "--out", "/proc/no/such/folder"], "--out /proc/no/such/folder is not a writable folder"),
    (["run", "controllers", "--trials", "0"], "--trials must be in [1, 1000000]"),
    (["run", "table1", "--full", "--trials", "12"], "--full runs 192 trials per controller; leave out --trials"),
    (["run", "controllers", "--chunk", "0"], "--chunk must be in [1, 1000000]"),
    (["run", "controllers", "--out", "/proc/no/such/folder"], "--out /proc/no/such/folder is not a writable"),
])
def test_bad_options_fail_before_any_work_naming_the_option(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
