"""Compare: a second checkpoint side by side on the same frame with the same overlays, and the numbers that
tell them apart (object-head mass inside the object mask per camera, distance between their action chunks)."""

from __future__ import annotations

import numpy as np

from guidedvla.data import annotate
from workbench import measures

TITLE = "Compare"


class ComparePanel:
    def __init__(self, wb):
        gui = wb.server.gui
        self.wb = wb
        can = len(wb.models) > 1
        self.toggle = gui.add_checkbox(
            "Side by side",
            False,
            disabled=not can,
            hint="start with --compare PATH to load a second checkpoint",
        )
        self.numbers = gui.add_markdown(
            "" if can else "one checkpoint loaded; pass --compare PATH for a second"
        )
        self.toggle.on_update(lambda _: wb.update_view(compare=bool(self.toggle.value)))
        wb.frame_listeners.append(self.update)

    def update(self, wb) -> None:
        view, episode = wb.view, wb.episode()
        t = view.frame
        rows = ["| checkpoint | " + " | ".join(f"object mass · {c}" for c in wb.models[0].cameras) + " |"]
        rows.append("|---" * (1 + len(wb.models[0].cameras)) + "|")
        chunks = []
        for m, handle in enumerate(wb.models):
            rec = wb.record(m)
            if rec is None or t >= len(rec["actions"]):
                rows.append(f"| {handle.name} | analysing… |")
                continue
            cells = []
            attn = rec["image_attn"][t, min(view.step, rec["image_attn"].shape[1] - 1)].mean(0)  # [N, V, P]
            heads = list(handle.heads("object"))
            for v, cam in enumerate(handle.cameras):
                mask = episode.masks.get(cam)
                if mask is None:
                    cells.append("–")
                    continue
                coverage = annotate.patch_coverage(mask[t], handle.image_size, handle.patch_size)
                mass = measures.object_mass(attn[heads, v].mean(0), coverage)
                cells.append("unlabelled" if mass is None else f"{mass:.3f}")
            rows.append(f"| {handle.name} | " + " | ".join(cells) + " |")
            chunks.append(rec["actions"][t])
        text = "\n".join(rows)
        if len(chunks) == 2:
            gap = np.linalg.norm(chunks[0] - chunks[1], axis=-1).mean()
            text += f"\n\naction chunks differ by **{gap:.4f}** per step (dataset action units)"
        self.numbers.content = text


def build(wb) -> ComparePanel:
    return ComparePanel(wb)
