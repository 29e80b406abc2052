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
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

from guidedvla.errors import UserError
from sessions import Session
from workbench import analysis, overlay
from workbench.analysis import ModelHandle
from workbench.source import DatasetSource, Episode
from workbench.worker import Ticket, Worker

log = logging.getLogger("workbench")
DISPLAY_SIZE = 224  # camera images are shown upscaled (nearest) to about this size
RENDER_CACHE = 400  # rendered images kept (150 KB each at 224 px): two cameras x two checkpoints x 100 frames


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
        self.checkpoint_ids = [session.bind_checkpoint(m.path, name=m.name) for m in models]
        self.camera = None  # front PinholeCamera, made on first 3D use
        self._probe_model = None
        self._episode_cache: collections.OrderedDict[int, Episode] = collections.OrderedDict()
        self._records: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._progress: dict[tuple[int, int], tuple[int, int]] = {}
        self._rendered: collections.OrderedDict[tuple, np.ndarray] = collections.OrderedDict()
        self._render_lock = threading.Lock()
        self._generation = 0
        self.render_stats = {"hits": 0, "misses": 0}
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

    def record(self, m: int = 0, e: int | None = None) -> dict[str, np.ndarray] | None:
        """The (possibly still partial) record of model m on episode e, or None if nothing is computed yet."""
        e = self.view.episode if e is None else e
        with self.lock:
            return self._records.get((m, e))

    def record_complete(self, m: int = 0, e: int | None = None) -> bool:
        e = self.view.episode if e is None else e
        rec = self.record(m, e)
        return rec is not None and len(rec["actions"]) == self.episodes[e].length

    def cache_key(self, m: int, e: int) -> dict:
        spec = dataclasses.asdict(analysis.capture_spec(self.models[m]))
        return {
            "checkpoint": self.checkpoint_ids[m],
            "dataset": self.dataset_id,
            "episode": e,
            "capture": spec,
            "noise": "seed=frame",
        }

    def ensure_records(self, e: int, first: bool = False) -> None:
        """Load episode e's records from the session, or compute them in the background (primary model first;
        `first` puts them before other waiting work)."""
        jobs = []
        for m in range(len(self.models)):
            if self.record_complete(m, e):
                continue
            entry = self.session.cache(
                analysis.NAMESPACE, self.cache_key(m, e), schema=analysis.RECORD_SCHEMA
            )
            cached = entry.load()
            if cached is not None:
                with self.lock:
                    self._records[(m, e)] = {k: np.asarray(v) for k, v in cached.tensors.items()}
                    self._progress[(m, e)] = (1, 1)
                self._record_done(m)
                continue
            jobs.append(
                (f"analyse:{m}:{e}", lambda ticket, m=m, entry=entry: self._analyse(ticket, m, e, entry))
            )
        for key, job in reversed(jobs) if first else jobs:
            self.worker.submit(key, job, first=first)

    def _analyse(self, ticket: Ticket, m: int, e: int, entry) -> None:
        episode = self.episode(e)
        started = time.perf_counter()

        def progress(done: int, total: int, partial: dict[str, np.ndarray]) -> bool:
            with self.lock:
                self._records[(m, e)] = partial
                self._progress[(m, e)] = (done, total)
            self.panels["status"].show_progress(self)
            if e == self.view.episode:
                self.render()
            return not ticket.stale

        record = analysis.analyse_episode(self.models[m], episode, progress)
        if len(record["actions"]) == episode.length:
            entry.save(record, {"seconds": round(time.perf_counter() - started, 2)})
            self._record_done(m)

    def _record_done(self, m: int) -> None:
        self.panels["status"].show_progress(self)
        for listener in self.record_listeners:
            listener(self, m)

    def probe_model(self):
        """The primary checkpoint as `probes` loads it (bound to the session by content id), loaded once."""
        with self.lock:
            if self._probe_model is None:
                from probes.extract import load_model

                self._probe_model = load_model(self.session, self.models[0].path)
            return self._probe_model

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
                or (k in ("show_mask", "show_overlay", "compare") and isinstance(v, bool))
            )
            if not ok:
                self.notify(f"ignored {k}={v!r}: not one of the values this page offers")
                return
        with self.lock:
            for k, v in changes.items():
                setattr(self.view, k, v)
        self.render()

    def notify(self, message: str) -> None:
        status = self.panels.get("status")
        if status is not None:
            status.message(message)
        log.warning("%s", message)

    # --- rendering -----------------------------------------------------------------------------------------

    def heat(self, m: int, cam: int, view: View | None = None) -> np.ndarray | None:
        """The selected attention over camera slot `cam`'s source pixels [H, W] for the current frame, in units
        of the uniform share of a patch (depth token), or None when the frame is not analysed yet or the selection
        has nothing on this camera."""
        view = view or self.view
        handle, rec = self.models[m], self.record(m, view.episode)
        if rec is None or view.frame >= len(rec["actions"]):
            return None
        episode = self.episode(view.episode)
        H, W = episode.cameras[handle.cameras[cam]].shape[1:3]
        layers = list(handle.layers)
        if view.layer != "mean" and int(view.layer) not in layers:
            return None  # a compared checkpoint of another size may not have this layer
        layer_rows = slice(None) if view.layer == "mean" else [layers.index(int(view.layer))]
        heads = handle.heads(view.group)
        if view.head != "mean":
            if int(view.head) not in heads:
                return None
            heads = (int(view.head),)
        step = min(view.step, rec["image_attn"].shape[1] - 1)
        if view.group == "depth" and "depth_attn" in rec:
            if cam != 0:
                return None  # the depth heads read the front camera's depth features only
            depth_heads = handle.heads("depth")
            rows = [depth_heads.index(h) for h in heads]
            tokens = rec["depth_attn"][view.frame, step][layer_rows][:, rows].mean((0, 1))
            feat_h, _ = analysis.depth_feature_shape(handle)
            stride = handle.image_size // feat_h
            grid = handle.model.guidance.depth_grid
            # depth attention sums to 1 over the Td tokens: x Td is "x uniform"
            return overlay.depth_tokens_to_pixels(tokens * len(tokens), grid, handle.image_size, stride, H, W)
        patches = rec["image_attn"][view.frame, step][layer_rows][:, list(heads), cam].mean((0, 1))
        index = overlay.patch_index_map(H, W, handle.image_size, handle.patch_size)
        return overlay.patches_to_pixels(patches * len(patches), index)

    def frame_image(self, m: int, cam: int, view: View | None = None) -> np.ndarray:
        """The displayed image of camera slot `cam` for model m: RGB, overlay, mask outline, upscaled (cached)."""
        view = view or self.view
        handle = self.models[m]
        name = handle.cameras[cam]
        analysed = self.record(m, view.episode) is not None and view.frame < len(
            self.record(m, view.episode)["actions"]
        )
        key = (m, view.episode, view.frame, name, view.show_mask, view.show_overlay and analysed)
        key += view.overlay_key() if view.show_overlay else ()
        with self.lock:
            if key in self._rendered:
                self._rendered.move_to_end(key)
                self.render_stats["hits"] += 1
                return self._rendered[key]
        self.render_stats["misses"] += 1
        episode = self.episode(view.episode)
        rgb = episode.cameras[name][view.frame]
        if view.show_overlay:
            heat = self.heat(m, cam, view)
            if heat is not None:
                rgb = overlay.blend(rgb, overlay.normalise(heat, view.normalise), view.colormap, view.opacity)
        if view.show_mask and name in episode.masks:
            rgb = overlay.draw_outline(rgb, episode.masks[name][view.frame])
        image = overlay.upscale(rgb, max(1, DISPLAY_SIZE // rgb.shape[0]))
        with self.lock:
            self._rendered[key] = image
            while len(self._rendered) > RENDER_CACHE:
                self._rendered.popitem(last=False)
        return image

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
