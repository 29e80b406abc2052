"""`guidedvla compare`: two sets of `guidedvla eval` results, scene by scene (the paired difference of success with
its interval, the discordant scenes, the exact McNemar p and the power line of `guidedvla.stats.paired`).

Episodes are paired by (task, condition, seed); only scenes both sides ran count. Results evaluated with the same
`--noise-seed` also share each scene's flow noise (common random numbers), and the output says whether they do: a
pair that shares only its scenes still differs by the sampling noise of the flow, which decides about a fifth of
the demo's outcomes (docs/results.md, "Actions per chunk").
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from pathlib import Path

from guidedvla.cli import existing_path
from guidedvla.errors import UserError
from guidedvla.stats import RESOLVE, paired

GROUPS = ("task", "condition", "none")


def read_results(path: str | Path) -> tuple[dict, dict[tuple, bool]]:
    """(config, {(task, condition, seed): success}) of one `guidedvla eval` results file; UserError naming the
    file when it is not one."""
    try:
        data = json.loads(Path(path).read_text())
        config = data["config"]
        if not isinstance(config, dict):
            raise TypeError("its config is not an object")
        episodes = {(e["task"], e["condition"], int(e["seed"])): bool(e["success"]) for e in data["episodes"]}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(
            f"{path} is not a results file of `guidedvla eval` ({type(err).__name__}: {err}); pass the --out "
            "file an eval wrote"
        ) from None
    return config, episodes


def noise_of(config: dict) -> tuple | None:
    """What a result's flow noise was keyed by: (scheme, noise seed), or None for torch's global RNG."""
    return (config.get("noise"), config["noise_seed"]) if "noise_seed" in config else None


def pairing(a_configs: Iterable[dict], b_configs: Iterable[dict]) -> str:
    """One sentence: whether the two sides share each scene's flow noise as well as the scene."""
    noises = {noise_of(c) for c in [*a_configs, *b_configs]}
    if len(noises) == 1 and None not in noises:
        ((scheme, seed),) = noises
        return f"paired by scene and by flow noise ({scheme}, noise seed {seed}): common random numbers"
    return (
        "paired by scene only: the two sides' flow noise was not drawn alike (evaluate both with the same "
        "`--noise-seed` for common random numbers)"
    )


def paired_table(a: dict[tuple, bool], b: dict[tuple, bool], group, resolve: float = RESOLVE) -> str:
    """The Markdown table of B - A per group (`group(key)` names a key's row; a pooled row closes a table of
    several groups) and a power line per row."""
    common = sorted(set(a) & set(b))
    if not common:
        raise UserError(
            "the two sides share no (task, condition, seed); compare evaluations of the same scenes"
        )
    names = list(dict.fromkeys(group(k) for k in common))
    rows = [(n, [k for k in common if group(k) == n]) for n in names]
    if len(names) > 1:
        rows.append(("pooled", common))
    lines = [
        "| group | scenes | A | B | B - A [95%] | A only / B only | McNemar p |",
        "|---|---|---|---|---|---|---|",
    ]
    power = []
    for name, keys in rows:
        r = paired([a[k] for k in keys], [b[k] for k in keys], resolve)
        diff, (lo, hi) = r["difference"]["mean"], r["difference"]["ci95"]
        lines.append(
            f"| {name} | {r['n']} | {100 * r['a']:.1f} | {100 * r['b']:.1f} | "
            f"{100 * diff:+.1f} [{round(100 * lo):+d}, {round(100 * hi):+d}] | {r['a_only']} / {r['b_only']} | "
            f"{r['mcnemar_p']:.3f} |"
        )
        power.append(f"{name}: {r['power']}")
    return "\n".join([*lines, "", *power])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="two evaluations scene by scene: paired difference, McNemar, power")
    p.add_argument(
        "a", nargs="+", type=existing_path, help="results files of side A (`guidedvla eval --out`)"
    )
    p.add_argument("--vs", nargs="+", required=True, type=existing_path, help="results files of side B")
    p.add_argument(
        "--by", choices=GROUPS, default="task", help="one row per task (default), condition or none"
    )
    p.add_argument(
        "--resolve", type=float, default=100 * RESOLVE, help="the difference (points) the power line is for"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not 0 < args.resolve <= 100:
        raise UserError(f"--resolve {args.resolve} must be a difference in points in (0, 100]")
    sides = []
    for files in (args.a, args.vs):
        configs, episodes = [], {}
        for path in files:
            config, eps = read_results(path)
            configs.append(config)
            for key, success in eps.items():
                episodes.setdefault(key, success)  # a scene in two files counts once
        sides.append((configs, episodes))
    (a_configs, a), (b_configs, b) = sides
    index = {"task": 0, "condition": 1}.get(args.by)
    group = (lambda k: "all") if index is None else (lambda k: k[index])  # noqa: E731
    print(paired_table(a, b, group, args.resolve / 100))
    print(pairing(a_configs, b_configs))
    return 0
