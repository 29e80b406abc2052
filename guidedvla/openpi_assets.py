"""The normalisation statistics of an openpi / official GuidedVLA checkpoint folder.

openpi writes them as `assets/<asset id>/norm_stats.json` beside the weights, where the asset id is the training
data's repo id (it may hold a slash: `assets/ybwowen/libero/norm_stats.json`), in the layout
`{"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}` (`openpi.shared.normalize`). pi0
normalises with the z-score `(x - mean) / (std + 1e-6)` (openpi `transforms.Normalize`; quantile normalisation
is for pi0-FAST and pi0.5 only), so q01/q99 are not read.

    state_norm, action_norm = read_norm_stats("ckpt/")   # guidedvla.data.annotate.Normalizer, eps 1e-6
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from guidedvla.data.annotate import MODEL_DIM, Normalizer
from guidedvla.errors import UserError

NORM_STATS_FILE = "norm_stats.json"
OPENPI_EPS = 1e-6  # openpi Normalize / Unnormalize: std + 1e-6
STATE_KEY, ACTIONS_KEY = "state", "actions"


def norm_stats_path(checkpoint_dir: str | Path, repo: str | None = None) -> Path:
    """The `norm_stats.json` of a checkpoint folder: `assets/<repo>/norm_stats.json`, or the only one under
    `assets/` when `repo` is None. UserError when there is no `assets/` folder, no stats file, the named repo has
    none, or several repos do and `repo` does not choose (no command names one: the message says to keep only
    the checkpoint's own)."""
    assets = Path(checkpoint_dir) / "assets"
    if not assets.is_dir():
        raise UserError(
            f"{Path(checkpoint_dir)} has no assets/ folder with openpi norm stats; copy the checkpoint's "
            "assets/<repo>/norm_stats.json beside model.safetensors"
        )
    found = {p.parent.relative_to(assets).as_posix(): p for p in sorted(assets.rglob(NORM_STATS_FILE))}
    if repo is not None:
        if repo not in found:
            raise UserError(
                f"{assets / repo / NORM_STATS_FILE} does not exist; name one of the repos with stats {sorted(found)}"
            )
        return found[repo]
    if not found:
        raise UserError(
            f"{assets} holds no <repo>/{NORM_STATS_FILE}; copy the checkpoint's norm stats there from its training run"
        )
    if len(found) > 1:
        raise UserError(
            f"{assets} holds norm stats for several repos {sorted(found)}; keep only the assets/<repo> folder of "
            "the data the checkpoint was trained with"
        )
    return next(iter(found.values()))


def _vector(path: Path, stats: dict, key: str, field: str) -> np.ndarray:
    if not isinstance(stats.get(field), list):
        raise UserError(
            f"{path} has no list norm_stats.{key}.{field}; rewrite it with openpi's compute_norm_stats"
        )
    try:
        values = np.asarray(stats[field], dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(
            f"{path}: norm_stats.{key}.{field} is not a list of numbers; rewrite the file"
        ) from None
    if values.ndim != 1 or values.size == 0:
        raise UserError(f"{path}: norm_stats.{key}.{field} is not a flat list of numbers; rewrite the file")
    if not np.isfinite(values).all():
        raise UserError(
            f"{path}: norm_stats.{key}.{field} holds NaN or infinite values; recompute the norm stats"
        )
    return values


def _normalizer(path: Path, norm_stats: dict, key: str, dim: int) -> Normalizer:
    stats = norm_stats.get(key)
    if not isinstance(stats, dict):
        raise UserError(f"{path} has no norm_stats.{key} entry; rewrite it with openpi's compute_norm_stats")
    mean, std = _vector(path, stats, key, "mean"), _vector(path, stats, key, "std")
    if mean.size != std.size:
        raise UserError(
            f"{path}: norm_stats.{key} has {mean.size} means but {std.size} stds; rewrite the file"
        )
    if mean.size > dim:
        raise UserError(f"{path}: norm_stats.{key} has {mean.size} dims, more than the model's {dim}")
    return Normalizer(mean, std, dim, eps=OPENPI_EPS)


def read_norm_stats(
    checkpoint_dir: str | Path, repo: str | None = None, dim: int = MODEL_DIM
) -> tuple[Normalizer, Normalizer]:
    """(state, action) normalisers from a checkpoint folder's openpi norm stats (`norm_stats_path`): float64
    mean/std with openpi's eps, padding to `dim`. UserError, naming the file, when it is not JSON, lacks a key
    or holds a NaN."""
    path = norm_stats_path(checkpoint_dir, repo)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UserError(f"{path} is not JSON; copy the checkpoint's norm stats file again") from None
    norm_stats = data.get("norm_stats") if isinstance(data, dict) else None
    if not isinstance(norm_stats, dict):
        raise UserError(
            f"{path} has no 'norm_stats' object (openpi's layout); rewrite it with compute_norm_stats"
        )
    return _normalizer(path, norm_stats, STATE_KEY, dim), _normalizer(path, norm_stats, ACTIONS_KEY, dim)
