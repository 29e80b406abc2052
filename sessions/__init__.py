"""The on-disk store of an analysis: content-keyed cached records, results, figures, recordings, sweep cells.

```python
from sessions import Session

session = Session.open("runs/analysis", create=True)
ckpt = session.bind_checkpoint("ckpt/model.safetensors")   # sha256, rehashed only when size/mtime change
data = session.bind_dataset("data/metaworld")               # hash of meta/info.json + meta/episodes/
key = {"checkpoint": ckpt, "dataset": data, "episode": 3, "frame": 10, "capture": capture_spec}
record = session.get_or_compute("attention", key, lambda: {"probs": probs}, schema=ATTENTION_SCHEMA)
session.write_result("grounding", {"object_mass": 0.71})   # results/grounding.json, atomically
```

Modules: `store` (Session: manifest, binding, results, gc), `cache` (entries), `cells` (sweep cells), `lock`
(the session lock, owner liveness), `layout` (folder names), `keys` (content ids); writes via `guidedvla.atomic`.
"""

from guidedvla.atomic import (
    CorruptFileError,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    load_tensors,
    save_tensors,
)
from sessions.cache import CacheEntry, EntryInfo, NonFiniteRecordError, Record, check_no_nan
from sessions.cells import Cell
from sessions.keys import (
    CACHE_SCHEMA_VERSION,
    canonical_json,
    checkpoint_id,
    code_version,
    dataset_id,
    digest,
)
from sessions.store import Removal, Session

__all__ = [
    "CACHE_SCHEMA_VERSION",
    "CacheEntry",
    "Cell",
    "CorruptFileError",
    "EntryInfo",
    "NonFiniteRecordError",
    "Record",
    "Removal",
    "Session",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "canonical_json",
    "check_no_nan",
    "checkpoint_id",
    "code_version",
    "dataset_id",
    "digest",
    "load_tensors",
    "save_tensors",
]
