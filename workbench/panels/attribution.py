"""Attribution: which inputs drive a chosen part of the action chunk at the frame on screen (`probes.attribution`:
integrated gradients, gradient x input, or attention rollout through the expert and the prefix), drawn over each
camera image patch by patch, as a token strip over the instruction (and the state), with the totals per part, the
completeness error of the gradient methods and, when asked, the model-randomisation check in one sentence."""

from __future__ import annotations

import functools
import html
import json
import time

import numpy as np
import plotly.graph_objects as go

from guidedvla.errors import UserError
from workbench import inputs, overlay
from workbench.render import DISPLAY_SIZE

TITLE = "Attribution"
RUN_LABEL = "Attribute this frame"
SIGNED_COLOURS = "RdBu_r"  # signed overlays: blue < 0 < red
ABS_COLOURS = "inferno"
OPACITY = 0.65
# the probes' argument names in their sentences, as this panel labels them
FIELD_NAMES = {"--steps": "Horizon range", "--dims": "Action dims"}


@functools.cache
def _signed_lut() -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps[SIGNED_COLOURS](np.linspace(0, 1, 256))[:, :3] * 255).round().astype(np.uint8)


def signed_blend(rgb: np.ndarray, values: np.ndarray, opacity: float = OPACITY) -> np.ndarray:
    """RGB uint8 [H, W, 3] with signed values in [-1, 1] painted over it in a diverging map (alpha = opacity *
    |value|: small attributions stay see-through), as `overlay.blend` does for [0, 1] heat."""
    values = np.clip(np.nan_to_num(values), -1, 1)
    colours = _signed_lut()[((values + 1) * 127.5).astype(np.uint8)].astype(np.float32)
    alpha = (opacity * np.abs(values))[..., None]
    return (rgb.astype(np.float32) * (1 - alpha) + colours * alpha).round().astype(np.uint8)


def camera_overlay(
    rgb: np.ndarray, patches, handle, signed: bool, method: str, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """(overlay at the camera image's size, colour bar strip `width` wide) of one camera's patch attribution [P]
    (None: the slot has no image on this frame), mapped to source pixels as the attention overlays are."""
    H, W = rgb.shape[:2]
    if patches is None:
        return rgb, overlay.colour_bar(width, ABS_COLOURS, 0.0, 0.0, "no image in this slot on this frame")
    index = overlay.patch_index_map(H, W, handle.image_size, handle.patch_size, handle.processor.pad_images)
    pixels = overlay.patches_to_pixels(np.asarray(patches, np.float32), index)
    lim = float(np.abs(pixels).max())
    if lim == 0.0:
        return rgb, overlay.colour_bar(width, ABS_COLOURS, 0.0, 0.0, f"{method}: 0 on every patch")
    if signed:
        caption = f"{method} per patch: red +, blue -, full colour at ±{lim:.3g}"
        return signed_blend(rgb, pixels / lim), overlay.colour_bar(width, ABS_COLOURS, 0.0, 0.0, caption)
    what = "rollout mass" if method == "rollout" else f"|{method}|"  # rollout mass is never negative
    bar = overlay.colour_bar(width, ABS_COLOURS, 0.0, lim, f"{what} per patch")
    return overlay.blend(rgb, np.abs(pixels) / lim, ABS_COLOURS, OPACITY), bar


def strip_label(token: str) -> str:
    """A token as a tick label: control characters written out (a newline as \\n), HTML characters escaped
    (plotly reads tick text as HTML)."""
    return html.escape(json.dumps(token)[1:-1])


def randomisation_sentence(check: dict) -> str:
    """The model-randomisation check (`probes.attribution.randomisation_check`) in one sentence."""
    random, control = check["random"], check["control"]
    verdict = "passed" if random < control else "failed"
    meaning = (
        "the attribution depends on the trained weights"
        if random < control
        else "this attribution says little about what the trained expert does"
    )
    return (
        f"model-randomisation check {verdict}: with the expert re-initialised the patch attribution correlates "
        f"ρ = {random:.2f} with this one, against ρ = {control:.2f} for the trained model under other noise "
        f"(Spearman of |patch attribution|), so {meaning}"
    )


class AttributionPanel:
    def __init__(self, ui):
        from probes.attribution import DEFAULT_IG_STEPS, METHODS, REDUCES

        gui = ui.gui
        self.ui = ui
        handle = ui.models[0]
        self.horizon = handle.model.config.action_horizon
        processor = handle.processor
        self.action_dims = processor.action_out_dims or processor.action_norm.size
        self.method = gui.add_dropdown(
            "Attribution method",
            METHODS,
            initial_value="ig",
            hint="ig: integrated gradients (completeness holds); gxi: gradient x input (one gradient); "
            "rollout: attention rollout (ignores the dims)",
        )
        self.ig_steps = gui.add_slider(
            "IG steps",
            min=2,
            max=128,
            step=1,
            initial_value=DEFAULT_IG_STEPS,
            hint="quadrature nodes of integrated gradients: more, a smaller completeness error",
        )
        self.steps = gui.add_text(
            "Horizon range", f"0:{min(10, self.horizon)}", hint=f"A:B, steps A..B-1 of the {self.horizon}"
        )
        self.dims = gui.add_text(
            "Action dims", "", hint=f"e.g. 0,1,2 of 0..{self.action_dims - 1}; empty: every action dim"
        )
        self.reduce = gui.add_dropdown(
            "Reduce",
            REDUCES,
            initial_value="sum",
            hint="sum of the slice, or its L2 norm (signs do not cancel)",
        )
        self.signed = gui.add_checkbox("Signed colours", False, hint="red pushes the target up, blue down")
        self.sanity = gui.add_checkbox(
            "Model-randomisation check", False, hint="also attributes a re-initialised expert and other noise"
        )
        self.run = gui.add_button(RUN_LABEL)
        self.result = gui.add_markdown("")
        self.images = [
            gui.add_image(
                np.zeros((8, 8, 3), np.uint8), label=f"{cam} · attribution", format="jpeg", jpeg_quality=90
            )
            for cam in handle.cameras
        ]
        self.tokens = gui.add_plotly(go.Figure(layout={"title": "token strip: press the button"}), aspect=2.5)
        self.totals = gui.add_markdown("")
        self.controls = inputs.Controls(
            method=self.method,
            ig_steps=self.ig_steps,
            steps=self.steps,
            dims=self.dims,
            reduce=self.reduce,
            signed=self.signed,
            sanity=self.sanity,
        )
        self.overlays: dict[str, np.ndarray] = {}  # camera -> the last overlay, at the camera image's size
        self.run.on_click(
            lambda _: inputs.submit_checked(
                ui,
                lambda v: f"attribution ({v[3]['method']}) of episode {v[0]} frame {v[1]}",
                inputs.telling(self._read, self.result),
                self._compute,
                key="attribution",
                result=self.result,
            )
        )

    def target(self, values: dict):
        """The chunk part the checked `values` name (`probes.attribution.Target`, checked against the chunk);
        UserError in this panel's words."""
        from probes.attribution import Target, parse_dims, parse_steps

        try:
            steps = parse_steps(values["steps"].strip() or None)
            dims = parse_dims(values["dims"].strip() or None)
            return Target(steps, dims, values["reduce"]).checked(self.horizon, self.action_dims)
        except UserError as err:
            text = str(err)
            for flag, label in FIELD_NAMES.items():
                text = text.replace(flag, label)
            raise UserError(text) from None

    def _read(self) -> tuple[int, int, object, dict]:
        """(episode, frame, target, checked values) at the click: the job attributes what was on screen then."""
        values = self.controls.values()
        target = self.target(values)
        with self.ui.lock:
            e, t = self.ui.view.episode, self.ui.view.frame
        return e, t, target, values

    def _compute(self, job, read) -> None:
        from probes.attribution import attribute_frames

        ui, handle = self.ui, self.ui.models[0]
        e, t, target, values = read
        method = values["method"]
        self.result.content = f"attributing episode {e} frame {t} ({method})…"
        job.progress(0, 1, f"{method} on frame {t}")  # attribute_frames reports no progress: one step
        started = time.perf_counter()
        out = attribute_frames(
            handle.model,
            handle.frames,
            e,
            [t],
            target,
            method,
            ig_steps=values["ig_steps"],
            sanity=values["sanity"],
            seed=handle.spec.seed,
        )
        seconds = time.perf_counter() - started
        job.check()
        row, episode = out["frames"][0], ui.episode(e)
        overlays = {}
        for cam, image in zip(handle.cameras, self.images, strict=True):
            rgb = episode.cameras[cam][t]
            factor = max(1, DISPLAY_SIZE // max(rgb.shape[:2]))  # as the camera panel upscales
            patches = row["cameras"].get(cam)
            shown, bar = camera_overlay(rgb, patches, handle, values["signed"], method, rgb.shape[1] * factor)
            overlays[cam] = shown
            image.label = f"{cam} · {method} · episode {e} frame {t}"
            image.image = np.concatenate([overlay.upscale(shown, factor), bar], 0)
        self.overlays = overlays
        self.tokens.figure = token_strip(row, method)
        part = out["target"]
        dims = ",".join(map(str, part["dims"]))
        lines = [
            f"attribution done: episode {e} frame {t}, {method}, target the {part['reduce']} of steps "
            f"{part['steps'][0]}:{part['steps'][1]}, dims {dims} (normalised actions), {seconds:.1f} s"
        ]
        if method == "ig":  # gradient x input has the same fields, but no completeness to hold
            lines.append(
                f"completeness: attributions sum to {row['attribution_sum']:.4g}, target(input) - "
                f"target(baseline) = {row['target'] - row['baseline_target']:.4g}, error "
                f"{100 * row['completeness_error']:.2f}% ({values['ig_steps']} steps)"
            )
        if "baselines" in out:
            lines.append("baselines: " + "; ".join(f"{k} {v}" for k, v in out["baselines"].items()))
        if "randomisation" in out:
            lines.append(randomisation_sentence(out["randomisation"]))
        self.result.content = "  \n".join(lines)
        self.totals.content = "\n".join(
            ["| part | total attribution |", "|---|---|"]
            + [f"| {name} | {value:.4g} |" for name, value in row["totals"].items()]
        )
        job.progress(1, 1)


def token_strip(row: dict, method: str) -> go.Figure:
    """The frame's instruction tokens with their attribution as bars, and the state's as one more bar."""
    tokens = row["tokens"]
    fig = go.Figure(
        go.Bar(
            x=list(range(len(tokens))), y=row["language"], name="instruction tokens", marker_color="#3182bd"
        )
    )
    ticks = [strip_label(tok) for tok in tokens]
    if row["state"] is not None:
        fig.add_trace(go.Bar(x=[len(tokens)], y=[row["state"]], name="state", marker_color="#e6550d"))
        ticks.append("state")
    fig.update_layout(
        title=f"token strip: {method} attribution per instruction token and the state",
        xaxis={"tickvals": list(range(len(ticks))), "ticktext": ticks, "tickangle": -45},
        yaxis_title="attribution",
        showlegend=False,
        margin={"l": 50, "r": 10, "t": 40, "b": 70},
    )
    return fig


def build(ui) -> AttributionPanel:
    return AttributionPanel(ui)
