"""Reporting shared by the simulator's tables and the robot's Table 4: statistics, the table type, its files.

Owns the statistics (`wilson_interval`, `rate_with_interval`, the exact McNemar test `mcnemar_exact` with
`binomial_lower_tail_half`, `paired_counts`, `format_p`), `Table` (columns, rows, provenance, notes; as
CSV, Markdown and LaTeX text), `write_table` (the three files side by side, each written to a temporary
name and renamed, so an interrupted run never leaves a half-written table) and `git_revision` (the commit a
number came from, "+dirty" with uncommitted changes). It imports no JAX and no other project package, so the
robot side (`hardware/report.py`) and the sweeps (`experiments/`) share one definition of each; unlike the
rest of `paco_jax` it writes files (tables only).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import subprocess
from pathlib import Path

Z_95 = 1.959963984540054  # two-sided 95% normal quantile
_EXACT_LIMIT = 5000  # discordant pairs up to which the binomial tail is summed in exact integers


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate; (0, 1) when there are no trials."""
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # At 0 or n successes the bound is exactly 0 or 1; the formula gives it only up to rounding.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def rate_with_interval(successes: int, trials: int, digits: int = 3) -> str:
    """'0.505 [0.474, 0.536]' style cell."""
    low, high = wilson_interval(successes, trials)
    rate = successes / trials if trials else float("nan")
    return f"{rate:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def binomial_lower_tail_half(k: int, n: int) -> float:
    """P(X <= k) for X ~ Binomial(n, 1/2): exact integer sums up to `_EXACT_LIMIT` trials, log-space beyond."""
    if not (isinstance(n, int) and isinstance(k, int) and n >= 0):
        raise ValueError(f"binomial tail: n must be an integer >= 0 and k an integer, got k={k!r}, n={n!r}")
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if n <= _EXACT_LIMIT:
        return sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
    top = max(logs)
    return math.exp(top) * math.fsum(math.exp(value - top) for value in logs)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts b and c.

    Under the null each discordant pair falls either way with probability 1/2, so min(b, c) is binomial
    (b + c, 1/2) and the two-sided p-value doubles its lower tail (capped at 1); with no discordant pairs
    there is no evidence either way (p = 1).
    """
    for name, value in (("b", b), ("c", c)):
        if not (isinstance(value, int) and value >= 0):
            raise ValueError(f"mcnemar_exact: {name} must be an integer >= 0, got {value!r}")
    if b + c == 0:
        return 1.0
    return min(1.0, 2.0 * binomial_lower_tail_half(min(b, c), b + c))


def paired_counts(first, second) -> tuple[int, int]:
    """(b, c) for two paired boolean sequences: b = first only, c = second only."""
    first, second = [bool(x) for x in first], [bool(x) for x in second]
    if len(first) != len(second):
        raise ValueError(f"paired_counts: the sequences must pair up, got lengths {len(first)} and {len(second)}")
    b = sum(1 for x, y in zip(first, second) if x and not y)
    c = sum(1 for x, y in zip(first, second) if y and not x)
    return b, c


def format_p(p: float) -> str:
    """'p=0.021', 'p=1.000', 'p<0.001'."""
    return "p<0.001" if p < 0.001 else f"p={p:.3f}"


@dataclasses.dataclass
class Table:
    name: str  # file stem, e.g. "table1_top"
    title: str
    columns: list[str]
    rows: list[list[str]]
    provenance: dict[str, str] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)

    def markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.columns) + " |",
                 "|" + "|".join("---" for _ in self.columns) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        lines += [""] + [f"- {note}" for note in self.notes]
        lines += [f"- {key}: `{value}`" for key, value in self.provenance.items()]
        return "\n".join(lines) + "\n"

    def csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        for key, value in self.provenance.items():
            writer.writerow([f"# {key}", value])
        writer.writerow(self.columns)
        writer.writerows(self.rows)
        return buffer.getvalue()

    def latex(self) -> str:
        escape = lambda s: (s.replace("\\", "\\textbackslash{}").replace("&", "\\&").replace("%", "\\%")
                            .replace("_", "\\_").replace("#", "\\#"))
        lines = [f"% {key}: {value}" for key, value in self.provenance.items()]
        lines += ["\\begin{tabular}{l" + "r" * (len(self.columns) - 1) + "}", "\\toprule",
                  " & ".join(escape(c) for c in self.columns) + " \\\\", "\\midrule"]
        lines += [" & ".join(escape(cell) for cell in row) + " \\\\" for row in self.rows]
        lines += ["\\bottomrule", "\\end{tabular}"]
        return "\n".join(lines) + "\n"


def git_revision() -> str:
    """Current commit, with '+dirty' if tracked files differ from it; 'unknown' outside a checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _atomic_write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_table(table: Table, out_dir: Path) -> list[Path]:
    """Write `<name>.csv`, `.md` and `.tex` into `out_dir`; return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for suffix, text in (("csv", table.csv()), ("md", table.markdown()), ("tex", table.latex())):
        path = out_dir / f"{table.name}.{suffix}"
        _atomic_write(path, text)
        paths.append(path)
    return paths
