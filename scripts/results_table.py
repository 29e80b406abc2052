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

from guidedvla.rollout import EvalResult, wilson_interval


def load(path: Path) -> tuple[str, tuple, dict]:
    """(variant, protocol, {(task, condition, seed): success}). The variant is the file name without its eval_ /
    perturb_ prefix and anything after a dot (eval_pi0.json and eval_pi0.more.json are both pi0); the protocol
    is what must match for episodes to be pooled (checkpoint, actions per chunk, step limit)."""
    data = json.loads(path.read_text())
    name = path.name.split(".")[0].removeprefix("eval_").removeprefix("perturb_")
    c = data["config"]
    protocol = (c["ckpt"], c["replan_every"], c["max_steps"])
    return (
        name,
        protocol,
        {(e["task"], e["condition"], e["seed"]): bool(e["success"]) for e in data["episodes"]},
    )


def merged(files: list[Path]) -> list[tuple[str, dict]]:
    """Per variant, {(task, condition): (successes, episodes)} over the union of its files' episodes (task "all"
    pools the tasks). An episode in two files (same task, condition and seed) counts once."""
    episodes: dict[str, dict] = {}
    protocols: dict[str, tuple] = {}
    for p in files:
        name, protocol, records = load(p)
        if protocols.setdefault(name, protocol) != protocol:
            sys.exit(
                f"{p}: variant {name} was evaluated as (checkpoint, replan_every, max_steps) = "
                f"{protocols[name]} in another file and {protocol} here; pass files of one protocol."
            )
        into = episodes.setdefault(name, {})
        for key, success in records.items():
            into.setdefault(key, success)
    runs = []
    for name, records in episodes.items():
        pooled = EvalResult(
            episodes=[{"task": t, "condition": c, "success": ok} for (t, c, _), ok in records.items()],
            config={},
            timing={},
        )
        runs.append(
            (name, {(r["task"], r["condition"]): (r["successes"], r["episodes"]) for r in pooled.summary()})
        )
    return runs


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
        row = [cell(*cells[(task, c)]) if (task, c) in cells else "-" for c in conditions]
        if perturbed:
            pool = [cells[(task, c)] for c in perturbed if (task, c) in cells]
            n = sum(k for _, k in pool)
            row.append(cell(sum(s for s, _ in pool), n) if n else "-")
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def per_task(files: list[Path], condition: str = "none") -> str:
    runs = merged(files)
    tasks = list(dict.fromkeys(t for _, cells in runs for (t, c) in cells if c == condition and t != "all"))
    tasks.append("all")
    lines = ["| variant | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for name, cells in runs:
        row = [
            f"{100 * cells[(t, condition)][0] / cells[(t, condition)][1]:.0f}"
            if (t, condition) in cells
            else "-"
            for t in tasks
        ]
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    paths = [Path(p) for p in sys.argv[1:]]
    print(table(paths))
    print()
    print(per_task(paths))
