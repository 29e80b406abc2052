"""A session: the folder of one analysis — manifest, cached records, results, figures, recordings, cells.

```
SESSION/
  manifest.json                    format, code version, bound checkpoints/datasets (content ids),
                                   capture specs, per-namespace record schemas
  hashes.json                      sha256 of checkpoint files by (path, size, mtime): big files hash once
  .lock                            flock'ed (exclusive) around manifest edits, cell transitions and gc
  cache/NAMESPACE/KEY.safetensors  a record: tensors + string metadata (namespace, key parts, code version)
  cells/SWEEP/KEY.json             a sweep cell: params, status pending|running|done|failed, owner, result
  results/NAME.json|.parquet       figures/NAME.png       recordings/NAME.rrd
```

KEY is a hash of (namespace, key parts, code version); key parts name the checkpoint and dataset by content
id, so an entry from other checkpoint bytes, another dataset or another code version is a different file
and is never served.
Every file is written atomically (see `guidedvla.atomic`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import re
import socket
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from guidedvla.atomic import (
    CorruptFileError,
    atomic_path,
    atomic_write_json,
    dumps_json,
    is_temp_file,
    load_tensors,
    read_safetensors_header,
    save_tensors,
    temp_owner_pid,
)
from guidedvla.errors import UserError
from sessions.keys import (
    CACHE_SCHEMA_VERSION,
    canonical,
    canonical_json,
    checkpoint_id,
    code_version,
    dataset_id,
    digest,
    package_version,
)

log = logging.getLogger("sessions")

FORMAT = "guidedvla-session/1"
MANIFEST = "manifest.json"
HASHES = "hashes.json"
LOCK = ".lock"
CACHE_DIR, CELLS_DIR = "cache", "cells"
RESULTS_DIR, FIGURES_DIR, RECORDINGS_DIR = "results", "figures", "recordings"
ENTRY_SUFFIX = ".safetensors"
CELL_STATES = ("pending", "running", "done", "failed")

# safetensors metadata written into every cache entry
META_NAMESPACE, META_PARTS, META_CODE = "session.namespace", "session.key_parts", "session.code"
META_USER, META_CREATED = "session.meta", "session.created"
# key parts whose values are content ids that must be bound in the manifest
BOUND_PARTS = {"checkpoint": "checkpoints", "dataset": "datasets"}

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_', '.', '-' (no slashes)")
    return name


def _ids(value: Any) -> list[str]:
    return [] if value is None else [value] if isinstance(value, str) else list(value)


class NonFiniteRecordError(UserError, ValueError):
    """A record with NaN values was about to be cached."""


def check_no_nan(tensors: Mapping[str, Any], what: str) -> None:
    """Raise NonFiniteRecordError naming `what` and the tensor if any floating tensor/array holds NaN."""
    for name, value in tensors.items():
        if isinstance(value, np.ndarray):
            count = int(np.isnan(value).sum()) if value.dtype.kind in "fc" else 0
        elif hasattr(value, "is_floating_point") and (value.is_floating_point() or value.is_complex()):
            count = int(value.isnan().sum())
        else:
            count = 0
        if count:
            raise NonFiniteRecordError(
                f"{what} has {count} NaN value(s) in {name!r} (shape {tuple(value.shape)}) and was not "
                "stored; the computation that made it diverged: check the checkpoint and inputs, then rerun"
            )


# ------------------------------------------------------------------------------------------------------------
# processes and the session lock


def _process_start(pid: int) -> str | None:
    """Start time of a live process (from /proc), '' where /proc is absent, None if no such live process."""
    proc = Path("/proc")
    if not proc.is_dir():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return ""
    try:
        fields = (proc / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]  # state, starttime (fields 3 and 22 of proc(5))


def _this_process() -> dict[str, Any]:
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": _process_start(os.getpid())}


def _owner_alive(owner: Mapping[str, Any] | None) -> bool:
    """Whether the process that claimed something still runs; a process on another host is assumed alive."""
    if not owner:
        return False
    if owner.get("host") != socket.gethostname():
        return True
    start = _process_start(int(owner["pid"]))
    return start is not None and start in ("", owner.get("start"))


class _SessionLock:
    """Exclusive flock on SESSION/.lock: serialises writers across processes and threads; re-entrant."""

    def __init__(self, path: Path):
        self.path = path
        self._local = threading.local()

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        if getattr(self._local, "depth", 0):
            self._local.depth += 1
            try:
                yield
            finally:
                self._local.depth -= 1
            return
        # a fresh open file description per holder, so threads of one process exclude each other too
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            self._local.depth = 1
            try:
                yield
            finally:
                self._local.depth = 0
        finally:
            os.close(fd)


_LOCKS: dict[Path, _SessionLock] = {}
_LOCKS_GUARD = threading.Lock()


def _lock_for(root: Path) -> _SessionLock:
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(root, _SessionLock(root / LOCK))


# ------------------------------------------------------------------------------------------------------------
# cache entries


@dataclass(frozen=True)
class Record:
    """A cached record: named tensors (torch or numpy, as saved) and JSON metadata."""

    tensors: dict[str, Any]
    meta: dict[str, Any]


@dataclass(frozen=True)
class EntryInfo:
    """A cache file found on disk (cheap: no header read)."""

    namespace: str
    key: str
    path: Path
    size: int
    mtime: float


class CacheEntry:
    """One cached record, addressed by (namespace, key parts, code version). Get one from `Session.cache`."""

    def __init__(self, session: Session, namespace: str, key_parts: dict[str, Any], code: dict[str, Any]):
        self.session = session
        self.namespace = namespace
        self.key_parts = key_parts
        self.code = code
        self.key = digest({"namespace": namespace, "parts": key_parts, "code": code})[:32]
        self.path = session.root / CACHE_DIR / namespace / f"{self.key}{ENTRY_SUFFIX}"

    def describe(self) -> str:
        """`namespace/key` plus the scalar key parts, e.g. `attention/3f2a9c01d4e5 (episode=3, frame=10)`."""
        shown = ", ".join(
            f"{k}={v}"
            for k, v in self.key_parts.items()
            if k not in BOUND_PARTS and k != "capture" and isinstance(v, int | float | str)
        )
        return f"{self.namespace}/{self.key[:12]}" + (f" ({shown})" if shown else "")

    def __repr__(self) -> str:
        return f"CacheEntry({self.describe()})"

    def _identity(self) -> dict[str, str]:
        return {
            META_NAMESPACE: self.namespace,
            META_PARTS: canonical_json(self.key_parts),
            META_CODE: canonical_json(self.code),
        }

    def _check_identity(self, metadata: Mapping[str, str]) -> None:
        if any(metadata.get(k) != v for k, v in self._identity().items()):
            raise CorruptFileError("its metadata does not match its key")

    def exists(self) -> bool:
        """True if a complete entry for this key is on disk (reads only the header)."""
        try:
            self._check_identity(read_safetensors_header(self.path).get("__metadata__") or {})
        except (FileNotFoundError, CorruptFileError):
            return False
        return True

    def load(self) -> Record | None:
        """The record, or None if absent or corrupt (a corrupt one is logged in one line and left for gc)."""
        try:
            tensors, metadata = load_tensors(self.path)
            self._check_identity(metadata)
            meta = json.loads(metadata.get(META_USER, "{}"))
        except FileNotFoundError:
            return None
        except (CorruptFileError, ValueError) as err:
            log.warning(
                "corrupt cache entry %s (%s): %s; treating it as missing", self.describe(), self.path, err
            )
            return None
        return Record(tensors, meta)

    def save(self, tensors: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> Record:
        """Store `tensors` (torch tensors / numpy arrays) and JSON-able `meta` atomically; NaN is refused."""
        self.session._check_writable()
        what = f"cache entry {self.describe()}"
        check_no_nan(tensors, what)
        meta_json = dumps_json(dict(meta or {}), indent=None, what=f"the metadata of {what}")
        save_tensors(
            self.path,
            tensors,
            self._identity() | {META_USER: meta_json, META_CREATED: _now()},
            sync_dir=False,  # a lost rename on power loss only means a recompute
        )
        return Record(dict(tensors), json.loads(meta_json))


# ------------------------------------------------------------------------------------------------------------
# sweep cells


class Cell:
    """One sweep cell (a parameter combination) with an atomic status: pending -> running -> done | failed.

    `claim()` is the only way to start one: it refuses a done cell and one a live process is running, and
    takes over one whose process died (an interrupted cell), so a resumed sweep reruns what did not finish.
    Put everything the result depends on (checkpoint id, levels, seeds, episodes) in `params`.
    """

    def __init__(self, session: Session, sweep: str, params: Mapping[str, Any]):
        self.session = session
        self.sweep = _check_name(sweep, "sweep name")
        self.params = canonical(dict(params))
        self.key = digest({"sweep": sweep, "params": self.params})[:16]
        self.path = session.root / CELLS_DIR / sweep / f"{self.key}.json"

    def __repr__(self) -> str:
        return f"Cell({self.sweep}/{self.key} {self.params} {self.status})"

    def state(self) -> dict[str, Any]:
        """The stored state (a fresh pending one if the cell was never written)."""
        try:
            state = json.loads(self.path.read_text())
            if state.get("status") in CELL_STATES:
                return state
            raise ValueError(f"unknown status {state.get('status')!r}")
        except FileNotFoundError:
            pass
        except ValueError as err:
            log.warning("unreadable sweep cell %s (%s); treating it as pending", self.path, err)
        return {
            "sweep": self.sweep,
            "key": self.key,
            "params": self.params,
            "status": "pending",
            "attempts": 0,
            "owner": None,
            "created": _now(),
            "updated": _now(),
            "result": None,
            "error": None,
        }

    @property
    def status(self) -> str:
        return self.state()["status"]

    @property
    def interrupted(self) -> bool:
        """Running, but the process that claimed it is gone: the next `claim()` reruns it."""
        state = self.state()
        return state["status"] == "running" and not _owner_alive(state["owner"])

    @property
    def result(self) -> Any:
        """The result of a done cell, else None."""
        state = self.state()
        return state["result"] if state["status"] == "done" else None

    def _write(self, state: dict[str, Any]) -> None:
        state["updated"] = _now()
        atomic_write_json(self.path, state)

    def ensure(self) -> None:
        """Write the cell as pending if it is not on disk yet (a sweep's plan is visible before it runs)."""
        with self.session.lock():
            if not self.path.exists():
                self._write(self.state())

    def claim(self, *, retry_failed: bool = True, force: bool = False) -> bool:
        """Mark the cell running for this process; False if it is done, or running in a live process.

        `force` takes over a running cell whatever its owner (use it for an owner on another host known dead).
        """
        with self.session.lock():
            state = self.state()
            status = state["status"]
            if status == "done" or (status == "failed" and not retry_failed):
                return False
            if status == "running" and not force:
                if _owner_alive(state["owner"]):
                    return False
                log.info(
                    "sweep cell %s/%s was interrupted (%s); running it again",
                    self.sweep,
                    self.key,
                    state["owner"],
                )
            state.update(status="running", owner=_this_process(), attempts=state["attempts"] + 1, error=None)
            self._write(state)
            return True

    def _finish(self, status: str, **fields: Any) -> None:
        with self.session.lock():
            state = self.state()
            me = _this_process()
            if state["status"] != "running" or state["owner"] != me:
                raise RuntimeError(
                    f"sweep cell {self.sweep}/{self.key} is {state['status']} (owner {state['owner']}); "
                    "claim() it in this process before finishing it"
                )
            state.update(status=status, owner=None, **fields)
            self._write(state)

    def finish(self, result: Any) -> None:
        """Record the JSON-able `result` and mark the cell done (it will never run again)."""
        self._finish(
            "done", result=json.loads(dumps_json(result, what=f"the result of cell {self.sweep}/{self.key}"))
        )

    def fail(self, error: str) -> None:
        """Mark the cell failed with a message; `claim()` retries it unless `retry_failed=False`."""
        self._finish("failed", error=str(error))


# ------------------------------------------------------------------------------------------------------------
# the session


@dataclass(frozen=True)
class Removal:
    """A file `Session.gc` removed (or would remove): kind is 'stale', 'corrupt' or 'temp'."""

    path: Path
    size: int
    kind: str
    reason: str


class Session:
    """An analysis folder. `Session.open(path, create=True)`; see the module docstring for the layout."""

    def __init__(self, root: Path, *, readonly: bool = False):
        self.root = root
        self.readonly = readonly
        self._lock = _lock_for(root)
        self._manifest = self._read_manifest()
        self._hash_memo: dict[str, list] | None = None

    @classmethod
    def open(cls, path: str | os.PathLike, *, create: bool = False, readonly: bool = False) -> Session:
        """Open the session at `path`; with `create`, make it (and the folder) if absent.

        A `readonly` session never writes (not even its lock file): for listing and inspecting.
        """
        root = Path(path).expanduser().resolve()
        manifest = root / MANIFEST
        code = {"package": package_version(), "store": CACHE_SCHEMA_VERSION}
        if not manifest.is_file():
            if not create or readonly:
                raise UserError(
                    f"{root} is not a session folder (no {MANIFEST}); pass a folder an analysis wrote into, "
                    "or run `guidedvla sessions list` to find one"
                )
            root.mkdir(parents=True, exist_ok=True)
            with _lock_for(root).hold():
                if not manifest.is_file():
                    now = _now()
                    atomic_write_json(
                        manifest,
                        {
                            "format": FORMAT,
                            "created": now,
                            "updated": now,
                            "code": code,
                            "checkpoints": {},
                            "datasets": {},
                            "captures": {},
                            "schemas": {},
                        },
                    )
        session = cls(root, readonly=readonly)
        if not readonly and session.manifest.get("code") != code:
            with session.edit_manifest() as m:
                m["code"] = code
        return session

    def __repr__(self) -> str:
        return f"Session({str(self.root)!r})"

    # -- manifest --------------------------------------------------------------------------------------------

    def _read_manifest(self) -> dict[str, Any]:
        path = self.root / MANIFEST
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{self.root} is not a session folder (no {MANIFEST})") from None
        except ValueError as err:
            raise UserError(
                f"{path} is not valid JSON ({err}); restore it or delete the session folder"
            ) from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise UserError(
                f"{path} is not a {FORMAT} manifest (format {manifest.get('format')!r}); "
                "open it with the version of guidedvla that wrote it"
            )
        return manifest

    @property
    def manifest(self) -> dict[str, Any]:
        """The manifest as last read or written by this object (do not mutate it: use `edit_manifest`)."""
        return self._manifest

    def reload(self) -> dict[str, Any]:
        """Re-read the manifest (other processes may have bound checkpoints or datasets)."""
        self._manifest = self._read_manifest()
        return self._manifest

    def _check_writable(self) -> None:
        if self.readonly:
            raise RuntimeError(f"{self} was opened readonly")

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """Exclusive lock on the session across processes (re-entrant within a thread)."""
        return self._lock.hold()

    @contextlib.contextmanager
    def edit_manifest(self) -> Iterator[dict[str, Any]]:
        """Read-modify-write the manifest under the lock; written atomically when the block exits cleanly."""
        self._check_writable()
        with self.lock():
            manifest = self._read_manifest()
            yield manifest
            manifest["updated"] = _now()
            atomic_write_json(self.root / MANIFEST, manifest)
            self._manifest = manifest

    # -- content ids -----------------------------------------------------------------------------------------

    def checkpoint_id(self, path: str | os.PathLike) -> str:
        """sha256 content id of a checkpoint file/folder; remembered by (path, size, mtime) in hashes.json."""
        if self._hash_memo is None:
            try:
                self._hash_memo = json.loads((self.root / HASHES).read_text())
            except (FileNotFoundError, ValueError):
                self._hash_memo = {}
        before = dict(self._hash_memo)
        cid = checkpoint_id(path, self._hash_memo)
        fresh = {k: v for k, v in self._hash_memo.items() if before.get(k) != v}
        if fresh and not self.readonly:
            with self.lock():
                try:
                    on_disk = json.loads((self.root / HASHES).read_text())
                except (FileNotFoundError, ValueError):
                    on_disk = {}
                self._hash_memo = on_disk | fresh
                atomic_write_json(self.root / HASHES, self._hash_memo)
        return cid

    def _bind(self, table: str, name: str, content_id: str, path: Path) -> None:
        entry = {"id": content_id, "path": str(path)}
        with self.lock():
            current = self.reload()[table].get(name)
            if current and {k: current.get(k) for k in entry} == entry:
                return
            with self.edit_manifest() as m:
                m[table][name] = entry | {"bound": _now()}
        if current and current["id"] != content_id:
            log.info(
                "%s %s changed; entries made from its old content are no longer served", table[:-1], name
            )

    def bind_checkpoint(self, path: str | os.PathLike, name: str | None = None) -> str:
        """Record the checkpoint at `path` in the manifest as `name` (default: resolved path); return its id.

        Pass the id as `key_parts["checkpoint"]`. Rebinding a name to new bytes makes the old entries stale.
        """
        path = Path(path).resolve()
        cid = self.checkpoint_id(path)
        self._bind("checkpoints", name or str(path), cid, path)
        return cid

    def bind_dataset(self, root: str | os.PathLike, name: str | None = None) -> str:
        """Record a LeRobot v3 dataset (id = hash of its meta/info.json and meta/episodes); return its id."""
        root = Path(root).resolve()
        did = dataset_id(root)
        self._bind("datasets", name or str(root), did, root)
        return did

    def _bound_ids(self, table: str) -> set[str]:
        return {entry["id"] for entry in self._manifest.get(table, {}).values()}

    # -- cache -----------------------------------------------------------------------------------------------

    def cache(self, namespace: str, key_parts: Mapping[str, Any], *, schema: int = 1) -> CacheEntry:
        """The cache entry for `key_parts` (JSON-able; dataclasses allowed) in `namespace`.

        `key_parts["checkpoint"]` / `["dataset"]` must be ids returned by `bind_checkpoint` / `bind_dataset`
        (a str or a list of them); a `"capture"` spec is also recorded in the manifest. `schema` is the
        probe's record-format version: bump it and old entries are no longer served.
        """
        _check_name(namespace, "cache namespace")
        parts = canonical(dict(key_parts))
        for part, table in BOUND_PARTS.items():
            unbound = [i for i in _ids(parts.get(part)) if i not in self._bound_ids(table)]
            if unbound:
                self.reload()  # another process may have bound it since this one last read the manifest
                unbound = [i for i in unbound if i not in self._bound_ids(table)]
            if unbound:
                raise ValueError(
                    f"{part} id {unbound[0]!r} is not bound to {self}; "
                    f"pass the id that session.bind_{part}(path) returns"
                )
        capture = parts.get("capture")
        capture_key = digest(capture)[:16] if capture is not None else None
        if not self.readonly and (
            self._manifest.get("schemas", {}).get(namespace) != schema
            or (capture_key and capture_key not in self._manifest.get("captures", {}))
        ):
            with self.edit_manifest() as m:
                m.setdefault("schemas", {})[namespace] = schema
                if capture_key:
                    m.setdefault("captures", {})[capture_key] = capture
        return CacheEntry(self, namespace, parts, code_version(schema))

    def get_or_compute(
        self,
        namespace: str,
        key_parts: Mapping[str, Any],
        compute: Callable[[], Mapping[str, Any] | tuple[Mapping[str, Any], Mapping[str, Any]]],
        *,
        schema: int = 1,
    ) -> Record:
        """The cached record, or `compute()` (tensors, or (tensors, meta)) stored and returned.

        A corrupt entry counts as missing. Two processes racing on one key may both compute; the last wins.
        """
        entry = self.cache(namespace, key_parts, schema=schema)
        record = entry.load()
        if record is not None:
            return record
        computed = compute()
        tensors, meta = computed if isinstance(computed, tuple) else (computed, {})
        return entry.save(tensors, meta)

    def list_entries(self, namespace: str | None = None) -> list[EntryInfo]:
        """Cache files on disk (temp files excluded), by namespace then key. Cheap: no file is opened."""
        base = self.root / CACHE_DIR
        if namespace is not None:
            folders = [base / _check_name(namespace, "cache namespace")]
        else:
            folders = sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        infos = []
        for folder in folders:
            if not folder.is_dir():
                continue
            for item in os.scandir(folder):
                if item.name.endswith(ENTRY_SUFFIX) and not item.name.startswith(".") and item.is_file():
                    st = item.stat()
                    key = item.name[: -len(ENTRY_SUFFIX)]
                    infos.append(EntryInfo(folder.name, key, Path(item.path), st.st_size, st.st_mtime))
        return sorted(infos, key=lambda i: (i.namespace, i.key))

    def entry_status(self, info: EntryInfo) -> str:
        """'valid', or 'stale: why' (other checkpoint, dataset or code version), or 'corrupt: why'."""
        try:
            metadata = read_safetensors_header(info.path).get("__metadata__") or {}
        except FileNotFoundError:
            return "corrupt: removed while being read"
        except CorruptFileError as err:
            return f"corrupt: {err}"
        try:
            namespace = metadata[META_NAMESPACE]
            parts = json.loads(metadata[META_PARTS])
            code = json.loads(metadata[META_CODE])
        except (KeyError, ValueError):
            return "corrupt: not a session cache entry (its metadata is missing)"
        if (
            namespace != info.namespace
            or digest({"namespace": namespace, "parts": parts, "code": code})[:32] != info.key
        ):
            return "corrupt: its metadata does not match its file name"
        current = code_version(self._manifest.get("schemas", {}).get(namespace, code.get("schema", 1)))
        if code != current:
            return f"stale: made by code {code}, current is {current}"
        for part, table in BOUND_PARTS.items():
            unbound = [i for i in _ids(parts.get(part)) if i not in self._bound_ids(table)]
            if unbound:
                return f"stale: {part} {unbound[0][:12]} is no longer bound to the session"
        return "valid"

    # -- results, figures, recordings ------------------------------------------------------------------------

    def _artifact_path(
        self, folder: str, name: str, default_suffix: str | None, suffixes: tuple = ()
    ) -> Path:
        rel = PurePosixPath(name)
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            raise ValueError(f"artifact name {name!r} must be a relative path inside the session")
        if default_suffix and rel.suffix.lower() not in suffixes:
            rel = rel.with_name(rel.name + default_suffix)
        path = self.root / folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def results_path(self, name: str) -> Path:
        """Path of `results/NAME` (folder made); write it through `guidedvla.atomic.atomic_path`."""
        return self._artifact_path(RESULTS_DIR, name, None)

    def write_result(self, name: str, obj: Any) -> Path:
        """Write a result atomically: `.json` for JSON-able values, `.parquet` for tables.

        Without a suffix, a pyarrow Table or pandas DataFrame becomes NAME.parquet, anything else NAME.json;
        `.parquet` also takes a dict of columns or a list of row dicts. Returns the path written.
        """
        suffix = PurePosixPath(name).suffix.lower()
        if suffix not in (".json", ".parquet"):
            suffix = ".parquet" if _is_table(obj) else ".json"
            name += suffix
        path = self.results_path(name)
        if suffix == ".json":
            return atomic_write_json(path, obj)
        import pyarrow.parquet as pq

        table = _to_table(obj)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path

    def read_result(self, name: str) -> Any:
        """A result written by `write_result`: the JSON value, or a pyarrow Table for Parquet."""
        path = self.root / RESULTS_DIR / name
        if path.suffix.lower() not in (".json", ".parquet"):
            found = [p for p in (path.with_name(path.name + s) for s in (".json", ".parquet")) if p.is_file()]
            path = found[0] if found else path.with_name(path.name + ".json")
        if not path.is_file():
            raise UserError(f"{path} does not exist; run the analysis that writes result {name!r} first")
        if path.suffix.lower() == ".json":
            return json.loads(path.read_text())
        import pyarrow.parquet as pq

        return pq.read_table(path)

    def figure_path(self, name: str) -> Path:
        """Path of `figures/NAME` (.png added unless it ends in .png/.svg/.pdf/.jpg)."""
        return self._artifact_path(FIGURES_DIR, name, ".png", (".png", ".svg", ".pdf", ".jpg", ".jpeg"))

    def write_figure(self, name: str, figure: Any, **savefig_kwargs: Any) -> Path:
        """Save a matplotlib figure atomically into figures/; returns the path."""
        path = self.figure_path(name)
        with atomic_path(path) as tmp:
            figure.savefig(tmp, format=path.suffix[1:], **savefig_kwargs)
        return path

    def recording_path(self, name: str) -> Path:
        """Path of `recordings/NAME.rrd` (folder made)."""
        return self._artifact_path(RECORDINGS_DIR, name, ".rrd", (".rrd",))

    def artifacts(self) -> dict[str, list[Path]]:
        """Files under results/, figures/ and recordings/ (temp files excluded)."""
        out = {}
        for folder in (RESULTS_DIR, FIGURES_DIR, RECORDINGS_DIR):
            base = self.root / folder
            files = (
                sorted(p for p in base.rglob("*") if p.is_file() and not is_temp_file(p))
                if base.is_dir()
                else []
            )
            out[folder] = files
        return out

    # -- sweep cells -----------------------------------------------------------------------------------------

    def cell(self, sweep: str, params: Mapping[str, Any]) -> Cell:
        """The cell of `sweep` for `params` (JSON-able), written as pending if new."""
        cell = Cell(self, sweep, params)
        if not self.readonly and not cell.path.exists():
            cell.ensure()
        return cell

    def cells(self, sweep: str | None = None) -> list[Cell]:
        """The cells on disk, of one sweep or all, in a stable order."""
        base = self.root / CELLS_DIR
        pattern = f"{_check_name(sweep, 'sweep name')}/*.json" if sweep else "*/*.json"
        cells = []
        for path in sorted(base.glob(pattern)) if base.is_dir() else []:
            if is_temp_file(path):
                continue
            try:
                state = json.loads(path.read_text())
                cells.append(Cell(self, path.parent.name, state["params"]))
            except (ValueError, KeyError, TypeError) as err:
                log.warning("unreadable sweep cell %s (%s); skipping it", path, err)
        return cells

    # -- garbage collection ----------------------------------------------------------------------------------

    def gc(self, *, dry_run: bool = False) -> list[Removal]:
        """Remove cache entries that are stale or corrupt and temp files whose writer is gone; returns them.

        With `dry_run`, nothing is removed (and a readonly session may be used).
        """
        if not dry_run:
            self._check_writable()
        guard = contextlib.nullcontext() if self.readonly else self.lock()
        with guard:
            self.reload()
            removals = []
            for info in self.list_entries():
                status = self.entry_status(info)
                if status != "valid":
                    kind, _, reason = status.partition(": ")
                    removals.append(Removal(info.path, info.size, kind, reason))
            for path in sorted(self.root.rglob(".*")):
                if path.is_file() and is_temp_file(path) and _process_start(temp_owner_pid(path)) is None:
                    removals.append(
                        Removal(path, path.stat().st_size, "temp", "left by an interrupted write")
                    )
            if not dry_run:
                for removal in removals:
                    removal.path.unlink(missing_ok=True)
                for folder in {r.path.parent for r in removals}:
                    if folder.parent == self.root / CACHE_DIR and not any(folder.iterdir()):
                        folder.rmdir()
        return removals


def _is_table(obj: Any) -> bool:
    kind = type(obj)
    return (
        kind.__module__.startswith("pyarrow") and kind.__name__ == "Table"
    ) or kind.__name__ == "DataFrame"


def _to_table(obj: Any):
    import pyarrow as pa

    if isinstance(obj, pa.Table):
        return obj
    if type(obj).__name__ == "DataFrame":
        return pa.Table.from_pandas(obj, preserve_index=False)
    if isinstance(obj, Mapping):
        return pa.table(dict(obj))
    if isinstance(obj, list):
        return pa.Table.from_pylist(obj)
    raise TypeError(
        f"a Parquet result takes a table, a dict of columns or a list of rows, not {type(obj).__name__}"
    )
