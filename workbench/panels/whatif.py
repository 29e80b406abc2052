"""What if: edit the forward at a named place (zero a head group, clamp the object heads' mass, mix the depth
features with noise, switch the control branch off, add or clamp a feature of the SAE the Features tab shows) and
see the recomputed action chunk against the original."""

from __future__ import annotations

import dataclasses

import numpy as np
import plotly.graph_objects as go

from guidedvla.capture import ClampObjectMass, ControlOff, MixDepth, ScaleHeads, ShiftHeads, ShiftResidual
from probes import sae
from workbench import analysis, inputs, lift
from workbench.panels.features import NO_SAE

TITLE = "What if"
STEER_LIMIT = 1000.0  # |value| the steering input takes (in units of the place's typical activation norm)


@dataclasses.dataclass(frozen=True, eq=False)
class Steer:
    """SAE feature `feature` at `place` added (`mode` "add": value * W_dec[:, f]) or clamped to `value`, and the
    intervention that does it (`probes.sae.shift`)."""

    place: str
    feature: int
    mode: str
    value: float
    edit: ShiftHeads | ShiftResidual


class WhatIfPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self._depth_stats: tuple | None = None  # ((model, episode), statistics) of the last depth mix
        handle = ui.models[0]
        g = handle.model.guidance
        groups = ["none"] + [x for x in handle.groups if x != "all"]
        self.zero = gui.add_dropdown("Zero head group", groups, initial_value="none")
        no_masks = handle.missing.get("object")
        needs = f"needs object masks: {no_masks}" if no_masks else None  # the hint says why it is disabled
        self.clamp = gui.add_checkbox(
            "Clamp object mass", False, disabled=not g.enabled or bool(no_masks), hint=needs
        )
        self.alpha = gui.add_slider("Object mass α", min=0.0, max=1.0, step=0.05, initial_value=1.0)
        self.delta = gui.add_slider(
            "Depth mix δ",
            min=0.0,
            max=1.0,
            step=0.05,
            initial_value=1.0,
            disabled=not g.uses_depth,
            hint="f~ = δ f + (1-δ) ε, ε with the episode's feature statistics; 1 leaves the features untouched",
        )
        self.control_off = gui.add_checkbox("Control branch off", False, disabled=not g.enabled)
        self.sae_feature = gui.add_dropdown(
            "SAE feature", ["none"], initial_value="none", disabled=True, hint=NO_SAE
        )
        self.steer = gui.add_dropdown(
            "Steer", ["add", "clamp"], initial_value="add", disabled=True, hint=NO_SAE
        )
        self.steer_value = gui.add_number(
            "Steer value", 1.0, min=-STEER_LIMIT, max=STEER_LIMIT, step=0.1, disabled=True, hint=NO_SAE
        )
        self._sae = None  # the Features tab's SAE (`features.Loaded`) the controls offer, or None
        self.steering = self._steering_controls()
        self.controls = inputs.Controls(
            zero=self.zero, clamp=self.clamp, alpha=self.alpha, delta=self.delta, control_off=self.control_off
        )
        self.run = gui.add_button("Recompute action chunk")
        self.result = gui.add_markdown(f"Clamp object mass {needs}" if needs else "")
        self.plot = gui.add_plotly(go.Figure(), aspect=1.4)
        self.run.on_click(
            lambda _: inputs.submit_checked(
                ui,
                lambda t: f"what-if on episode {t[0]} frame {t[1]}",
                self._read,
                self._compute,
                key="whatif",
                result=self.result,
            )
        )

    def _steering_controls(self) -> inputs.Controls:
        return inputs.Controls(feature=self.sae_feature, mode=self.steer, value=self.steer_value)

    def offer_sae(self, loaded) -> None:
        """Offer the features of `loaded` (the Features tab's SAE, `features.Loaded`) for steering: the controls
        are set here, then snapshotted, so a value sent while they were disabled is not taken for an offer."""
        with self.ui.lock:
            self.sae_feature.options = ["none", *loaded.options]
            self.sae_feature.value, self.steer.value, self.steer_value.value = "none", "add", 1.0
            self.steer_value.min, self.steer_value.max = -STEER_LIMIT, STEER_LIMIT
            self.steer.options = ["add", "clamp"]
            hint = f"features of the SAE on {loaded.place.name} (Features tab)"
            for control in (self.sae_feature, self.steer, self.steer_value):
                control.disabled, control.hint = False, hint
            self._sae, self.steering = loaded, self._steering_controls()

    def _read(self) -> tuple[int, int, dict]:
        """(episode, frame, checked values) at the click: the job computes what was on screen then; "sae" is the
        steering (a `Steer`) or None."""
        with self.ui.lock:
            e, t = self.ui.view.episode, self.ui.view.frame
            loaded, steering = self._sae, self.steering
        values = self.controls.values()
        chosen = steering.values()
        values["sae"] = None
        if chosen["feature"] != "none":
            f = loaded.options[chosen["feature"]]  # one of the offered options: `steering` checked it
            mode, value = chosen["mode"], float(chosen["value"])
            edit = sae.shift(loaded.sae, loaded.place, feature=f, **{mode: value})
            values["sae"] = Steer(loaded.place.name, f, mode, value, edit)
        return e, t, values

    def interventions(self, episode, t: int, values: dict) -> list:
        """The edits that `values` (the checked `self.controls.values()`) ask for at frame t."""
        handle = self.ui.models[0]
        edits = []
        if values["zero"] != "none":
            edits.append(ScaleHeads(heads=values["zero"], scale=0.0, layers=handle.layers))
        if values["clamp"]:
            # the frame's object targets as the model reads them (valid views only, as the extraction clamps)
            item = handle.frames[handle.frames.episode_items(episode.info.index).start + t]
            maps = item["object_maps"] * item["object_valid"][:, None]
            edits.append(ClampObjectMass(alpha=values["alpha"], object_maps=maps[None]))
        if values["delta"] < 1.0 and handle.model.guidance.uses_depth:
            key = (id(handle), episode.info.index)
            if self._depth_stats is None or self._depth_stats[0] != key:
                self._depth_stats = (key, analysis.depth_stats(handle, episode.info.index))
            mean, std = self._depth_stats[1]
            edits.append(MixDepth(delta=values["delta"], mean=mean, std=std))
        if values["control_off"]:
            edits.append(ControlOff())
        if values.get("sae") is not None:
            edits.append(values["sae"].edit)
        return edits

    def _compute(self, job, target: tuple[int, int, dict]) -> None:
        ui = self.ui
        e, t, values = target
        handle, episode = ui.models[0], ui.episode(e)
        edits = self.interventions(episode, t, values)
        # sampled here at batch 1 like the edit, not read from the record (sampled in batches): float32
        # rounding with the batch would show as a change
        original = analysis.sample(handle, e, [t])[0]
        edited = analysis.sample(handle, e, [t], edits)[0] if edits else original
        job.check()
        change = np.linalg.norm(edited - original, axis=-1)
        start = episode.state[t, :3]
        end_shift = lift.chunk_trajectory(start, edited)[-1] - lift.chunk_trajectory(start, original)[-1]
        steer = values.get("sae")
        names = [describe(steer if steer is not None and edit is steer.edit else edit) for edit in edits]
        names = names or ["no edit"]
        self.result.content = (
            f"frame {t}, edits: {'; '.join(names)}  \n"
            f"mean |Δa| per step **{change.mean():.4f}**, max {change.max():.4f} (dataset action units)  \n"
            f"end of chunk moves **{100 * np.linalg.norm(end_shift):.2f} cm**"
        )
        ui.show_whatif(lift.chunk_trajectory(start, edited) if edits else None, at=(e, t))
        fig = go.Figure()
        dims = ["dx", "dy", "dz", "grip"][: original.shape[1]]
        for d, name in enumerate(dims):
            fig.add_trace(go.Scatter(y=original[:, d], name=f"{name} original", line={"dash": "solid"}))
            fig.add_trace(go.Scatter(y=edited[:, d], name=f"{name} edited", line={"dash": "dot"}))
        fig.update_layout(
            title="action chunk: original vs edited",
            xaxis_title="step in chunk",
            margin={"l": 40, "r": 10, "t": 40, "b": 30},
        )
        self.plot.figure = fig


def describe(edit) -> str:
    """An intervention as the result names it: its kind and the parameters it ran with, e.g.
    "ScaleHeads ×0 (object heads, layers 2,3)", "ClampObjectMass α=0.50 (object heads)", "MixDepth δ=0.25",
    "SAE feature 3 add 2 (skill.5)"."""

    def where(heads=None, layers=None, path="auto") -> str:
        parts = (
            []
            if heads is None
            else [f"{heads} heads" if isinstance(heads, str) else f"heads {listed(heads)}"]
        )
        parts += [] if layers is None else [f"layers {listed(layers)}"]
        parts += [] if path == "auto" else [f"{path} path"]
        return f" ({', '.join(parts)})" if parts else ""

    def listed(numbers) -> str:
        return ",".join(map(str, numbers))

    if isinstance(edit, ScaleHeads):
        return f"ScaleHeads ×{edit.scale:g}" + where(edit.heads, edit.layers, edit.path)
    if isinstance(edit, ClampObjectMass):
        return f"ClampObjectMass α={edit.alpha:.2f}" + where(edit.heads, edit.layers, edit.path)
    if isinstance(edit, MixDepth):
        return f"MixDepth δ={edit.delta:.2f}"
    if isinstance(edit, ControlOff):
        return "ControlOff" + where(layers=edit.layers)
    if isinstance(edit, Steer):
        return f"SAE feature {edit.feature} {edit.mode} {edit.value:g} ({edit.place})"
    raise TypeError(f"no description of a {type(edit).__name__}")


def build(ui) -> WhatIfPanel:
    return WhatIfPanel(ui)
