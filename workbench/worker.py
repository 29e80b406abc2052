"""One background worker for heavy work (model forwards, exports, sweeps), latest value wins.

Jobs are keyed: submitting a job under a key that is still waiting replaces it (a dragged slider never queues
stale work), and a running job can see through its `Ticket` that a newer one was submitted under its key and
stop early. Jobs run one at a time, in submission order (or first, when asked).
"""

from __future__ import annotations

import collections
import logging
import threading
import traceback
from collections.abc import Callable

from guidedvla.errors import UserError

log = logging.getLogger("workbench")


class Ticket:
    def __init__(self, worker: Worker, key: str, generation: int):
        self._worker, self.key, self.generation = worker, key, generation

    @property
    def stale(self) -> bool:
        """True once a newer job was submitted under this key (or the worker is stopping)."""
        return self._worker._stopping or self._worker._generation[self.key] != self.generation


class Worker:
    def __init__(self, on_error: Callable[[str], None] | None = None):
        self._pending: collections.OrderedDict[str, Callable[[Ticket], None]] = collections.OrderedDict()
        self._generation: collections.Counter[str] = collections.Counter()
        self._cond = threading.Condition()
        self._stopping = False
        self._busy: str | None = None
        self.on_error = on_error
        self._thread = threading.Thread(target=self._run, name="workbench-worker", daemon=True)
        self._thread.start()

    def submit(self, key: str, job: Callable[[Ticket], None], *, first: bool = False) -> None:
        """Run `job(ticket)` soon (before everything waiting when `first`); replaces a job waiting under `key`."""
        with self._cond:
            self._generation[key] += 1
            self._pending.pop(key, None)
            self._pending[key] = job
            if first:
                self._pending.move_to_end(key, last=False)
            self._cond.notify()

    def cancel(self, keys: Callable[[str], bool]) -> None:
        """Drop waiting jobs whose key matches, and mark a running one stale (it stops at its next check)."""
        with self._cond:
            for key in [k for k in self._pending if keys(k)]:
                del self._pending[key]
            for key in [k for k in self._generation if keys(k)]:
                self._generation[key] += 1

    def busy(self, key: str | None = None) -> bool:
        with self._cond:
            if key is None:
                return self._busy is not None or bool(self._pending)
            return self._busy == key or key in self._pending

    def wait_idle(self, timeout: float = 60.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._busy is None and not self._pending, timeout)

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._pending.clear()
            self._cond.notify_all()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._stopping)
                if self._stopping:
                    return
                key, job = self._pending.popitem(last=False)
                ticket = Ticket(self, key, self._generation[key])
                self._busy = key
            try:
                job(ticket)
            except UserError as err:
                self._report(str(err))
            except Exception as err:  # a failed job must not take the worker down
                log.error("job %s failed:\n%s", key, traceback.format_exc())
                self._report(f"{key} failed: {type(err).__name__}: {err}")
            finally:
                with self._cond:
                    self._busy = None
                    self._cond.notify_all()

    def _report(self, message: str) -> None:
        if self.on_error is not None:
            self.on_error(message)
