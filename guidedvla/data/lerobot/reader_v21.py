"""Reading LeRobot v2.1 (and v2.0) datasets, as lerobot 0.3.3 and openpi's LIBERO converter write them:

    meta/info.json                      codebase_version "v2.1", fps, chunks_size, features, path templates
    meta/episodes.jsonl                 {"episode_index", "tasks": [str], "length"} per line
    meta/tasks.jsonl                    {"task_index", "task"} per line
    meta/episodes_stats.jsonl           {"episode_index", "stats": {feature: {stat: list}}} per line (v2.1)
    meta/stats.json                     the pooled stats (v2.0 only)
    data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet               one file per episode
    videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4     one file per camera, episode

with episode_chunk = episode_index // chunks_size. `LeRobotV21Dataset` answers like `LeRobotV3Dataset` (same
attributes, rows, arrays and errors), so callers need not know the version; only the file lookups differ.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from guidedvla.data.lerobot.reader import LeRobotV3Dataset, _read_json, _reading, check_info, split_cameras
from guidedvla.data.lerobot.stats import aggregate_stats, stats_from_json
from guidedvla.demo import resolve
from guidedvla.errors import UserError

VERSIONS = ("v2.0", "v2.1")


class LeRobotV21Dataset(LeRobotV3Dataset):
    """Read access to a LeRobot v2.1 or v2.0 dataset folder, with `LeRobotV3Dataset`'s interface.

    `episodes[e]` is episodes.jsonl's line for episode e plus its global `dataset_from_index` and
    `dataset_to_index`; `stats` pools episodes_stats.jsonl as lerobot does on loading (v2.0: meta/stats.json).
    `version` is the dataset's codebase_version.
    """

    version = "v2.1"

    def __init__(self, root: str | Path, cache_episodes: int = 16):
        root = resolve(root)
        self.root = Path(root)
        self.info = read_info_v21(self.root)
        self.version = self.info["codebase_version"]
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.camera_keys, self.depth_keys = split_cameras(self.features)
        self.tasks = read_tasks_jsonl(self.root)
        self.episodes = read_episodes_jsonl(self.root, self.info, self.tasks)
        self.stats = read_stats_v21(self.root, self.version)
        self._cache_size = cache_episodes
        self._frames_cache: collections.OrderedDict[tuple, Any] = collections.OrderedDict()

    def _fill(self, template_key: str, episode_index: int, **fields) -> Path:
        self.episode(episode_index)
        chunk = episode_index // int(self.info["chunks_size"])
        try:
            relative = self.info[template_key].format(
                episode_chunk=chunk, episode_index=episode_index, **fields
            )
        except (KeyError, IndexError, ValueError):
            raise UserError(
                f"{self.root / 'meta/info.json'} has a {template_key} {self.info[template_key]!r} with fields "
                "other than episode_chunk, episode_index and video_key; restore it from the dataset's source."
            ) from None
        return self.root / relative

    def data_path(self, episode_index: int) -> Path:
        return self._fill("data_path", episode_index)

    def video_span(self, episode_index: int, camera: str) -> tuple[Path, float, float]:
        """(mp4 path, from_timestamp, to_timestamp) of one camera of one episode: v2.1 gives each its file."""
        self.require(camera)
        path = self._fill("video_path", episode_index, video_key=camera)
        return path, 0.0, int(self.episode(episode_index)["length"]) / self.fps

    def _episode_rows(self, episode_index: int, path: Path, columns: list[str]) -> pa.Table:
        """The episode's whole data file, checked to hold the frame count episodes.jsonl gives."""
        file = pq.ParquetFile(path)
        absent = [c for c in columns if c not in file.schema_arrow.names]
        if absent:
            raise UserError(
                f"data file {path} has no column {absent[0]!r} although meta/info.json lists that feature; "
                "the metadata and the data disagree, re-export the dataset."
            )
        length = int(self.episode(episode_index)["length"])
        if file.metadata.num_rows != length:
            raise UserError(
                f"data file {path} holds {file.metadata.num_rows} frames, meta/episodes.jsonl says episode "
                f"{episode_index} has {length}; the dataset is inconsistent, re-export it."
            )
        return file.read(columns=columns)


def read_info_v21(root: Path) -> dict:
    """`meta/info.json`, checked to be v2.0/v2.1 and to carry what a reader needs."""
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise UserError(f"{path} does not exist; point at the root folder of a LeRobot v2.1 dataset.")
    info = _read_json(path)
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version not in VERSIONS:
        raise UserError(
            f"{path} has codebase_version {version!r}, this reader needs one of {list(VERSIONS)}; open "
            "v3.0 datasets with LeRobotV3Dataset."
        )
    check_info(info, path, ["fps", "chunks_size", "data_path"])
    if not isinstance(info["chunks_size"], int) or info["chunks_size"] < 1:
        raise UserError(
            f"{path} has chunks_size {info['chunks_size']!r}, not a positive integer; restore it."
        )
    return info


def _read_jsonl(path: Path, what: str, keys: Mapping[str, type]) -> list[dict]:
    """The objects of a JSON-lines file, each checked to hold `keys` of the given types."""
    with _reading(path, what):
        text = path.read_text()
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        bad = not isinstance(row, dict) or any(not isinstance(row.get(k), t) for k, t in keys.items())
        if bad:
            raise UserError(
                f"{what} {path} line {n} is not a JSON object with {', '.join(keys)}; the file is damaged, "
                "restore it from the dataset's source."
            )
        rows.append(row)
    return rows


def _check_indices(path: Path, what: str, indices: list[int]) -> None:
    if sorted(indices) != list(range(len(indices))):
        raise UserError(
            f"{what} {path} does not list each index 0..N-1 once; the file is damaged, restore it from the "
            "dataset's source."
        )


def read_tasks_jsonl(root: Path) -> list[str]:
    """The task strings of `meta/tasks.jsonl`, by task_index."""
    path = Path(root) / "meta" / "tasks.jsonl"
    rows = _read_jsonl(path, "tasks file", {"task_index": int, "task": str})
    _check_indices(path, "tasks file", [r["task_index"] for r in rows])
    return [r["task"] for r in sorted(rows, key=lambda r: r["task_index"])]


def read_episodes_jsonl(root: Path, info: Mapping, tasks: list[str]) -> list[dict]:
    """The rows of `meta/episodes.jsonl` by episode_index, with their global frame index ranges."""
    path = Path(root) / "meta" / "episodes.jsonl"
    rows = _read_jsonl(path, "episodes file", {"episode_index": int, "tasks": list, "length": int})
    _check_indices(path, "episodes file", [r["episode_index"] for r in rows])
    rows.sort(key=lambda r: r["episode_index"])
    total = int(info.get("total_episodes", len(rows)))
    if len(rows) != total:
        raise UserError(
            f"{Path(root) / 'meta/info.json'} says the dataset holds {total} episodes but {path} lists "
            f"{len(rows)}; its episode metadata is lost or damaged, restore it from the dataset's source."
        )
    start = 0
    for row in rows:
        unknown = [t for t in row["tasks"] if t not in tasks]
        if not row["tasks"] or unknown:
            raise UserError(
                f"episodes file {path} gives episode {row['episode_index']} the tasks {row['tasks']}, which "
                f"{Path(root) / 'meta/tasks.jsonl'} does not list; restore both from the dataset's source."
            )
        row["dataset_from_index"], row["dataset_to_index"] = start, start + row["length"]
        start += row["length"]
    return rows


def read_stats_v21(root: Path, version: str) -> dict[str, dict[str, np.ndarray]]:
    """The dataset stats as lerobot loads them: v2.1 pools meta/episodes_stats.jsonl (every feature over the
    episodes that have it), v2.0 reads meta/stats.json; the other file is the fallback, neither gives {}."""
    pooled = Path(root) / "meta" / "stats.json"
    per_episode = Path(root) / "meta" / "episodes_stats.jsonl"
    order = [per_episode, pooled] if version == "v2.1" else [pooled, per_episode]
    path = next((p for p in order if p.exists()), None)
    if path is None:
        return {}
    try:
        if path == pooled:
            return stats_from_json(_read_json(path))
        rows = _read_jsonl(path, "episode stats file", {"episode_index": int, "stats": dict})
        episodes = [stats_from_json(r["stats"]) for r in rows]
        keys = dict.fromkeys(k for e in episodes for k in e)
        return {k: aggregate_stats([e[k] for e in episodes if k in e]) for k in keys}
    except (AttributeError, KeyError, TypeError, ValueError, IndexError):
        raise UserError(
            f"{path} does not hold min/max/mean/std/count lists of matching shapes per feature; the file is "
            "damaged, restore it from the dataset's source."
        ) from None
