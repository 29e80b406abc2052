"""Compare two eval protocols (or two checkpoints) on the same scenes, per demo variant: the multi-variant form of
`guidedvla compare`, which computes the table.

    .venv/bin/python scripts/paired_compare.py runs/demo5/eval_*.json --vs runs/r2/eval_*.json

Episodes are paired by (variant, task, condition, seed), the variant named from each file as in
`results_table.py` (eval_pi0.json and eval_pi0.more.json are both pi0). Only scenes present on both sides count.
Per variant and pooled: the success of each side, the paired difference B - A with a 95% interval (Agresti-Min),
the discordant pairs (A only / B only), the exact two-sided McNemar p-value and the power line
(`guidedvla.stats`); then whether the sides also share each scene's flow noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from results_table import load  # noqa: E402

from guidedvla.commands.compare import paired_table, pairing, read_results  # noqa: E402
from guidedvla.errors import UserError  # noqa: E402
from guidedvla.stats import RESOLVE  # noqa: E402


def records(files: list[Path]) -> tuple[list[dict], dict[tuple, bool]]:
    """(configs, {(variant, task, condition, seed): success}) over the files (an episode in two files counts
    once)."""
    configs, out = [], {}
    for path in files:
        if not path.exists():
            sys.exit(f"{path} does not exist; pass result files written by `guidedvla eval`.")
        try:
            configs.append(read_results(path)[0])
        except UserError as err:
            sys.exit(str(err))
        name, _, episodes = load(path)
        for (task, condition, seed), success in episodes.items():
            out.setdefault((name, task, condition, seed), success)
    return configs, out


def table(a_files: list[Path], b_files: list[Path], resolve: float = RESOLVE) -> str:
    (a_configs, a), (b_configs, b) = records(a_files), records(b_files)
    try:
        return paired_table(a, b, lambda k: k[0], resolve) + "\n" + pairing(a_configs, b_configs)
    except UserError as err:
        sys.exit(str(err))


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
