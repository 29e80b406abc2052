"""Turn `guidedvla eval` result files into a Markdown table in the style of the paper's Table 1.

    .venv/bin/python scripts/results_table.py runs/demo/eval_*.json > table.md

Rows are variants (from each file's checkpoint path), columns the conditions; each cell is the success rate with
its Wilson 95% interval and the episode count. The last column pools every perturbed condition (successes and
episodes summed, one Wilson interval over the pool).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from guidedvla.rollout import wilson_interval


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


def cell(successes: int, n: int) -> str:
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] (n={n})"


def table(files: list[Path], task: str = "all") -> str:
    runs = merged(files)
    conditions = list(dict.fromkeys(c for _, cells in runs for (t, c) in cells if t == task))
    perturbed = [c for c in conditions if c != "none"]
    header = conditions + (["perturbed, pooled"] if perturbed else [])
    lines = ["| variant | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
    for name, cells in runs:
        row = [
            cell(r["successes"], r["episodes"]) if (r := cells.get((task, c))) else "-" for c in conditions
        ]
        if perturbed:
            pool = [cells[(task, c)] for c in perturbed if (task, c) in cells]
            n = sum(r["episodes"] for r in pool)
            row.append(cell(sum(r["successes"] for r in pool), n) if n else "-")
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def per_task(files: list[Path], condition: str = "none") -> str:
    runs = merged(files)
    tasks = list(dict.fromkeys(t for _, cells in runs for (t, c) in cells if c == condition))
    lines = ["| variant | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for name, cells in runs:
        row = [
            f"{100 * cells[(t, condition)]['rate']:.0f}" if (t, condition) in cells else "-" for t in tasks
        ]
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    paths = [Path(p) for p in sys.argv[1:]]
    print(table(paths))
    print()
    print(per_task(paths))
