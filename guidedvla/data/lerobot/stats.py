"""Dataset statistics in lerobot's layout: one episode's stats per feature, pooled over episodes.

Each episodes-parquet row carries its episode's stats as columns `stats/<feature>/<stat>`; `meta/stats.json`
holds the pool of all of them, which the writer keeps up to date one episode at a time (pooling is associative).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

PIXEL_SAMPLES = 50_000
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def feature_stats(values: np.ndarray, feature: Mapping) -> dict[str, np.ndarray]:
    """One episode's stats of one feature, shaped like lerobot's: cameras per channel [3,1,1] in [0,1], depth
    [1,1,1] in the stored unit, masks [1] (mean coverage), vectors [D], scalars [1]; pixel stats come from a
    strided sample of each frame."""
    if values.ndim >= 3:  # pixels: a strided sample of about PIXEL_SAMPLES per channel is plenty
        stride = max(1, int(np.ceil(np.sqrt(np.prod(values.shape[:3]) / PIXEL_SAMPLES))))
        channels = 3 if feature["dtype"] == "video" else 1
        x = values[:, ::stride, ::stride].reshape(-1, channels).astype(np.float64)
        x = x / 255.0 if feature["dtype"] == "video" else x
        shape = {"video": (3, 1, 1), "image": (1, 1, 1)}.get(feature["dtype"], (1,))
    else:
        x = values.reshape(len(values), -1).astype(np.float64)
        shape = (x.shape[1],)
    stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        **{name: np.quantile(x, q, axis=0) for name, q in QUANTILES.items()},
    }
    stats = {k: v.reshape(shape) for k, v in stats.items()}
    stats["count"] = np.array([len(values)])
    return stats


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stats over episodes: min/max/mean/std/count pooled exactly; quantiles as the count-weighted mean of
    the episodes' quantiles (lerobot's `aggregate_stats` approximation)."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    weights = (counts / counts.sum()).reshape(-1, *[1] * per_episode[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in per_episode])
    mean = (weights * means).sum(0)
    variance = (weights * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.stack([s["min"] for s in per_episode]).min(0),
        "max": np.stack([s["max"] for s in per_episode]).max(0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(counts.sum())]),
    }
    for name in QUANTILES:
        if all(name in s for s in per_episode):
            out[name] = (weights * np.stack([s[name] for s in per_episode])).sum(0)
    return out


def row_stats(row: Mapping[str, Any], key: str) -> dict[str, np.ndarray]:
    """One feature's stats from an episodes-parquet row (columns `stats/<key>/<stat>`)."""
    prefix = f"stats/{key}/"
    return {k[len(prefix) :]: np.asarray(v) for k, v in row.items() if k.startswith(prefix)}


def stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    """Stats as `meta/stats.json` holds them (nested lists)."""
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def stats_from_json(raw: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """`meta/stats.json` as arrays, per feature and stat."""
    return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items()}
