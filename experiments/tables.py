"""Writing a result table: CSV, Markdown and LaTeX side by side, with the run's provenance.

Owns `Table` (columns, rows, provenance) and `write_table`. Every file records the seed, the git
revision (with a "+dirty" mark when the tree has uncommitted changes), the JAX backend/device, the command
and the UTC time, so a number can always be traced to the code that produced it. Files are written to a
temporary name and renamed, so an interrupted run never leaves a half-written table.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import os
import subprocess
import sys
from pathlib import Path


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
        escape = lambda s: (s.replace("\\", "\\textbackslash{}").replace("&", "\\&").replace("%", "\\%")  # noqa: E731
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


def provenance(seed: int, **extra) -> dict[str, str]:
    import jax

    device = jax.devices()[0]
    info = {"seed": str(seed), "git": git_revision(),
            "device": f"{jax.default_backend()}: {getattr(device, 'device_kind', str(device))} x{jax.device_count()}",
            "jax": jax.__version__, "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
            "utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    info.update({key: str(value) for key, value in extra.items()})
    return info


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
