"""Side-by-side timing helpers: interleave the variants so machine noise hits all of them alike.

On a shared 2-core machine, torch's default of 2 threads suffers badly when another process holds a core
(OpenMP workers spin waiting for each other: 10x slower steps were seen here); pass --threads 1 there.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def interleaved_medians(fns: dict[str, Callable[[], object]], repeats: int = 7, warmup: int = 2) -> dict[str, float]:
    """Median seconds per call of each fn, running them round-robin `repeats` times after `warmup` rounds."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def matmul_gflops(n: int = 4096, repeats: int = 5) -> float:
    """This machine's float32 matmul rate now (median of `repeats`), 2 n^3 FLOPs per product: what a big model's
    speed is measured against, in the same run."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9
