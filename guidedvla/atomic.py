"""Atomic file writes and safetensors records, for every file the project writes.

Every write goes to a hidden temp file in the destination's directory, is flushed and fsynced, then renamed
over the destination with `os.replace`. A reader sees the old file or the new one, never half of one; a
crash leaves at most a temp file (`.NAME.tmp-PID-XXXX.EXT`), which no reader takes for an item and which
`guidedvla sessions gc` removes once its writer is gone.

Records are dicts of torch tensors and/or numpy arrays stored as safetensors with string metadata (no pickle).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import os
import re
import secrets
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from guidedvla.errors import UserError

TEMP_TAG = ".tmp-"
_TEMP_RE = re.compile(r"^\..+\.tmp-(\d+)-[0-9a-f]+")
# safetensors metadata key listing the tensors that were numpy arrays, so a load gives back what was saved
NUMPY_KEYS = "numpy_keys"
_MAX_HEADER_BYTES = 100_000_000


class CorruptFileError(Exception):
    """A file that exists but cannot be what it claims to be (truncated, bad header)."""


def temp_path_for(dest: Path) -> Path:
    """A fresh hidden temp path beside `dest`; keeps its suffix for writers that pick a format by it."""
    return dest.with_name(f".{dest.name}{TEMP_TAG}{os.getpid()}-{secrets.token_hex(4)}{dest.suffix}")


def is_temp_file(path: Path) -> bool:
    return _TEMP_RE.match(Path(path).name) is not None


def temp_owner_pid(path: Path) -> int | None:
    """The pid of the process that was writing this temp file, read from its name."""
    match = _TEMP_RE.match(Path(path).name)
    return int(match.group(1)) if match else None


def fsync_dir(directory: Path) -> None:
    """Make a rename inside `directory` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def move_into_place(tmp: str | os.PathLike, dest: str | os.PathLike, *, sync_dir: bool = True) -> Path:
    """fsync a finished temp file (from `temp_path_for(dest)`) and rename it over `dest`; returns `dest`.

    For writers that fill a temp file over a long time or commit several together (a LeRobot episode, a rerun
    recording); everyone else uses `atomic_path`, which also removes the temp file on failure.
    """
    dest = Path(dest)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, dest)
    if sync_dir:
        fsync_dir(dest.parent)
    return dest


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike, *, sync_dir: bool = True) -> Iterator[Path]:
    """Yield a temp path to write `dest` through; on normal exit it is fsynced and renamed over `dest`.

    For writers that want a filename (matplotlib's savefig, pyarrow, safetensors, PIL):
    `with atomic_path(p) as tmp: fig.savefig(tmp)`. On an exception the temp file is removed and `dest` is
    untouched.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(dest)
    try:
        yield tmp
        move_into_place(tmp, dest, sync_dir=sync_dir)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(dest: str | os.PathLike, data: bytes, *, sync_dir: bool = True) -> Path:
    """Write `data` to `dest` atomically (temp file, fsync, rename); returns `dest` as a Path."""
    dest = Path(dest)
    with atomic_path(dest, sync_dir=sync_dir) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
    return dest


def atomic_write_text(dest: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    return atomic_write_bytes(dest, text.encode(encoding))


def to_jsonable(obj: Any) -> Any:
    """JSON `default=` hook: dataclasses, paths, enums, sets, numpy and torch values become plain JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, set | frozenset):
        return sorted(obj)
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    if type(obj).__module__.startswith("torch") and hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


class NonFiniteJsonError(UserError, ValueError):
    """A value to write as JSON holds NaN or infinity (one sentence for the user; a ValueError for callers)."""


def dumps_json(obj: Any, *, indent: int | None = 2, what: str = "value") -> str:
    """JSON text of `obj`; NaN or infinity (which JSON cannot hold) is refused in a sentence naming `what`."""
    try:
        return json.dumps(obj, indent=indent, default=to_jsonable, allow_nan=False, ensure_ascii=False)
    except ValueError as err:
        raise NonFiniteJsonError(
            f"cannot write {what}: it contains NaN or infinity, which JSON cannot hold; store None instead"
        ) from err


def atomic_write_json(dest: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> Path:
    """Write `obj` as JSON atomically. numpy/torch values, dataclasses and paths are converted."""
    return atomic_write_text(dest, dumps_json(obj, indent=indent, what=str(dest)) + "\n")


def _contiguous_cpu(tensors: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """Torch tensors ready for safetensors (cpu, contiguous, own storage) and the names that were numpy."""
    import torch

    out, numpy_keys, seen_storages = {}, [], set()
    for name, value in tensors.items():
        if isinstance(value, np.ndarray):
            numpy_keys.append(name)
            value = torch.from_numpy(np.ascontiguousarray(value))
        elif not isinstance(value, torch.Tensor):
            raise TypeError(
                f"record value {name!r} is a {type(value).__name__}; store tensors or numpy arrays"
            )
        value = value.detach().to("cpu").contiguous()
        storage = value.untyped_storage()
        # safetensors refuses views of a larger buffer and two names sharing one buffer
        if storage.nbytes() != value.numel() * value.element_size() or storage.data_ptr() in seen_storages:
            value = value.clone()
        seen_storages.add(value.untyped_storage().data_ptr())
        out[name] = value
    return out, numpy_keys


def save_tensors(
    dest: str | os.PathLike,
    tensors: Mapping[str, Any],
    metadata: Mapping[str, str] | None = None,
    *,
    sync_dir: bool = True,
) -> Path:
    """Save a dict of torch tensors / numpy arrays as one safetensors file, atomically.

    `metadata` is string -> string (safetensors' rule). numpy-only records never import torch. The file's
    metadata is `metadata` exactly when every value is a torch tensor (checkpoints), so readers that list
    it see only their own keys.
    """
    dest = Path(dest)
    meta = dict(metadata or {})
    if all(isinstance(v, np.ndarray) for v in tensors.values()):
        from safetensors.numpy import save_file

        arrays = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
        numpy_keys = list(arrays)
    else:
        from safetensors.torch import save_file

        arrays, numpy_keys = _contiguous_cpu(tensors)
    if numpy_keys:
        meta[NUMPY_KEYS] = json.dumps(sorted(numpy_keys))
    with atomic_path(dest, sync_dir=sync_dir) as tmp:
        save_file(arrays, str(tmp), metadata=meta)
    return dest


def read_safetensors_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a safetensors file, checked against the file's length; raises CorruptFileError.

    Reads only the header, so it is cheap enough to run over every entry of a session.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        prefix = f.read(8)
        if len(prefix) < 8:
            raise CorruptFileError(f"{size} bytes, shorter than a safetensors header")
        n = int.from_bytes(prefix, "little")
        if n > size - 8 or n > _MAX_HEADER_BYTES:
            raise CorruptFileError(f"header claims {n} bytes but the file has {size}")
        raw = f.read(n)
    try:
        header = json.loads(raw)
        end = max(
            (int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"),
            default=0,
        )
        metadata = header.get("__metadata__") or {}
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
        raise CorruptFileError(f"malformed header ({type(err).__name__})") from err
    if not isinstance(metadata, dict):
        raise CorruptFileError("malformed header metadata")
    if 8 + n + end != size:
        raise CorruptFileError(f"truncated or padded: data should end at byte {8 + n + end}, file has {size}")
    return header


def load_tensors(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, str]]:
    """Load a file written by `save_tensors`: (tensors, metadata), numpy arrays where numpy was saved.

    Raises CorruptFileError for a file that is not a complete safetensors file, FileNotFoundError if absent.
    """
    header = read_safetensors_header(path)
    metadata = dict(header.get("__metadata__") or {})
    names = [k for k in header if k != "__metadata__"]
    try:
        numpy_keys = set(json.loads(metadata.get(NUMPY_KEYS, "[]")))
        if numpy_keys >= set(names):
            from safetensors.numpy import load_file

            return load_file(str(path)), metadata
        from safetensors.torch import load_file

        tensors = load_file(str(path))
    except FileNotFoundError:
        raise
    except Exception as err:  # safetensors raises its own error types for bad dtypes/offsets
        raise CorruptFileError(f"unreadable tensors ({err})") from err
    return {k: (v.numpy() if k in numpy_keys else v) for k, v in tensors.items()}, metadata
