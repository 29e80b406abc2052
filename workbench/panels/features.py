"""Features: a TopK sparse autoencoder (probes.sae) trained here on a place of the primary checkpoint (the skill
heads' pooled outputs or an expert layer's residual stream) from the workbench's own records, saved into the
session and read back from there instead of retrained; then a browser of its features, each with the label it
tracks, its top frames (a button jumps to one) and its activation over the episode on screen, a marker at the
frame on screen. The What-if tab steers with the SAE shown here."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import threading
from pathlib import Path

import numpy as np
import plotly.graph_objects as go

from guidedvla.errors import UserError
from probes import sae
from probes.extract import extract_episode, model_id
from workbench import inputs
from workbench.inputs import plain
from workbench.panels.export import code
from workbench.state import resolve_inside

TITLE = "Features"
SAE_DIR = "sae"  # SESSION/sae/<checkpoint>_<dataset>/<place>_w<width>_k<k>_steps<steps>_seed<seed>_ep<n>/
TOP = 8  # top frames shown per feature (probes.sae.analyse keeps 8)
THUMB = 96  # pixels a thumbnail's longer side has at most
NO_SAE = "train or load an SAE in Features"
TOP_OPTIONS = tuple(f"#{i + 1}" for i in range(TOP))
LABELS = {"skill": "skill", "object_mass": "object mass", "task": "task"}


@dataclasses.dataclass
class Loaded:
    """An SAE of the primary checkpoint as the panels use it: weights, place, config, its report (sae.json),
    the activations it reads (for the episode curves) and where it lives in the session."""

    sae: sae.TopKSAE
    place: sae.Place
    config: sae.SAEConfig
    report: dict
    acts: sae.Activations
    folder: Path
    options: dict[str, int]  # the feature selector's option text -> feature index, best-scored first


def score(row: dict) -> tuple[float, str]:
    """(|r| of the label a feature correlates with most, that label as text), or (0, "") without labels."""
    best = (0.0, "")
    for key, name in LABELS.items():
        value = row.get(key)
        if isinstance(value, dict):  # skill / task: the class of largest r
            r, text = value["r"], f"{name} {value['class']}"
        elif isinstance(value, float):
            r, text = value, name
        else:
            continue
        if math.isfinite(r) and abs(r) > best[0]:
            best = (abs(r), f"{text} r={r:+.2f}")
    return best


def named(row: dict, skill_names: list[str]) -> dict:
    """A report's feature row with its skill class (an id) as the dataset's skill name, where it has one."""
    skill = row.get("skill")
    if isinstance(skill, dict) and isinstance(skill["class"], int) and skill["class"] < len(skill_names):
        return row | {"skill": skill | {"class": skill_names[skill["class"]]}}
    return row


def feature_options(report: dict, skill_names: list[str]) -> dict[str, int]:
    """Option text -> feature for the features that fired, ordered by |label correlation| (by firing rate where
    the data carry no label); e.g. "3: skill push r=+0.81, fires 12%"."""
    rows = []
    for row in report["features"]:
        if row["rate"] <= 0:
            continue
        r, label = score(named(row, skill_names))
        rows.append((-r, -row["rate"], row["feature"], label))
    rows.sort()
    options = {}
    for _, rate, f, label in rows:
        options[f"{f}: {label + ', ' if label else ''}fires {-rate:.0%}"] = f
    return options


def folder_name(place: str, config: sae.SAEConfig, episodes: int) -> str:
    return f"{place}_w{config.width}_k{config.k}_steps{config.steps}_seed{config.seed}_ep{episodes}"


class FeaturesPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        handle = ui.models[0]
        self.current: Loaded | None = None
        self._lock = threading.RLock()  # the SAE is set by a job, read by the page's callbacks
        self._marked: tuple[int, int] | None = None  # (episode, frame) the curve's marker shows
        self._shown: int | None = None  # the feature on screen
        self._top: list[dict] = []  # the shown feature's top frames, in button order
        self._building = False  # `show` is replacing the feature selector's options
        places = [f"expert.{layer}.residual" for layer in handle.layers]
        try:
            sae.resolve_place(handle.model, "skill")
            places.insert(0, "skill")
        except UserError:  # no skill heads in the model's head partition
            pass
        self.place = gui.add_dropdown(
            "SAE place",
            places,
            initial_value=places[0],
            hint="skill: the skill heads' outputs at the last guided layer; expert.L.residual: the residual "
            "stream after expert layer L",
        )
        self.width = gui.add_number("SAE width", 64, min=1, max=4096, step=1, hint="dictionary size")
        self.k = gui.add_number("SAE k", 4, min=1, max=256, step=1, hint="active features per token (TopK)")
        self.steps = gui.add_number("SAE steps", 2000, min=1, max=100_000, step=1, hint="Adam steps")
        self.seed = gui.add_number("SAE seed", 0, min=0, max=2**31 - 1, step=1)
        n = len(ui.episodes)
        self.episodes = gui.add_number(
            "SAE episodes", n, min=1, max=n, step=1, hint="the first n episodes (a quarter held out)"
        )
        self.train = gui.add_button(
            "Train SAE",
            hint="on every episode's records; an SAE saved in the session is loaded, not retrained",
        )
        self.path = gui.add_text(
            "SAE folder", "", hint="a folder inside the session holding sae.safetensors and sae.json"
        )
        self.load = gui.add_button("Load SAE")
        self.summary = gui.add_markdown("")
        self.feature = gui.add_dropdown("Feature", ["none"], initial_value="none", disabled=True, hint=NO_SAE)
        self.info = gui.add_markdown("")
        self.plot = gui.add_plotly(go.Figure(layout={"title": "no SAE yet"}), aspect=2.0)
        self.go = gui.add_button_group("Go to top frame", TOP_OPTIONS)
        blank = np.zeros((8, 8, 3), np.uint8)
        self.thumbs = [gui.add_image(blank, label=option, visible=False) for option in TOP_OPTIONS]
        self.controls = inputs.Controls(
            place=self.place,
            width=self.width,
            k=self.k,
            steps=self.steps,
            seed=self.seed,
            episodes=self.episodes,
            path=self.path,
        )
        self.choice = inputs.Controls(feature=self.feature)
        self.train.on_click(
            lambda _: inputs.submit_checked(
                ui, lambda t: f"SAE on {t[0]}", self._read_train, self._open, key="sae", result=self.summary
            )
        )
        self.load.on_click(
            lambda _: inputs.submit_checked(
                ui, lambda t: f"load SAE {t[0]}", self._read_load, self._open, key="sae", result=self.summary
            )
        )
        self.feature.on_update(lambda _: self._choose())
        self.go.on_click(lambda _: self.go_top(self.go.value))
        ui.frame_listeners.append(self.follow_frame)

    # --- training and loading -----------------------------------------------------------------------------

    def model_folder(self) -> Path:
        """SESSION/sae/<checkpoint name>-<content id>_<dataset folder name>-<content id>: the SAEs of the
        primary checkpoint on this dataset."""
        ui, handle = self.ui, self.ui.models[0]
        ckpt, data = (re.sub(r"[^A-Za-z0-9_.-]", "_", n) for n in (handle.name, Path(ui.source.root).name))
        cid = model_id(ui.session, handle.model)
        return ui.session.root / SAE_DIR / f"{ckpt}-{cid[:8]}_{data}-{ui.wb.dataset_id[:8]}"

    def _read_train(self) -> tuple[str, Path, sae.SAEConfig | None, list[int]]:
        """(place, folder, config, episodes) of the checked inputs; UserError for a k over the width."""
        v = self.controls.values()
        if v["k"] > v["width"]:
            raise UserError(
                f"SAE k {v['k']} must be at most SAE width {v['width']}; lower k or widen the SAE"
            )
        config = sae.SAEConfig(width=v["width"], k=v["k"], steps=v["steps"], seed=v["seed"])
        n = v["episodes"]
        return v["place"], self.model_folder() / folder_name(v["place"], config, n), config, list(range(n))

    def _read_load(self) -> tuple[str, Path, None, None]:
        """The typed folder, inside the session (UserError otherwise), holding a saved SAE."""
        text = self.controls.value("path").strip()
        if not text:
            raise UserError("SAE folder is empty; type a folder inside the session that holds an SAE")
        folder = resolve_inside(self.ui.session.root, text)
        own, inside = self.model_folder().resolve(), folder.resolve()
        if own != inside and own not in inside.parents:  # its top frames index another dataset or checkpoint
            raise UserError(
                f"SAE folder {text!r} is not one of this checkpoint's SAEs on this dataset; load one under "
                f"{self.model_folder().relative_to(self.ui.session.root)}"
            )
        if not (folder / sae.SAE_FILE).is_file() or not (folder / sae.REPORT_FILE).is_file():
            raise UserError(
                f"SAE folder {text!r} holds no {sae.SAE_FILE} and {sae.REPORT_FILE}; train an SAE first"
            )
        return text, folder, None, None

    def _open(self, job, target: tuple[str, Path, sae.SAEConfig | None, list[int] | None]) -> None:
        """Load the SAE saved in the folder, or (a config and no SAE there yet) train it on the episodes' records
        and save it there; then browse it and offer it to What if."""
        ui, handle = self.ui, self.ui.models[0]
        text, folder, config, episodes = target
        trained = config is not None and not (folder / sae.SAE_FILE).is_file()
        if trained:
            place = sae.resolve_place(handle.model, text)
        else:
            weights, place, config = sae.load(folder)
            report = json.loads((folder / sae.REPORT_FILE).read_text())
            episodes = sorted(report["episodes"]["train"] + report["episodes"]["test"])
            expected = sae.resolve_place(handle.model, place.name)
            if expected != place:
                raise UserError(
                    f"the SAE in {folder.name} reads {place.name} heads {list(place.heads)}; "
                    f"{handle.name} has {list(expected.heads)} there: train one for this checkpoint"
                )
        acts = self._collect(job, place, episodes)
        if trained:
            self.summary.content = f"SAE: training on {len(acts.x)} tokens of dim {acts.dim}…"
            job.progress(0, 1, "training")
            fit, report = sae.analyse(handle.model, handle.frames, acts, config)
            job.check()
            sae.save(folder, fit, acts.place, report)
            weights = fit.sae
        elif acts.dim != weights.W_dec.shape[0]:
            raise UserError(
                f"the SAE in {folder.name} reads {weights.W_dec.shape[0]} dimensions; {handle.name}'s "
                f"{place.name} has {acts.dim}: train one for this checkpoint"
            )
        loaded = Loaded(
            weights, place, config, report, acts, folder, feature_options(report, ui.source.skill_names)
        )
        self.show(loaded, "trained" if trained else "loaded")

    def _collect(self, job, place: sae.Place, episodes: list[int]) -> sae.Activations:
        """The place's activations over `episodes`, from the workbench's records (`handle.spec`: what it
        analysed, extracted here where the session lacks an episode) and, for the residual, one more pass per
        episode; both cached in the session, each episode told as it goes."""
        ui, handle = self.ui, self.ui.models[0]
        n = len(episodes)
        for i, e in enumerate(episodes):
            self.summary.content = f"SAE: records and {place.name}, episode {i}/{n}…"
            job.progress(i, n, f"records and {place.name}")
            extract_episode(handle.model, handle.frames, e, ui.session, handle.spec)
            if place.kind == "residual":
                sae.residual_activations(handle.model, handle.frames, e, place.layer, ui.session, handle.spec)
        job.check()
        return sae.collect(handle.model, handle.frames, ui.session, place, episodes, spec=handle.spec)

    def show(self, loaded: Loaded, verb: str) -> None:
        """Browse `loaded`: its summary, the feature selector (best feature first) and What if's steering."""
        with self._lock:
            self.current, self._building = loaded, True
            options = list(loaded.options) or ["none"]
            try:  # setting the options and value calls `_choose`: it waits for the new snapshot
                self.feature.options = options
                self.feature.value = options[0]
            finally:
                self._building = False
            self.feature.disabled = not loaded.options
            self.feature.hint = None if loaded.options else "no feature fired"
            self.choice = inputs.Controls(feature=self.feature)
            self.path.value = str(loaded.folder.relative_to(self.ui.session.root.resolve()))
            self.summary.content = summary(loaded, verb, self.ui.session.root.resolve())
            self.show_feature(loaded.options.get(options[0]))
        whatif = self.ui.panels.get("whatif")
        if whatif is not None:
            whatif.offer_sae(loaded)

    # --- the feature browser --------------------------------------------------------------------------------

    def _choose(self) -> None:
        with self._lock:
            if self._building or self.current is None:
                return
            try:
                option = self.choice.value("feature")
            except UserError as err:
                self.ui.notify(str(err))
                return
            self.show_feature(self.current.options.get(option))

    def show_feature(self, f: int | None) -> None:
        """Feature f's labels, top frames and curve over the episode on screen (None: nothing fired)."""
        with self._lock:
            loaded, ui = self.current, self.ui
            self._shown = f
            if loaded is None or f is None:
                self._top = []
                self.info.content = "no feature fired on these activations" if loaded else ""
                self._draw(None)
                return
            row = named(loaded.report["features"][f], ui.source.skill_names)
            self._top = row["top_frames"][:TOP]
            labels = []
            for key, name in LABELS.items():
                value = row.get(key)
                if isinstance(value, dict):
                    labels.append(f"{name}: r={value['r']:+.2f} with {plain(value['class'])}")
                elif isinstance(value, float):
                    labels.append(f"{name}: r={value:+.2f}")
            missing = [
                f"{LABELS.get(k, k)} left out: {plain(s)}" for k, s in loaded.report["missing"].items()
            ]
            self.info.content = (
                f"feature {f}: fires on {row['rate']:.1%} of tokens, mean activation {row['mean']:.3f}  \n"
                + "  \n".join(labels + missing)
            )
            camera = next((c for c in ui.models[0].cameras if c), ui.source.cameras[0])
            for i, image in enumerate(self.thumbs):
                if i < len(self._top):
                    top = self._top[i]
                    frame = ui.wb.episode(top["episode"]).cameras[camera][top["frame"]]
                    s = max(1, -(-max(frame.shape[:2]) // THUMB))
                    image.image = np.ascontiguousarray(frame[::s, ::s])
                    image.label = (
                        f"#{i + 1}: episode {top['episode']} frame {top['frame']} ({top['activation']:.2f})"
                    )
                image.visible = i < len(self._top)
            self._draw(f)

    def _draw(self, f: int | None) -> None:
        """The curve of feature f over the episode on screen, its marker at the frame on screen."""
        ui, loaded = self.ui, self.current
        e, t = ui.view.episode, ui.view.frame
        fig = go.Figure()
        self._marked = None
        if f is not None and (loaded.acts.episode == e).any():
            y = sae.episode_activation(loaded.sae, loaded.acts, e, f)
            fig.add_trace(go.Scatter(x=np.arange(len(y)), y=y, mode="lines", name=f"feature {f}"))
            fig.add_vline(x=t, line={"color": "red", "width": 2})  # moved by `follow_frame`
            self._marked = (e, t)
            pooled = "steps and queries" if loaded.place.kind == "residual" else "denoising steps"
            title = f"feature {f} over episode {e} (mean over {pooled})"
        elif f is not None:
            title = f"episode {e} is not among the SAE's episodes"
        else:
            title = "no SAE yet" if loaded is None else "no feature to show"
        fig.update_layout(
            title=title, xaxis_title="frame", margin={"l": 50, "r": 10, "t": 40, "b": 30}, showlegend=False
        )
        self.plot.figure = fig

    def shown(self) -> int | None:
        """The feature on screen (None: none)."""
        with self._lock:
            return self._shown

    def on_episode(self, ui) -> None:
        with self._lock:
            if self.current is not None:
                self._draw(self.shown())

    def follow_frame(self, ui) -> None:
        """Move the curve's marker to the frame on screen (the one layout shape; the figure is not rebuilt)."""
        with self._lock:
            e, t = ui.view.episode, ui.view.frame
            if self._marked is None or self._marked == (e, t) or self._marked[0] != e:
                return
            fig = self.plot.figure
            fig.layout.shapes[0].update(x0=t, x1=t)
            self._marked = (e, t)
            self.plot.figure = fig

    def go_top(self, option: str) -> None:
        """Show the top frame a "#i" button names (a value no button offers, or past the list, is told)."""
        with self._lock:
            top = list(self._top)
        if option not in TOP_OPTIONS:
            self.ui.notify(f"Go to top frame = {repr(option)[:40]} is not a button of this page")
            return
        i = TOP_OPTIONS.index(option)
        if i >= len(top):
            self.ui.notify(f"top frame {option}: the feature shown has {len(top)} top frames")
            return
        self.ui.go_to(top[i]["episode"], top[i]["frame"])


def summary(loaded: Loaded, verb: str, root: Path) -> str:
    """What the SAE's report says: held-out variance explained, the flow-matching loss with the SAE's
    reconstruction in place, dead features, the labels left out, and the folder."""
    r, c = loaded.report, loaded.config
    fm, ve = r["fm_loss"], r["variance_explained"]
    lines = [
        f"{verb} SAE {r['place']} (width {c.width}, k {c.k}): variance explained **{ve['test']:.3f}** held-out "
        f"({ve['train']:.3f} train)",
        f"flow-matching loss {fm['clean']:.4f} → {fm['sae']:.4f} with the SAE ({fm['mean_ablation']:.4f} "
        f"mean-ablated, {fm['frames']} held-out frames)",
        f"dead features {r['dead']['training']} of {c.width} ({r['dead']['never_fired']} never fired), "
        f"{len(loaded.options)} listed",
    ]
    lines += [f"{LABELS.get(k, k)} correlations left out: {plain(s)}" for k, s in r["missing"].items()]
    lines.append(f"in {code(loaded.folder.relative_to(root))}")
    return "  \n".join(lines)


def build(ui) -> FeaturesPanel:
    return FeaturesPanel(ui)
