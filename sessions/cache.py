"""Cache entries: one content-keyed record (named tensors + JSON metadata) per safetensors file.

An entry's file name is a hash of (namespace, key parts, code version), and the same three are written into
its metadata, so an entry is served only for the key that made it; a corrupt one counts as missing.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from guidedvla.atomic import CorruptFileError, dumps_json, load_tensors, read_safetensors_header, save_tensors
from guidedvla.errors import UserError
from sessions.keys import canonical_json, digest
from sessions.layout import CACHE_DIR, now

if TYPE_CHECKING:
    from sessions.store import Session

log = logging.getLogger("sessions")

ENTRY_SUFFIX = ".safetensors"
# safetensors metadata written into every cache entry
META_NAMESPACE, META_PARTS, META_CODE = "session.namespace", "session.key_parts", "session.code"
META_USER, META_CREATED = "session.meta", "session.created"
# key parts whose values are content ids that must be bound in the manifest
BOUND_PARTS = {"checkpoint": "checkpoints", "dataset": "datasets"}


def content_ids(value: Any) -> list[str]:
    """The content ids in a bound key part (one id or a list of them)."""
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
            self._identity() | {META_USER: meta_json, META_CREATED: now()},
            sync_dir=False,  # a lost rename on power loss only means a recompute
        )
        return Record(dict(tensors), json.loads(meta_json))
