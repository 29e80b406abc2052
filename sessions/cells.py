"""Sweep cells: one JSON file per parameter combination, its status moving pending -> running -> done | failed
under the session lock, so a resumed sweep reruns exactly what did not finish.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from guidedvla.atomic import atomic_write_json, dumps_json
from sessions.keys import canonical, digest
from sessions.layout import CELLS_DIR, check_name, now
from sessions.lock import owner_alive, this_process

if TYPE_CHECKING:
    from sessions.store import Session

log = logging.getLogger("sessions")

CELL_STATES = ("pending", "running", "done", "failed")


class Cell:
    """One sweep cell (a parameter combination) with an atomic status: pending -> running -> done | failed.

    `claim()` is the only way to start one: it refuses a done cell and one a live process is running, and
    takes over one whose process died (an interrupted cell), so a resumed sweep reruns what did not finish.
    Put everything the result depends on (checkpoint id, levels, seeds, episodes) in `params`.
    """

    def __init__(self, session: Session, sweep: str, params: Mapping[str, Any]):
        self.session = session
        self.sweep = check_name(sweep, "sweep name")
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
            "created": now(),
            "updated": now(),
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
        return state["status"] == "running" and not owner_alive(state["owner"])

    @property
    def result(self) -> Any:
        """The result of a done cell, else None."""
        state = self.state()
        return state["result"] if state["status"] == "done" else None

    def _write(self, state: dict[str, Any]) -> None:
        state["updated"] = now()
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
                if owner_alive(state["owner"]):
                    return False
                log.info(
                    "sweep cell %s/%s was interrupted (%s); running it again",
                    self.sweep,
                    self.key,
                    state["owner"],
                )
            state.update(status="running", owner=this_process(), attempts=state["attempts"] + 1, error=None)
            self._write(state)
            return True

    def _finish(self, status: str, **fields: Any) -> None:
        with self.session.lock():
            state = self.state()
            me = this_process()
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
