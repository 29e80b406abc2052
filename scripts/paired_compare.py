"""Compare two eval protocols (or two checkpoints) on the same scenes: paired success, episode by episode.

    .venv/bin/python scripts/paired_compare.py runs/demo5/eval_*.json --vs runs/r2/eval_*.json

Episodes are paired by (variant, task, condition, seed), the variant named from each file as in
`results_table.py` (eval_pi0.json and eval_pi0.more.json are both pi0). Only scenes present on both sides count.
Per variant and pooled: the success of each side, the paired difference B - A with a 95% interval (Agresti-Min:
Wald on the paired table with 1/2 added to each cell), the discordant pairs (A only / B only) and the exact
two-sided McNemar p-value, then per row a power line: the scenes the observed discordance needs to resolve a
difference of --resolve points (`guidedvla.stats`, which computes all of it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from results_table import load  # noqa: E402

from guidedvla.stats import RESOLVE, paired  # noqa: E402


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


def table(a_files: list[Path], b_files: list[Path], resolve: float = RESOLVE) -> str:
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
    power = []
    for name, keys in groups:
        r = paired([a[k] for k in keys], [b[k] for k in keys], resolve)
        diff, (lo, hi) = r["difference"]["mean"], r["difference"]["ci95"]
        lines.append(
            f"| {name} | {r['n']} | {100 * r['a']:.1f} | {100 * r['b']:.1f} | "
            f"{100 * diff:+.1f} [{round(100 * lo):+d}, {round(100 * hi):+d}] | {r['a_only']} / {r['b_only']} | "
            f"{r['mcnemar_p']:.3f} |"
        )
        power.append(f"{name}: {r['power']}")
    return "\n".join([*lines, "", *power])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", nargs="+", type=Path, help="result files of side A")
    p.add_argument("--vs", nargs="+", type=Path, required=True, help="result files of side B")
    p.add_argument(
        "--resolve", type=float, default=100 * RESOLVE, help="the difference (points) of the power line"
    )
    args = p.parse_args(argv)
    if not 0 < args.resolve <= 100:
        p.error(f"--resolve {args.resolve} must be a difference in points in (0, 100]")
    print(table(args.a, args.vs, args.resolve / 100))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
