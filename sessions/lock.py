"""The session lock (an exclusive flock on SESSION/.lock), and whether a process that claimed work still runs.

A running sweep cell names its process by host, pid and start time, so a pid that another process reuses does
not count as its owner.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from sessions.layout import LOCK


def process_start(pid: int) -> str | None:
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


def this_process() -> dict[str, Any]:
    """This process as a claim names it: host, pid and start time."""
    return {"host": socket.gethostname(), "pid": os.getpid(), "start": process_start(os.getpid())}


def owner_alive(owner: Mapping[str, Any] | None) -> bool:
    """Whether the process that claimed something still runs; a process on another host is assumed alive."""
    if not owner:
        return False
    if owner.get("host") != socket.gethostname():
        return True
    start = process_start(int(owner["pid"]))
    return start is not None and start in ("", owner.get("start"))


class SessionLock:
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


_LOCKS: dict[Path, SessionLock] = {}
_LOCKS_GUARD = threading.Lock()


def lock_for(root: Path) -> SessionLock:
    """The one lock object of the session at `root` in this process (so re-entry is seen across objects)."""
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(root, SessionLock(root / LOCK))
