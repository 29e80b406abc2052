"""Cache keys: content hashes of checkpoints and datasets, canonical JSON of specs, and the code version.

A key never contains a path: moving a checkpoint keeps its cache, rewriting it in place invalidates it.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import os
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from guidedvla.errors import UserError

DISTRIBUTION = "guidedvla-workbench"
# Bump when the session layout or the entry metadata written by sessions/ changes. Each probe passes its own
# `schema=` to `Session.cache` and bumps that when its record format changes.
CACHE_SCHEMA_VERSION = 1

# (size, mtime_ns, sha256) per resolved file path, persisted by a session so big files are hashed once
HashMemo = dict[str, list]


def canonical(obj: Any) -> Any:
    """A JSON-ready, order-independent form of a key part: dataclasses and mappings become sorted dicts.

    Paths are refused (cache keys are content hashes), as are NaN and values JSON cannot say exactly.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        if not all(isinstance(k, str) for k in obj):
            raise TypeError(f"key part mapping has non-string keys: {list(obj)!r}")
        return {k: canonical(obj[k]) for k in sorted(obj)}
    if isinstance(obj, list | tuple):
        return [canonical(v) for v in obj]
    if isinstance(obj, set | frozenset):
        return sorted((canonical(v) for v in obj), key=canonical_json)
    if isinstance(obj, enum.Enum):
        return canonical(obj.value)
    if isinstance(obj, np.generic):
        return canonical(obj.item())
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"key part {obj!r} is not a finite number")
        return obj
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, os.PathLike):
        raise TypeError(
            f"key part {os.fspath(obj)!r} is a path; cache keys are content hashes — "
            "pass session.bind_checkpoint(path) / session.bind_dataset(path) ids instead"
        )
    raise TypeError(f"key part of type {type(obj).__name__} cannot be part of a cache key")


def canonical_json(obj: Any) -> str:
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def digest(obj: Any) -> str:
    """sha256 hex of the canonical JSON of `obj` (a dict, a dataclass, a list ...)."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def file_sha256(path: Path, memo: HashMemo | None = None) -> str:
    """sha256 of a file's bytes; with `memo`, reused while the file's (size, mtime) are unchanged."""
    path = Path(path).resolve()
    st = path.stat()
    key = str(path)
    if memo is not None and key in memo and memo[key][:2] == [st.st_size, st.st_mtime_ns]:
        return memo[key][2]
    with open(path, "rb") as f:
        sha = hashlib.file_digest(f, "sha256").hexdigest()
    if memo is not None:
        memo[key] = [st.st_size, st.st_mtime_ns, sha]
    return sha


def _visible_files(folder: Path) -> list[Path]:
    return sorted(
        p
        for p in folder.rglob("*")
        if p.is_file() and not any(s.startswith(".") for s in p.relative_to(folder).parts)
    )


def checkpoint_id(path: str | os.PathLike, memo: HashMemo | None = None) -> str:
    """Content id of a checkpoint: sha256 of the file, or for a folder the hash of its (name, sha256) list.

    A single file's id equals `sha256sum FILE`.
    """
    path = Path(path)
    if path.is_file():
        return file_sha256(path, memo)
    if not path.is_dir():
        raise UserError(f"checkpoint {path} does not exist; pass a .safetensors file or a checkpoint folder")
    files = _visible_files(path)
    if not files:
        raise UserError(
            f"checkpoint folder {path} holds no files; pass the folder the checkpoint was saved to"
        )
    return digest([[p.relative_to(path).as_posix(), file_sha256(p, memo)] for p in files])


def dataset_id(root: str | os.PathLike) -> str:
    """Identity of a LeRobot dataset: the hash of the bytes of `meta/info.json` and its episode metadata (v3.0:
    `meta/episodes/`; v2.1: `meta/episodes.jsonl`, `tasks.jsonl` and the stats files)."""
    root = Path(root)
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise UserError(f"dataset {root} has no meta/info.json; pass the root folder of a LeRobot dataset")
    episodes = root / "meta" / "episodes"
    episode_files = _visible_files(episodes) if episodes.is_dir() else []
    if not episode_files:
        names = ("episodes.jsonl", "tasks.jsonl", "episodes_stats.jsonl", "stats.json")
        episode_files = [root / "meta" / n for n in names if (root / "meta" / n).is_file()]
    if not episode_files or not (root / "meta" / "episodes.jsonl").is_file() and not episodes.is_dir():
        raise UserError(
            f"dataset {root} has neither meta/episodes/ (v3.0) nor meta/episodes.jsonl (v2.1); it is not a "
            "complete LeRobot dataset, copy or rewrite it"
        )
    return digest([[p.relative_to(root).as_posix(), file_sha256(p)] for p in [info, *episode_files]])


def package_version() -> str:
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        import guidedvla

        return guidedvla.__version__


def code_version(schema: int = 1) -> dict[str, Any]:
    """What a record depends on besides its inputs: the package, the store format, the probe's schema."""
    return {"package": package_version(), "store": CACHE_SCHEMA_VERSION, "schema": int(schema)}
