"""Regenerate the tables of docs/results.md from a run folder and a probe report.

.venv/bin/python scripts/update_results_doc.py runs/demo runs/report_heldout/results.json
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "results.md"


def run(*args: str) -> str:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, check=True).stdout.strip()


def main(run_dir: str, report: str) -> None:
    here = Path(__file__).parent
    files = sorted(str(p) for p in Path(run_dir).glob("eval_*.json")) + sorted(
        str(p) for p in Path(run_dir).glob("perturb_*.json")
    )
    success, per_task = run(str(here / "results_table.py"), *files).split("\n\n")
    tables = {
        "success": success,
        "per_task": per_task,
        "grounding": run(str(here / "grounding_table.py"), report),
    }
    text = DOC.read_text()
    for name, table in tables.items():
        text = re.sub(
            rf"<!-- {name}:start -->\n.*?\n<!-- end -->",
            f"<!-- {name}:start -->\n{table}\n<!-- end -->",
            text,
            flags=re.S,
        )
    DOC.write_text(text)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
