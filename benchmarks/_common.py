"""What the benchmarks share: the run's command line, the result file, tables.

Each benchmark writes one JSON file under ``benchmarks/results/`` (with the
command that made it in ``meta["command"]``) and prints its
``section(result)``, the markdown that ``python benchmarks/report.py`` puts in
docs/results.md; no figure is typed anywhere else.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def run_meta(script: str, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The command line of this run (as a user would retype it), its date and
    the machine it ran on."""
    args = list(sys.argv[1:] if argv is None else argv)
    return {
        "command": shlex.join(["python", f"benchmarks/{script}.py", *args]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()} {platform.system()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
    }


def write_result(path: Path, result: dict[str, Any]) -> Path:
    """Write ``result`` as indented JSON (NaN kept as JSON's ``NaN``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float) + "\n")
    return path


def table(
    head: Sequence[str], rows: Sequence[Sequence[Any]], align: str = ""
) -> list[str]:
    """A markdown table; ``align`` has one letter per column, ``l`` or ``r``
    (default: the first column left, the others right)."""
    align = align or "l" + "r" * (len(head) - 1)
    if len(align) != len(head):
        raise ValueError(f"align: {len(align)} letters for {len(head)} columns")
    rule = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(rule) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines
