"""Compare: a second checkpoint side by side on the same frame with the same overlays, and the numbers that
tell them apart (the object heads' mass inside the object mask, per camera, and the distance between their action
chunks)."""

from __future__ import annotations

import numpy as np

from workbench.analysis import frame_object_mass

TITLE = "Compare"


class ComparePanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        can = len(ui.models) > 1
        self.toggle = gui.add_checkbox(
            "Side by side",
            False,
            disabled=not can,
            hint="start with --compare PATH to load a second checkpoint",
        )
        self.numbers = gui.add_markdown(
            "" if can else "one checkpoint loaded; pass --compare PATH for a second"
        )
        self.toggle.on_update(lambda _: ui.update_view(compare=bool(self.toggle.value)))
        ui.frame_listeners.append(self.update)

    def update(self, ui) -> None:
        """The object heads' mass in the mask (the paper's m, `probes.grounding`: mean over the object heads of
        the guided layers, at the view's denoising step), split by camera, and the gap between the chunks."""
        view, t = ui.view, ui.view.frame
        cams = ui.models[0].cameras
        rows = ["| checkpoint | object mass m | " + " | ".join(f"of which on {c}" for c in cams) + " |"]
        rows.append("|---" * (2 + len(cams)) + "|")
        chunks = []
        for m, handle in enumerate(ui.models):
            rec = ui.record(m)
            if rec is None or not ui.analysed(m, view.episode, t):
                rows.append(f"| {handle.name} | analysing… |")
                continue
            by_view = None if "object" in handle.missing else frame_object_mass(rec, handle, t, view.step)
            if "object" in handle.missing:  # no mask to measure m in: said, not shown as 0
                rows.append(f"| {handle.name} | {handle.missing['object']} |")
            elif by_view is None:
                rows.append(f"| {handle.name} | unlabelled frame |")
            else:
                cells = [f"{by_view.sum():.3f}"] + [f"{x:.3f}" for x in by_view]
                rows.append(f"| {handle.name} | " + " | ".join(cells) + " |")
            if rec.actions is not None:
                chunks.append(rec.actions[t])
        text = "\n".join(rows)
        if len(chunks) == 2:
            gap = np.linalg.norm(chunks[0] - chunks[1], axis=-1).mean()
            text += f"\n\naction chunks differ by **{gap:.4f}** per step (dataset action units)"
        self.numbers.content = text


def build(ui) -> ComparePanel:
    return ComparePanel(ui)
