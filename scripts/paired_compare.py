"""Compare two eval protocols (or two checkpoints) on the same scenes: paired success, episode by episode.

    .venv/bin/python scripts/paired_compare.py runs/demo5/eval_*.json --vs runs/r2/eval_*.json

Episodes are paired by (variant, task, condition, seed), the variant named from each file as in
`results_table.py` (eval_pi0.json and eval_pi0.more.json are both pi0). Only scenes present on both sides count.
Per variant and pooled: the success of each side, the paired difference B - A with a 95% interval (Wald, on the
per-scene differences), the discordant pairs (A only / B only) and the exact two-sided McNemar p-value. Pairing
removes the scene-to-scene spread that dominates two independent rates: a scene one side solves the other
usually solves too.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from results_table import load  # noqa: E402


def records(files: list[Path]) -> dict[tuple, bool]:
    """{(variant, task, condition, seed): success} over the files (an episode in two files counts once)."""
    out: dict[tuple, bool] = {}
    for path in files:
        if not path.exists():
            sys.exit(f"{path} does not exist; pass result files written by `guidedvla eval`.")
        name, _, episodes = load(path)
        for (task, condition, seed), success in episodes.items():
            out.setdefault((name, task, condition, seed), success)
    return out


def mcnemar_p(a_only: int, b_only: int) -> float:
    """Exact two-sided McNemar p-value: the binomial test of the discordant pairs against 1/2."""
    n, k = a_only + b_only, min(a_only, b_only)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def compare(pairs: list[tuple[bool, bool]]) -> dict:
    n = len(pairs)
    a = sum(x for x, _ in pairs)
    b = sum(y for _, y in pairs)
    a_only = sum(x and not y for x, y in pairs)
    b_only = sum(y and not x for x, y in pairs)
    diff = (b_only - a_only) / n
    se = math.sqrt(max(0.0, (a_only + b_only) / n - diff**2) / n)
    return {
        "n": n,
        "a": a / n,
        "b": b / n,
        "diff": diff,
        "ci95": (max(-1.0, diff - 1.959964 * se), min(1.0, diff + 1.959964 * se)),
        "a_only": a_only,
        "b_only": b_only,
        "p": mcnemar_p(a_only, b_only),
    }


def table(a_files: list[Path], b_files: list[Path]) -> str:
    a, b = records(a_files), records(b_files)
    common = sorted(set(a) & set(b))
    if not common:
        sys.exit("the two sides share no (variant, task, condition, seed); compare evals of the same scenes.")
    variants = list(dict.fromkeys(k[0] for k in common))
    groups = [(v, [k for k in common if k[0] == v]) for v in variants]
    if len(variants) > 1:
        groups.append(("pooled", common))
    lines = [
        "| variant | scenes | A | B | B - A [95%] | A only / B only | McNemar p |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, keys in groups:
        r = compare([(a[k], b[k]) for k in keys])
        lo, hi = r["ci95"]
        lines.append(
            f"| {name} | {r['n']} | {100 * r['a']:.1f} | {100 * r['b']:.1f} | "
            f"{100 * r['diff']:+.1f} [{round(100 * lo):+d}, {round(100 * hi):+d}] | {r['a_only']} / {r['b_only']} | "
            f"{r['p']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", nargs="+", type=Path, help="result files of side A")
    p.add_argument("--vs", nargs="+", type=Path, required=True, help="result files of side B")
    args = p.parse_args(argv)
    print(table(args.a, args.vs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
