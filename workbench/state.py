"""The one owner of the workbench's state: the server, the loaded models, the dataset, the session, what the user
is looking at (`View`), the per-episode records and the worker that computes them.

Panels (workbench/panels/*) build their controls against this object and change the view only through it.
Callbacks run on viser's thread pool; a lock guards the state, heavy work goes to the one `Worker` (latest value
wins), and frame rendering is latest-value-wins too: a callback that finds a newer frame requested gives up.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np
import viser

from guidedvla.errors import UserError
from probes import extract
from probes.extract import EpisodeRecord, StepRecord
from sessions import Session
from workbench import overlay
from workbench.analysis import ModelHandle
from workbench.render import Renderer
from workbench.source import DatasetSource, Episode
from workbench.worker import Ticket, Worker

log = logging.getLogger("workbench")


@dataclasses.dataclass
class View:
    """What the user is looking at; every panel reads it, only `Workbench` methods write it."""

    episode: int = 0
    frame: int = 0
    group: str = "object"
    layer: str = "mean"  # "mean" or an expert layer index as text
    head: str = "mean"  # "mean" or a head index as text
    step: int = 0  # captured denoising step (0 is t=1, pure noise)
    colormap: str = "inferno"
    opacity: float = 0.65
    normalise: str = "frame"
    show_mask: bool = True
    show_overlay: bool = True
    compare: bool = False
    playing: bool = False

    def overlay_key(self) -> tuple:
        return (self.group, self.layer, self.head, self.step, self.colormap, self.opacity, self.normalise)


class Workbench:
    """The running app: build it with a started viser server, the dataset, the loaded checkpoints (the first is
    the primary, a second is the one compared) and a session; it builds every panel and shows episode 0."""

    def __init__(
        self,
        server: viser.ViserServer,
        source: DatasetSource,
        models: list[ModelHandle],
        session: Session,
    ):
        self.server = server
        self.source = source
        self.models = models
        self.session = session
        self.lock = threading.RLock()
        self.view = View(group=models[0].groups[0])
        self.worker = Worker(on_error=self.notify)
        self.episodes = source.episodes()
        self.dataset_id = session.bind_dataset(source.root)
        for m in models:
            session.bind_checkpoint(m.path, name=m.name)
        self.camera = None  # front PinholeCamera, made on first 3D use
        self._episode_cache: collections.OrderedDict[int, Episode] = collections.OrderedDict()
        self._records: dict[tuple[int, int], EpisodeRecord] = {}
        self._progress: dict[tuple[int, int], tuple[int, int]] = {}
        self.renderer = Renderer(self)
        self._render_lock = threading.Lock()
        self._generation = 0
        self.frame_listeners: list[Any] = []  # callables(wb) run after each rendered frame
        self.record_listeners: list[Any] = []  # callables(wb, model_index) run when a record completes
        self.panels: dict[str, Any] = {}
        from workbench import panels

        panels.build_all(self)
        self.select_episode(0)

    # --- data -------------------------------------------------------------------------------------------------

    def episode(self, e: int | None = None) -> Episode:
        e = self.view.episode if e is None else e
        with self.lock:
            if e in self._episode_cache:
                self._episode_cache.move_to_end(e)
                return self._episode_cache[e]
        loaded = self.source.load(e)
        with self.lock:
            self._episode_cache[e] = loaded
            while len(self._episode_cache) > 4:
                self._episode_cache.popitem(last=False)
        return loaded

    def record(self, m: int = 0, e: int | None = None) -> EpisodeRecord | None:
        """The (possibly still partial) record of model m on episode e, or None if nothing is computed yet."""
        e = self.view.episode if e is None else e
        with self.lock:
            return self._records.get((m, e))

    def analysed(self, m: int, e: int, t: int) -> bool:
        """Model m's record of episode e covers frame t."""
        rec = self.record(m, e)
        return rec is not None and t < rec.num_frames

    def record_complete(self, m: int = 0, e: int | None = None) -> bool:
        e = self.view.episode if e is None else e
        return self.analysed(m, e, self.episodes[e].length - 1)

    def ensure_records(self, e: int, first: bool = False) -> None:
        """Load episode e's records from the session (what the probe report or an earlier run extracted), or
        compute them in the background (primary model first; `first` puts them before other waiting work)."""
        jobs = []
        for m, handle in enumerate(self.models):
            if self.record_complete(m, e):
                continue
            cached = extract.cached_episode(handle.model, handle.frames, e, self.session, handle.spec)
            if cached is not None:
                with self.lock:
                    self._records[(m, e)] = cached
                    self._progress[(m, e)] = (1, 1)
                self._record_done(m)
                continue
            jobs.append((f"analyse:{m}:{e}", lambda ticket, m=m: self._analyse(ticket, m, e)))
        for key, job in reversed(jobs) if first else jobs:
            self.worker.submit(key, job, first=first)

    def _analyse(self, ticket: Ticket, m: int, e: int) -> None:
        def on_batch(done: int, total: int, partial: EpisodeRecord) -> bool:
            with self.lock:
                self._records[(m, e)] = partial
                self._progress[(m, e)] = (done, total)
            self.panels["status"].show_progress(self)
            if e == self.view.episode:
                self.render()
            return not ticket.stale

        handle = self.models[m]
        record = extract.extract_episode(
            handle.model, handle.frames, e, self.session, handle.spec, on_batch=on_batch
        )
        if record is not None:
            with self.lock:
                self._records[(m, e)] = record
            self._record_done(m)

    def _record_done(self, m: int) -> None:
        self.panels["status"].show_progress(self)
        for listener in self.record_listeners:
            listener(self, m)

    def step_records(self, m: int = 0, progress: Any = None) -> list[StepRecord]:
        """Model m's records of every episode at the first denoising step, as the probe report reads them
        (extracting the ones the session lacks; `progress(done, total)` before each episode)."""
        handle, out = self.models[m], []
        for e in range(len(self.episodes)):
            if progress is not None:
                progress(e, len(self.episodes))
            out.append(extract.extract_episode(handle.model, handle.frames, e, self.session, handle.spec))
        return [r.at("first") for r in out]

    def progress(self, e: int | None = None) -> list[tuple[int, int]]:
        e = self.view.episode if e is None else e
        with self.lock:
            return [self._progress.get((m, e), (0, self.episodes[e].length)) for m in range(len(self.models))]

    # --- selection ----------------------------------------------------------------------------------------

    def select_episode(self, e: int) -> None:
        if not 0 <= e < len(self.episodes):
            raise UserError(
                f"episode {e} is out of range; this dataset has episodes 0..{len(self.episodes) - 1}"
            )
        with self.lock:
            self.view.episode, self.view.frame = e, 0
        # the episode on screen comes first: analyses of others stop (their partial records are not saved)
        self.worker.cancel(lambda key: key.startswith("analyse:") and not key.endswith(f":{e}"))
        self.episode(e)
        for panel in self.panels.values():
            if hasattr(panel, "on_episode"):
                panel.on_episode(self)
        self.ensure_records(e, first=True)
        self.render()

    def set_frame(self, t: int) -> None:
        with self.lock:
            self.view.frame = int(np.clip(t, 0, self.episodes[self.view.episode].length - 1))
        self.render()

    def go_to(self, e: int, t: int) -> None:
        """Show episode e at frame t; panels with `on_frame(wb)` move their controls with it."""
        if e != self.view.episode:
            self.select_episode(e)
        self.set_frame(t)
        for panel in self.panels.values():
            if hasattr(panel, "on_frame"):
                panel.on_frame(self)

    def show_whatif(self, path: np.ndarray | None) -> None:
        """A what-if chunk's 3D path (None: none) for the panels that draw it (`on_whatif(wb, path)`)."""
        for panel in self.panels.values():
            if hasattr(panel, "on_whatif"):
                panel.on_whatif(self, path)

    def allowed(self, field: str) -> tuple | None:
        """The values a view field may take (None: any bool / number in range, checked by type)."""
        handle = self.models[0]
        return {
            "group": tuple(handle.groups),
            "layer": ("mean", *map(str, handle.layers)),
            "head": ("mean", *map(str, range(handle.model.config.expert.num_heads))),
            "colormap": overlay.COLORMAPS,
            "normalise": ("frame", "absolute"),
        }.get(field)

    def update_view(self, **changes: Any) -> None:
        """Change what is shown. Values come from the browser: anything the page could not have offered is
        refused with a note, never used."""
        steps = self.models[0].model.config.num_steps
        for k, v in changes.items():
            allowed = self.allowed(k)
            ok = hasattr(self.view, k) and (
                v in allowed
                if allowed is not None
                else (k == "step" and isinstance(v, int) and 0 <= v < steps)
                or (k == "opacity" and isinstance(v, float) and 0.0 <= v <= 1.0)
                or (k in ("show_mask", "show_overlay", "compare", "playing") and isinstance(v, bool))
            )
            if not ok:
                self.notify(f"ignored {k}={v!r}: not one of the values this page offers")
                return
        with self.lock:
            for k, v in changes.items():
                setattr(self.view, k, v)
        for panel in self.panels.values():  # panels that draw more than the frame follow the view too
            if hasattr(panel, "on_view"):
                panel.on_view(self, changes)
        self.render()

    def notify(self, message: str) -> None:
        status = self.panels.get("status")
        if status is not None:
            status.message(message)
        log.warning("%s", message)

    # --- rendering -----------------------------------------------------------------------------------------

    def render(self) -> None:
        """Show the current frame in every camera panel (latest wins: a superseded call returns early)."""
        with self.lock:
            self._generation += 1
            generation = self._generation
            view = dataclasses.replace(self.view)
        with self._render_lock:
            if generation != self._generation:
                return
            images = self.panels["cameras"]
            with self.server.atomic():
                images.show(self, view)
                self.panels["status"].show_frame(self, view)
        for listener in self.frame_listeners:
            with self.lock:
                if generation != self._generation:
                    return
            listener(self)

    def close(self) -> None:
        self.worker.stop()
        for panel in self.panels.values():
            if hasattr(panel, "close"):
                panel.close()


def resolve_inside(base: Path, name: str) -> Path:
    """`base/name` for a name a browser sent, refused unless it stays inside `base` (no absolute paths or ..)."""
    base = base.resolve()
    path = (base / name).resolve()
    if not name or Path(name).is_absolute() or base not in (path, *path.parents):
        raise UserError(f"{name!r} is not a name inside {base}; use a plain file name")
    return path
