"""Paired binary outcomes: two arms (checkpoints, a checkpoint and an intervention, two sweep levels) run on the
same scenes with the same noise, so per scene the pair (a, b) of successes differs only by what the arms do.

`paired(a, b)` gives both rates, the difference b - a with a 95% interval (Agresti-Min: Wald after adding 1/2 to
each cell of the paired 2x2 table, which keeps its coverage at small n where the plain Wald interval collapses to a
point with no or one-sided discordance), the discordant counts (a only, b only), the exact two-sided McNemar
p-value, and a power line: the scenes needed to resolve a difference at the observed discordance
(`scenes_needed`). Pairing removes the scene-to-scene spread
that dominates two independent rates: a scene one arm solves the other usually solves too, and only the
discordant scenes carry information about the difference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Z95 = 1.959964  # two-sided alpha 0.05
Z_POWER = 0.841621  # one-sided quantile of power 0.8
RESOLVE = 0.10  # the difference the power line is stated for (10 points)


def mcnemar_p(a_only: int, b_only: int) -> float:
    """Exact two-sided McNemar p-value: the binomial test of the discordant pairs against 1/2."""
    n, k = a_only + b_only, min(a_only, b_only)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def scenes_needed(discordant: float, difference: float) -> int | None:
    """Paired scenes that resolve `difference` (|p01 - p10|) with McNemar's test at two-sided alpha 0.05 and
    power 0.8 when a fraction `discordant` (p01 + p10) of scenes is discordant: the normal-approximation sample
    size (Connor 1987)

        n = (z_{alpha/2} sqrt(psi) + z_{beta} sqrt(psi - delta^2))^2 / delta^2,   psi = discordant, delta = difference

    rounded up. A difference needs at least that much discordance (psi >= delta), so psi is raised to delta where
    it is smaller. None without discordance or without a difference (nothing to scale from)."""
    delta = abs(difference)
    if discordant <= 0 or delta <= 0:
        return None
    psi = min(1.0, max(discordant, delta))
    n = (Z95 * math.sqrt(psi) + Z_POWER * math.sqrt(max(0.0, psi - delta * delta))) ** 2 / (delta * delta)
    return math.ceil(n - 1e-9)


def paired(a: Sequence[bool], b: Sequence[bool], resolve: float = RESOLVE) -> dict:
    """The paired comparison of outcomes `a` and `b` (one pair per scene, in the same order): n, both rates,
    `difference` {mean, ci95} of b - a (Agresti & Min 2005: the Wald interval of the table with 1/2 added to each
    cell, clipped to [-1, 1]; `mean` is the observed difference), the discordant
    counts `a_only` / `b_only`, `mcnemar_p`, `scenes_needed` to resolve `resolve` at the observed discordance, and
    `power`, that line in words."""
    if len(a) != len(b) or not len(a):
        raise ValueError(f"paired outcomes need one pair per scene, got {len(a)} and {len(b)}")
    n = len(a)
    a_only = sum(bool(x) and not y for x, y in zip(a, b, strict=True))
    b_only = sum(bool(y) and not x for x, y in zip(a, b, strict=True))
    diff = (b_only - a_only) / n
    n12, n21, m = a_only + 0.5, b_only + 0.5, n + 2  # Agresti-Min: 1/2 added to each of the 4 cells
    centre = (n21 - n12) / m
    se = math.sqrt(max(0.0, (n12 + n21) - (n21 - n12) ** 2 / m)) / m
    discordant = (a_only + b_only) / n
    needed = scenes_needed(discordant, resolve)
    if needed is None:
        power = (
            f"no discordant scene in {n}: the scenes a {100 * resolve:.0f}-point difference needs are unknown"
        )
    else:
        power = (
            f"at the observed discordance ({a_only + b_only} of {n} scenes), a {100 * resolve:.0f}-point "
            f"difference needs {needed} scenes to resolve (McNemar, alpha 0.05, power 0.8)"
        )
    return {
        "n": n,
        "a": sum(map(bool, a)) / n,
        "b": sum(map(bool, b)) / n,
        "difference": {"mean": diff, "ci95": [max(-1.0, centre - Z95 * se), min(1.0, centre + Z95 * se)]},
        "a_only": a_only,
        "b_only": b_only,
        "mcnemar_p": mcnemar_p(a_only, b_only),
        "scenes_needed": needed,
        "power": power,
    }
