"""A Markdown table of the grounding / probe numbers of a `guidedvla-probe report` results.json (A vs B).

.venv/bin/python scripts/grounding_table.py runs/report_heldout/results.json
"""

from __future__ import annotations

import json
import sys


def main(path: str) -> None:
    with open(path) as f:
        r = json.load(f)
    rows = [
        ("object-region attention mass (object heads)", lambda m: m["grounding"]["object"]["mass"]),
        ("argmax-hit accuracy (object heads)", lambda m: m["grounding"]["object"]["hit"]),
        ("chance mass (uniform over present patches)", lambda m: m["grounding"]["mask_fraction"]),
        (
            "linear skill probe, soft accuracy (paper f-bar)",
            lambda m: _probe(m)["linear_kl"]["soft_accuracy"],
        ),
        (
            "  chance / label-shuffled control",
            lambda m: (_probe(m)["linear_kl"]["chance"], _probe(m)["linear_kl"]["shuffled"]),
        ),
        ("logistic regression on f-bar, accuracy", lambda m: _probe(m)["logreg"]["accuracy"]),
        (
            "head-group kNN accuracy (chance)",
            lambda m: (m["decoupling"]["knn_accuracy"], m["decoupling"]["knn_chance"]),
        ),
        ("head-group silhouette", lambda m: m["decoupling"]["silhouette"]),
    ]
    models = r["models"]
    names = [f"{k}: {m['checkpoint']['variant']}" for k, m in models.items()]
    frames = models["A"]["grounding"]["frames"]
    print(f"| measure ({frames} frames with a visible target) | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for label, get in rows:
        cells = []
        for m in models.values():
            v = get(m)
            cells.append(" / ".join(f"{x:.3f}" for x in v) if isinstance(v, tuple) else f"{v:.3f}")
        print(f"| {label} | " + " | ".join(cells) + " |")


def _probe(m: dict) -> dict:
    return next(row for row in m["skill_probe"]["rows"] if row["features"] == "paper f-bar")


if __name__ == "__main__":
    main(sys.argv[1])
