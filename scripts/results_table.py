"""Turn `guidedvla eval` result files into a Markdown table in the style of the paper's Table 1.

    .venv/bin/python scripts/results_table.py runs/demo/eval_*.json > table.md

Rows are variants (from each file's checkpoint path), columns the conditions; each cell is the success rate with
its Wilson 95% interval and the episode count.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def load(path: Path) -> tuple[str, dict]:
    data = json.loads(path.read_text())
    name = path.stem.removeprefix("eval_").removeprefix("perturb_")
    return name, {(r["task"], r["condition"]): r for r in data["summary"]}


def merged(files: list[Path]) -> list[tuple[str, dict]]:
    """One entry per variant; where two files hold the same cell, the one with more episodes wins."""
    runs: dict[str, dict] = {}
    for p in files:
        name, cells = load(p)
        into = runs.setdefault(name, {})
        for key, r in cells.items():
            if key not in into or r["episodes"] > into[key]["episodes"]:
                into[key] = r
    return list(runs.items())


def table(files: list[Path], task: str = "all") -> str:
    runs = merged(files)
    conditions = list(dict.fromkeys(c for _, cells in runs for (t, c) in cells if t == task))
    lines = ["| variant | " + " | ".join(conditions) + " |", "|---" * (len(conditions) + 1) + "|"]
    for name, cells in runs:
        row = []
        for c in conditions:
            r = cells.get((task, c))
            row.append(
                f"{100 * r['rate']:.1f} [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}] (n={r['episodes']})"
                if r
                else "-"
            )
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def per_task(files: list[Path], condition: str = "none") -> str:
    runs = merged(files)
    tasks = list(dict.fromkeys(t for _, cells in runs for (t, c) in cells if c == condition))
    lines = ["| variant | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for name, cells in runs:
        row = [f"{100 * cells[(t, condition)]['rate']:.0f}" if (t, condition) in cells else "-" for t in tasks]
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    paths = [Path(p) for p in sys.argv[1:]]
    print(table(paths))
    print()
    print(per_task(paths))
