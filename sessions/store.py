"""A session: the folder of one analysis. `Session` keeps its manifest (bound checkpoints and datasets),
hands out cache entries and sweep cells, writes results, figures and recordings, and collects garbage.

The folder's layout is in `sessions.layout`; entries in `sessions.cache`, cells in `sessions.cells`, the lock
in `sessions.lock`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from guidedvla.atomic import (
    CorruptFileError,
    atomic_path,
    atomic_write_json,
    is_temp_file,
    read_safetensors_header,
    temp_owner_pid,
)
from guidedvla.errors import UserError
from sessions.cache import (
    BOUND_PARTS,
    ENTRY_SUFFIX,
    META_CODE,
    META_NAMESPACE,
    META_PARTS,
    CacheEntry,
    EntryInfo,
    Record,
    content_ids,
)
from sessions.cells import Cell
from sessions.keys import (
    CACHE_SCHEMA_VERSION,
    canonical,
    checkpoint_id,
    code_version,
    dataset_id,
    digest,
    package_version,
)
from sessions.layout import (
    CACHE_DIR,
    CELLS_DIR,
    FIGURES_DIR,
    FORMAT,
    HASHES,
    MANIFEST,
    RECORDINGS_DIR,
    RESULTS_DIR,
    check_name,
    now,
)
from sessions.lock import lock_for, process_start

log = logging.getLogger("sessions")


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
        self._lock = lock_for(root)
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
            with lock_for(root).hold():
                if not manifest.is_file():
                    created = now()
                    atomic_write_json(
                        manifest,
                        {
                            "format": FORMAT,
                            "created": created,
                            "updated": created,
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
            manifest["updated"] = now()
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
                m[table][name] = entry | {"bound": now()}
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
        """Record a LeRobot dataset (id = hash of its meta/info.json and episode metadata, `keys.dataset_id`);
        return its id."""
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
        check_name(namespace, "cache namespace")
        parts = canonical(dict(key_parts))
        for part, table in BOUND_PARTS.items():
            unbound = [i for i in content_ids(parts.get(part)) if i not in self._bound_ids(table)]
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
            folders = [base / check_name(namespace, "cache namespace")]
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
            unbound = [i for i in content_ids(parts.get(part)) if i not in self._bound_ids(table)]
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
        pattern = f"{check_name(sweep, 'sweep name')}/*.json" if sweep else "*/*.json"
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
                if path.is_file() and is_temp_file(path) and process_start(temp_owner_pid(path)) is None:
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
