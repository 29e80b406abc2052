"""Background work: the interactive `Worker` (episode analysis, what-if: latest value wins) and the `JobQueue` of
long jobs (sweeps, probes, t-SNE, exports) that run beside it, listed with progress and cancellable.

Worker jobs are keyed: submitting a job under a key that is still waiting replaces it (a dragged slider never
queues stale work), and a running job can see through its `Ticket` that a newer one was submitted under its key
and stop early. They run one at a time, in submission order (or first, when asked), so the episode on screen is
analysed before any other; a long job never waits behind them, nor they behind it.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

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


class JobCancelledError(Exception):
    """Raised inside a job (by `Job.check` / `Job.progress`) once the user cancelled it."""


class Job:
    """One long job (sweep, probe, t-SNE, export) of a `JobQueue`: what it is, how far it got, how it ended.

    The job's function receives it and reports through `progress(done, total, detail)`, which also stops it
    (raising `JobCancelledError`) once cancelled; `stale` reads the same flag for functions written against `Ticket`."""

    def __init__(self, queue: JobQueue, job_id: int, title: str, fn: Callable[[Job], None], owner: Any):
        self._queue, self.id, self.title, self._fn, self.owner = queue, job_id, title, fn, owner
        self.state = "queued"  # queued -> running -> done | failed | cancelled
        self.done, self.total, self.detail = 0, 0, ""
        self.error: str | None = None
        self.submitted, self.started, self.ended = time.monotonic(), None, None
        self._cancel = threading.Event()
        self.key: str | None = None

    @property
    def stale(self) -> bool:
        return self._cancel.is_set() or self._queue._stopping

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed", "cancelled")

    def check(self) -> None:
        if self.stale:
            raise JobCancelledError(self.title)

    def progress(self, done: int, total: int, detail: str = "") -> None:
        """Report progress (shown in the job list); raises `JobCancelledError` once the job was cancelled."""
        self.done, self.total, self.detail = int(done), int(total), detail
        self._queue._changed(self)
        self.check()

    def describe(self) -> str:
        """One line: title, state, progress, the error of a failed job."""
        if self.state == "running":
            parts = [f"{self.done}/{self.total}" if self.total else "", self.detail]
            how = "running " + " · ".join(p for p in parts if p)
        elif self.state == "failed":
            how = f"failed: {self.error}"
        elif self.state in ("done", "cancelled"):
            how = f"{self.state} in {self.ended - self.started:.1f} s" if self.started else self.state
        else:
            how = "queued"
        return f"#{self.id} {self.title}: {how.strip()}"


class JobQueue:
    """Long jobs run beside the interactive work: each on its own thread, at most `max_running` at once (the
    rest wait in submission order), each listed with its progress and cancellable. `on_change(job)` runs after
    every state or progress change (the job-list panels redraw from it)."""

    KEEP = 20  # finished jobs kept in the list

    def __init__(self, on_change: Callable[[Job], None] | None = None, max_running: int = 3):
        self.on_change = on_change
        self.max_running = max_running
        self._jobs: list[Job] = []
        self._lock = threading.Condition()
        self._stopping = False
        self._ids = 0

    def submit(self, title: str, fn: Callable[[Job], None], owner: Any = None, key: str | None = None) -> Job:
        """Queue `fn(job)`; it starts as soon as fewer than `max_running` jobs run. With a `key`, the owner's
        unfinished job under the same key is cancelled first (a second click on "recompute" replaces the first)."""
        if key is not None:
            for old in self.jobs():
                if old.key == key and old.owner is owner and not old.finished:
                    self.cancel(old.id)
        with self._lock:
            self._ids += 1
            job = Job(self, self._ids, title, fn, owner)
            job.key = key
            self._jobs.append(job)
            finished = [j for j in self._jobs if j.finished]
            for old in finished[: max(0, len(finished) - self.KEEP)]:
                self._jobs.remove(old)
        self._changed(job)
        self._start_waiting()
        return job

    def jobs(self) -> list[Job]:
        with self._lock:
            return list(self._jobs)

    def get(self, job_id: int) -> Job | None:
        with self._lock:
            return next((j for j in self._jobs if j.id == job_id), None)

    def cancel(self, job_id: int) -> bool:
        """Cancel a queued or running job (a running one stops at its next progress report); False if there is
        no such unfinished job."""
        with self._lock:
            job = next((j for j in self._jobs if j.id == job_id and not j.finished), None)
            if job is None:
                return False
            job._cancel.set()
            if job.state == "queued":
                job.state, job.ended = "cancelled", time.monotonic()
        self._changed(job)
        return True

    def running(self) -> list[Job]:
        with self._lock:
            return [j for j in self._jobs if j.state == "running"]

    def wait_idle(self, timeout: float = 60.0) -> bool:
        with self._lock:
            return self._lock.wait_for(lambda: all(j.finished for j in self._jobs), timeout)

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            for job in self._jobs:
                job._cancel.set()
                if job.state == "queued":
                    job.state, job.ended = "cancelled", time.monotonic()
            self._lock.notify_all()

    def _start_waiting(self) -> None:
        with self._lock:
            if self._stopping:
                return
            running = sum(j.state == "running" for j in self._jobs)
            starting = [j for j in self._jobs if j.state == "queued"][: max(0, self.max_running - running)]
            for job in starting:
                job.state, job.started = "running", time.monotonic()
        for job in starting:
            threading.Thread(
                target=self._run, args=(job,), name=f"workbench-job-{job.id}", daemon=True
            ).start()
            self._changed(job)

    def _run(self, job: Job) -> None:
        try:
            job._fn(job)
        except JobCancelledError:
            job.state = "cancelled"  # it stopped early; a job that finished its work anyway is done
        except UserError as err:
            job.state, job.error = "failed", str(err)
        except BaseException as err:  # a failed job is shown in the list; the queue goes on
            log.error("job %s failed:\n%s", job.title, traceback.format_exc())
            job.state, job.error = "failed", f"{type(err).__name__}: {err}"
        else:
            job.state = "done"
        finally:
            job.ended = time.monotonic()
            with self._lock:
                self._lock.notify_all()
            self._changed(job)
            job.owner = None  # a finished job keeps no page alive
            self._start_waiting()

    def _changed(self, job: Job) -> None:
        if self.on_change is not None:
            try:
                self.on_change(job)
            except Exception:  # a panel that cannot redraw must not fail the job
                log.error("job list update failed:\n%s", traceback.format_exc())
