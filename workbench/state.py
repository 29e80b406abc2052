"""The workbench's state, in two parts.

`Workbench` is what every browser client shares: the server, the loaded models, the dataset, the session, the
per-episode records and their analysis state, the interactive `Worker` that computes them and the `JobQueue` of
long jobs. `ClientView` is one client's own: what it is looking at (`View`), its panels (built with viser's
per-client handles) and its render generation. One client's scrubbing, episode or head group never moves
another's; a job started by one is listed on every page.

Panels (workbench/panels/*) build their controls against a `ClientView` and change the view only through it.
Callbacks run on viser's thread pool; a lock guards the shared state, heavy work goes to the worker or the job
queue, and frame rendering is latest-value-wins per client: a callback that finds a newer frame requested gives up.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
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
from workbench.inputs import plain
from workbench.render import Renderer
from workbench.source import DatasetSource, Episode
from workbench.worker import Job, JobCancelledError, JobQueue, Ticket, Worker

log = logging.getLogger("workbench")
FIRST_FRAME_GAP_S = 0.15  # between a page's first frame and the rest of its page (`flush_first_frame`)
# an episode's first frames form a block of their own: the overlay of frame 0 comes in ~1/4 of a batch's time
FIRST_BATCH = 2
KEPT_BUFFERS = 4  # partial analyses kept for episodes no page shows (`Workbench._trim_buffers`)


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
    """The shared part of the running app: build it with a started viser server, the dataset, the loaded
    checkpoints (the first is the primary, a second is the one compared) and a session. It starts analysing
    episode 0 at once and gives each connecting browser client its own `ClientView`."""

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
        self.worker = Worker(on_error=self.notify)
        self.jobs = JobQueue(on_change=self._job_changed)
        self.episodes = source.episodes()
        self.dataset_id = session.bind_dataset(source.root)
        for m in models:
            session.bind_checkpoint(m.path, name=m.name)
        self.camera = None  # front PinholeCamera, made on first 3D use
        self._episode_cache: collections.OrderedDict[int, Episode] = collections.OrderedDict()
        self._records: dict[tuple[int, int], EpisodeRecord] = {}  # complete ones only
        # analyses under way, block by block in the order of what is on screen (kept across a stop: a return
        # resumes them); the reductions of the frames computed so far, never activations
        self._buffers: collections.OrderedDict[tuple[int, int], extract.EpisodeBuffer] = collections.OrderedDict()
        self._analysis: dict[tuple[int, int], tuple[str, str]] = {}  # (m, e) -> (state, error)
        self.renderer = Renderer(self)
        self.clients: dict[int, ClientView] = {}
        self._gone: set[int] = set()
        self.ensure_records(0, first=True)  # the first overlay is on its way before the page opens
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    # --- clients ----------------------------------------------------------------------------------------------

    def attach(self, target: viser.ClientHandle | viser.ViserServer) -> ClientView:
        """A new `ClientView` with its panels, built on a client's handles (what a connecting browser gets) or on
        the server's own (one view every client sees; the tests without a browser drive the panels that way).
        A client that leaves while its page is being built is closed as soon as the build ends."""
        ui = ClientView(self, target)
        key = getattr(target, "client_id", -1)
        with self.lock:
            if key in self._gone:
                self._gone.discard(key)
                ui.closed = True
            else:
                self.clients[key] = ui
        ui.start()
        self._clients_changed()
        return ui

    def _connect(self, client: viser.ClientHandle) -> None:
        try:
            self.attach(client)
        except Exception:
            log.error("could not build the page of client %s", client.client_id, exc_info=True)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            ui = self.clients.pop(client.client_id, None)
            if ui is None:
                self._gone.add(client.client_id)  # left before its page was attached
        if ui is not None:
            ui.close()
            for job in self.jobs.jobs():  # its own look-ups stop; sweeps fill the shared session: they go on
                if job.owner is ui and not job.title.startswith("sweep"):
                    self.jobs.cancel(job.id)
        self._clients_changed()

    def views(self) -> list[ClientView]:
        """The clients whose pages are built."""
        with self.lock:
            return [ui for ui in self.clients.values() if ui.ready]

    def _clients_changed(self) -> None:
        self.each_view(lambda ui: ui.panels["status"].show_clients(ui))

    def each_view(self, update, views: list[ClientView] | None = None) -> None:
        """`update(ui)` for each built page (or `views`); one page's failure is logged, never passed on to the
        shared work that triggered it (an analysis, a job)."""
        for ui in self.views() if views is None else views:
            try:
                update(ui)
            except Exception:
                log.error("updating the page of client %s failed", ui.client_id, exc_info=True)

    # --- data -------------------------------------------------------------------------------------------------

    def episode(self, e: int) -> Episode:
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

    def record(self, m: int, e: int) -> EpisodeRecord | None:
        """The record of model m on episode e, or None if nothing is computed yet. While the analysis is under
        way it holds every frame but only the `analysed` ones hold values (the others are zeros)."""
        with self.lock:
            if (m, e) in self._records:
                return self._records[(m, e)]
            buffer = self._buffers.get((m, e))
        return buffer.record() if buffer is not None and buffer.done.any() else None

    def analysed(self, m: int, e: int, t: int) -> bool:
        """Model m's record of episode e covers frame t."""
        with self.lock:
            if (m, e) in self._records:
                return 0 <= t < self._records[(m, e)].num_frames
            buffer = self._buffers.get((m, e))
        return buffer is not None and 0 <= t < buffer.num_frames and bool(buffer.done[t])

    def analysed_ranges(self, m: int, e: int) -> list[tuple[int, int]]:
        """The runs of analysed frames of model m on episode e, as (first, last) pairs in frame order."""
        with self.lock:
            if (m, e) in self._records:
                return [(0, self._records[(m, e)].num_frames - 1)]
            buffer = self._buffers.get((m, e))
        if buffer is None:
            return []
        edges = np.flatnonzero(np.diff(np.concatenate([[0], buffer.done.astype(np.int8), [0]])))
        return [(int(lo), int(hi) - 1) for lo, hi in zip(edges[::2], edges[1::2], strict=True)]

    def record_complete(self, m: int, e: int) -> bool:
        with self.lock:
            return (m, e) in self._records

    def _done(self, m: int, e: int) -> int:
        """Frames of episode e model m has analysed."""
        with self.lock:
            if (m, e) in self._records:
                return self._records[(m, e)].num_frames
            buffer = self._buffers.get((m, e))
        return 0 if buffer is None else int(buffer.done.sum())

    def analysis_state(self, m: int, e: int) -> tuple[str, int, int, str]:
        """(state, frames done, frames in the episode, error) of model m's analysis of episode e; state is one of
        "analysed", "analysing", "queued", "stopped" (its client moved on before it finished), "failed" or
        "not started"."""
        T = self.episodes[e].length
        with self.lock:
            state, error = self._analysis.get((m, e), ("not started", ""))
        if self.record_complete(m, e):
            return "analysed", T, T, ""
        return state, self._done(m, e), T, error

    def ensure_records(self, e: int, first: bool = False) -> None:
        """Load episode e's records from the session (what the probe report or an earlier run extracted), or
        compute them in the background (primary model first; `first` puts them before other waiting work)."""
        for m, handle in enumerate(self.models):
            if self.record_complete(m, e):
                continue
            with self.lock:
                if self._analysis.get((m, e), ("",))[0] in ("queued", "analysing", "failed"):
                    continue  # under way (a stopped one is marked "stopped" at once); a failed one waits for Retry
            cached = extract.cached_episode(handle.model, handle.frames, e, self.session, handle.spec)
            if cached is not None:
                with self.lock:
                    self._records[(m, e)] = cached
                    self._buffers.pop((m, e), None)
                self._record_done(m, e)
        with self.lock:  # atomic with `stop_unwatched`: another client's stop cannot drop what is queued here
            jobs = []
            for m in range(len(self.models)):
                if self.record_complete(m, e):
                    continue
                if self._analysis.get((m, e), ("",))[0] in ("queued", "analysing", "failed"):
                    continue
                self._analysis[(m, e)] = ("queued", "")
                jobs.append((f"analyse:{m}:{e}", lambda ticket, m=m: self._analyse(ticket, m, e)))
            for key, job in reversed(jobs) if first else jobs:
                self.worker.submit(key, job, first=first)
        self._status_changed(e)

    def retry(self, e: int) -> None:
        """Analyse episode e again after a failure or a stop (a stopped one also resumes when a client opens
        the episode again)."""
        with self.lock:
            for m in range(len(self.models)):
                if self._analysis.get((m, e), ("",))[0] in ("failed", "stopped"):
                    del self._analysis[(m, e)]
        self.ensure_records(e, first=True)

    def _trim_buffers(self) -> None:
        """Keep the partial analyses of the episodes on screen and of the `KEPT_BUFFERS` begun last (a return
        resumes those); older ones are dropped, so memory stays bounded however many episodes are visited.
        Called under the lock."""
        watched = {ui.view.episode for ui in self.views()}
        others = [k for k in self._buffers if k[1] not in watched]
        for key in others[: max(0, len(others) - KEPT_BUFFERS)]:
            del self._buffers[key]
            if self._analysis.get(key, ("",))[0] == "stopped":
                del self._analysis[key]  # its next visit starts afresh

    def _focus(self, e: int) -> list[int]:
        """The frames of episode e on screen, the one moved to last first (frame 0 before any page shows it)."""
        with self.lock:
            views = sorted((ui for ui in self.views() if ui.view.episode == e), key=lambda ui: -ui.moved)
            return [ui.view.frame for ui in views] or [0]

    def _next_block(self, buffer: extract.EpisodeBuffer, e: int) -> int:
        """The block to analyse next: the one holding a frame on screen (the latest moved first), then its
        neighbours outwards, the frames ahead before those behind at equal distance."""
        focus = self._focus(e)

        def order(i: int) -> tuple:
            lo, hi = buffer.blocks[i]
            return min((max(lo - f, f - hi + 1, 0), rank, lo < f) for rank, f in enumerate(focus))

        return min((i for i, (lo, _) in enumerate(buffer.blocks) if not buffer.done[lo]), key=order)

    def _analyse(self, ticket: Ticket, m: int, e: int) -> None:
        """One block of model m's analysis of episode e, the one nearest what is on screen now (a scrub moves
        the next block, latest wins; the block under way finishes and is kept); then the job queues itself
        again behind the work waiting (the other checkpoint's block, a what-if) until the record is complete,
        stored in the session by `extract.extract_episode` (a partial one never is)."""
        handle = self.models[m]
        with self.lock:
            if ticket.stale:  # stopped before it started
                return
            started = self._analysis.get((m, e), ("",))[0] != "analysing"
            self._analysis[(m, e)] = ("analysing", "")
            buffer = self._buffers.get((m, e))
        if started:
            self._status_changed(e)

        def on_batch(done: int, total: int, partial: EpisodeRecord) -> bool:
            self._status_changed(e, render=True)
            return done == total  # one block per job, until the last

        try:
            if buffer is None:
                buffer = extract.EpisodeBuffer(handle.model, handle.frames, e, handle.spec, FIRST_BATCH)
                with self.lock:
                    buffer = self._buffers.setdefault((m, e), buffer)
                    self._trim_buffers()
            record = extract.extract_episode(
                handle.model,
                handle.frames,
                e,
                self.session,
                handle.spec,
                on_batch=on_batch,
                first_batch=FIRST_BATCH,
                buffer=buffer,
                next_block=lambda buffer: self._next_block(buffer, e),
            )
        except Exception as err:
            message = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
            with self.lock:
                self._analysis[(m, e)] = ("failed", message)
            self._status_changed(e)
            raise
        with self.lock:
            if record is None:  # the block is kept; stopped (`stop_unwatched` marked it) or more to do
                if not ticket.stale:
                    self.worker.submit(ticket.key, lambda ticket: self._analyse(ticket, m, e))
                return
            self._records[(m, e)] = record
            self._buffers.pop((m, e), None)
            self._analysis[(m, e)] = ("analysed", "")
        self._record_done(m, e)

    def _record_done(self, m: int, e: int) -> None:
        self._status_changed(e)

        def tell(ui: ClientView) -> None:
            for listener in ui.record_listeners:
                listener(ui, m)

        self.each_view(tell, [ui for ui in self.views() if ui.view.episode == e])

    def _status_changed(self, e: int, render: bool = False) -> None:
        def update(ui: ClientView) -> None:
            ui.panels["status"].show_progress(ui)
            if render:
                ui.render()

        self.each_view(update, [ui for ui in self.views() if ui.view.episode == e])

    def step_records(self, m: int = 0, progress: Any = None) -> list[StepRecord]:
        """Model m's records of every episode at the first denoising step, as the probe report reads them
        (extracting the ones the session lacks; `progress(done, total)` before each episode, which may raise to
        stop)."""
        handle, out = self.models[m], []
        for e in range(len(self.episodes)):
            if progress is not None:
                progress(e, len(self.episodes))
            out.append(extract.extract_episode(handle.model, handle.frames, e, self.session, handle.spec))
        return [r.at("first") for r in out]

    def progress(self, e: int) -> list[tuple[int, int]]:
        return [(self._done(m, e), self.episodes[e].length) for m in range(len(self.models))]

    def watched(self, e: int) -> bool:
        """Some client is looking at episode e."""
        return any(ui.view.episode == e for ui in self.views())

    def stop_unwatched(self) -> None:
        """Stop analyses of episodes no client looks at (their frames analysed so far are kept for a return,
        never saved to the session as the episode's record)."""
        with self.lock:
            watched = {ui.view.episode for ui in self.views()}
            self.worker.cancel(
                lambda key: key.startswith("analyse:") and int(key.rsplit(":", 1)[1]) not in watched
            )
            for (m, e), (state, _) in list(self._analysis.items()):
                if state in ("queued", "analysing") and e not in watched:
                    self._analysis[(m, e)] = ("stopped", "")  # a client that comes back queues it again

    # --- jobs and messages ------------------------------------------------------------------------------------

    def submit(self, title: str, fn, owner: ClientView | None = None, key: str | None = None) -> Job:
        """A long job on the shared queue (listed on every page, cancellable; `key` as `JobQueue.submit`)."""
        return self.jobs.submit(title, fn, owner, key)

    def _job_changed(self, job: Job) -> None:
        owner = job.owner
        if job.state == "failed" and isinstance(owner, ClientView) and not owner.closed:
            owner.notify(f"{job.title} failed: {job.error}", log_it=False)
        self.each_view(lambda ui: ui.panels["jobs"].refresh(ui) if "jobs" in ui.panels else None)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Wait until no analysis and no long job is running or waiting (scripts and tests)."""
        return self.worker.wait_idle(timeout) and self.jobs.wait_idle(timeout)

    def notify(self, message: str) -> None:
        """A message on every page (a shared job's failure)."""
        self.each_view(lambda ui: ui.notify(message, log_it=False))
        log.warning("%s", message)

    def close(self) -> None:
        self.worker.stop()
        self.jobs.stop()
        for ui in self.views():
            ui.close()


class ClientView:
    """One browser client's page: its `View`, its panels (on the client's own viser handles) and its renders;
    the shared state (models, records, session, jobs) is reached through `wb` and the attributes that forward
    to it."""

    def __init__(self, wb: Workbench, target: viser.ClientHandle | viser.ViserServer):
        self.wb = wb
        self.target = target
        self.gui = target.gui
        self.scene = target.scene
        self.view = View(group=wb.models[0].groups[0])
        self.panels: dict[str, Any] = {}
        self.frame_listeners: list[Any] = []  # callables(ui) run after each rendered frame
        self.record_listeners: list[Any] = []  # callables(ui, model_index) run when a record completes
        self._render_lock = threading.Lock()
        self._generation = 0
        self.moved = 0.0  # when this page last moved its frame or episode (the analysis follows the latest)
        self.ready = self.closed = False

    def start(self) -> None:
        from workbench import panels

        try:
            panels.build_all(self)
        except BaseException:
            self.close()  # what was built (threads) stops with the page
            raise
        with self.lock:
            self.ready = not self.closed
        if self.closed:  # the client left while its page was built
            self.close()
            return
        self.panels["jobs"].refresh(self)
        self.select_episode(0)

    # shared state, read through the view
    models = property(lambda self: self.wb.models)
    source = property(lambda self: self.wb.source)
    session = property(lambda self: self.wb.session)
    episodes = property(lambda self: self.wb.episodes)
    renderer = property(lambda self: self.wb.renderer)
    worker = property(lambda self: self.wb.worker)
    jobs = property(lambda self: self.wb.jobs)
    lock = property(lambda self: self.wb.lock)
    server = property(lambda self: self.wb.server)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        return self.wb.wait_idle(timeout)

    def atomic(self):
        return self.target.atomic()

    def flush_first_frame(self) -> None:
        """Send what is queued for this client now, and give its page a moment to draw it before more comes: the
        browser handles a websocket batch in one go, so a first frame batched with the tabs' plotly.min.js would
        show only after the 3-4 s that script takes to evaluate in headless Chromium."""
        if isinstance(self.target, viser.ClientHandle):
            self.target.flush()
            time.sleep(FIRST_FRAME_GAP_S)

    def set_viewpoint(self, position, look_at) -> None:
        """Where this client's 3D camera starts (the server's initial camera for a server-wide view)."""
        camera = getattr(self.target, "camera", None) or self.target.initial_camera
        camera.position, camera.look_at = tuple(position), tuple(look_at)

    def episode(self, e: int | None = None) -> Episode:
        return self.wb.episode(self.view.episode if e is None else e)

    def record(self, m: int = 0, e: int | None = None) -> EpisodeRecord | None:
        return self.wb.record(m, self.view.episode if e is None else e)

    def analysed(self, m: int, e: int, t: int) -> bool:
        return self.wb.analysed(m, e, t)

    def record_complete(self, m: int = 0, e: int | None = None) -> bool:
        return self.wb.record_complete(m, self.view.episode if e is None else e)

    def progress(self, e: int | None = None) -> list[tuple[int, int]]:
        return self.wb.progress(self.view.episode if e is None else e)

    def step_records(self, m: int = 0, progress: Any = None) -> list[StepRecord]:
        return self.wb.step_records(m, progress)

    def submit(self, title: str, fn, key: str | None = None, result: Any = None) -> Job:
        """A long job of this page: `key` replaces this page's unfinished job of the same key; `result`, the
        panel's markdown the job writes to, says "cancelled" or "failed: ..." when it ends so (not the last
        progress text)."""

        def run(job: Job) -> None:
            try:
                fn(job)
            except JobCancelledError:
                if result is not None:
                    result.content = f"{plain(title)}: cancelled"
                raise
            except Exception as err:
                if result is not None:
                    text = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
                    result.content = f"{plain(title)} failed: {plain(text)}"
                raise

        return self.wb.submit(title, run, owner=self, key=key)

    # --- selection ----------------------------------------------------------------------------------------

    def select_episode(self, e: int, frame: int = 0) -> None:
        """Show episode e at `frame` (its analysis starts at that frame)."""
        if not 0 <= e < len(self.episodes):
            raise UserError(
                f"episode {e} is out of range; this dataset has episodes 0..{len(self.episodes) - 1}"
            )
        with self.lock:
            self.view.episode = e
            self.view.frame = int(np.clip(frame, 0, self.episodes[e].length - 1))
            self.moved = time.monotonic()
        # the episodes on screen come first: analyses of episodes no client shows stop
        self.wb.stop_unwatched()
        self.episode(e)
        for panel in self.panels.values():
            if hasattr(panel, "on_episode"):
                panel.on_episode(self)
        self.wb.ensure_records(e, first=True)
        self.panels["status"].show_progress(self)
        self.render()

    def set_frame(self, t: int) -> None:
        with self.lock:
            self.view.frame = int(np.clip(t, 0, self.episodes[self.view.episode].length - 1))
            self.moved = time.monotonic()
        self.render()

    def go_to(self, e: int, t: int) -> None:
        """Show episode e at frame t; panels with `on_frame(ui)` move their controls with it."""
        if e != self.view.episode:
            self.select_episode(e, t)  # its analysis starts at frame t, not at 0
        self.set_frame(t)
        for panel in self.panels.values():
            if hasattr(panel, "on_frame"):
                panel.on_frame(self)

    def show_whatif(self, path: np.ndarray | None, at: tuple[int, int] | None = None) -> None:
        """A what-if chunk's 3D path (None: none) computed on (episode, frame) `at`, for the panels that draw
        it (`on_whatif(ui, path, at)`: shown on that frame only)."""
        for panel in self.panels.values():
            if hasattr(panel, "on_whatif"):
                panel.on_whatif(self, path, at)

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

    def notify(self, message: str, log_it: bool = True) -> None:
        status = self.panels.get("status")
        if status is not None:
            status.message(message)
        if log_it:
            log.warning("%s", message)

    # --- rendering -----------------------------------------------------------------------------------------

    def render(self) -> None:
        """Show the current frame in every camera panel (latest wins: a superseded call returns early)."""
        with self.lock:
            self._generation += 1
            generation = self._generation
            view = dataclasses.replace(self.view)
        with self._render_lock:
            if generation != self._generation or self.closed:
                return
            with self.atomic():
                self.panels["cameras"].show(self, view)
                self.panels["status"].show_frame(self, view)
        for listener in self.frame_listeners:
            with self.lock:
                if generation != self._generation:
                    return
            try:
                listener(self)
            except Exception as err:  # one panel's failure leaves the others (and the images) drawn
                log.error("a panel failed to follow frame %d", view.frame, exc_info=True)
                self.notify(f"a panel failed to follow the frame: {type(err).__name__}: {err}", log_it=False)

    @property
    def client_id(self) -> int:
        return getattr(self.target, "client_id", -1)

    def close(self) -> None:
        """Stop this page's threads (playback, 3D); safe to call twice and while the page is being built (the
        build closes what it made after)."""
        with self.lock:
            self.closed, self.ready = True, False
            panels = list(self.panels.values())
        for panel in panels:
            if hasattr(panel, "close"):
                panel.close()


def resolve_inside(base: Path, name: str) -> Path:
    """`base/name` for a name a browser sent, refused unless it stays inside `base` (no absolute paths or ..)."""
    base = base.resolve()
    path = (base / name).resolve()
    if not name or Path(name).is_absolute() or base not in (path, *path.parents):
        raise UserError(f"{name!r} is not a name inside {base}; use a plain file name")
    return path
