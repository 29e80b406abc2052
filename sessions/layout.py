"""The layout of a session folder, and the names and timestamps written into it.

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

import re
from datetime import UTC, datetime

FORMAT = "guidedvla-session/1"
MANIFEST = "manifest.json"
HASHES = "hashes.json"
LOCK = ".lock"
CACHE_DIR, CELLS_DIR = "cache", "cells"
RESULTS_DIR, FIGURES_DIR, RECORDINGS_DIR = "results", "figures", "recordings"

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def now() -> str:
    """The current UTC time to the second, as every timestamp in a session is written."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def check_name(name: str, what: str) -> str:
    """`name` if it is a plain folder name (a cache namespace, a sweep); else ValueError naming `what`."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_', '.', '-' (no slashes)")
    return name
