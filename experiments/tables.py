"""Writing a result table: CSV, Markdown and LaTeX side by side, with the run's provenance.

Owns `Table` (columns, rows, provenance) and `write_table`. Every file records the seed, the git
revision (with a "+dirty" mark when the tree has uncommitted changes), the JAX backend/device and, unless a
table asks to be reproducible byte for byte, the command and the UTC time, so a number can always be traced
to the code that produced it. Files are written to a temporary name and renamed, so an interrupted run
never leaves a half-written table.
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


def device_description() -> str:
    """'cpu: cpu x2', 'gpu: NVIDIA H100 80GB HBM3 x1': the backend, the first device's kind, the count."""
    import jax

    device = jax.devices()[0]
    return f"{jax.default_backend()}: {getattr(device, 'device_kind', str(device))} x{jax.device_count()}"


def provenance(seed: int, *, git: str | None = None, command: bool = True, wall_clock: bool = True,
               **extra) -> dict[str, str]:
    """Seed, git revision (`git` overrides the checkout's), device, jax version, and `extra`.

    `command` adds the command line and `wall_clock` the UTC time; a table that must come out byte for
    byte the same from a resumed run leaves both out (its settings, in `extra`, say what the command did).
    """
    import jax

    info = {"seed": str(seed), "git": git_revision() if git is None else git, "device": device_description(),
            "jax": jax.__version__}
    if command:
        info["command"] = " ".join([Path(sys.argv[0]).name] + sys.argv[1:])
    if wall_clock:
        info["utc"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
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
