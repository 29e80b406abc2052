"""Status line above the cameras: which frame is shown, background progress, the last message."""

from __future__ import annotations

TITLE = "Status"


class StatusPanel:
    def __init__(self, wb):
        gui = wb.server.gui
        names = " vs ".join(m.describe for m in wb.models)
        self.header = gui.add_markdown(f"**GuidedVLA Workbench** · {names}")
        self.frame = gui.add_markdown("loading…")
        self.bar = gui.add_progress_bar(0.0, animated=True)
        self.progress = gui.add_markdown("")
        self.note = gui.add_markdown("")

    def show_frame(self, wb, view) -> None:
        T = wb.episodes[view.episode].length
        self.frame.content = f"episode {view.episode} · frame {view.frame} / {T - 1} shown"

    def show_progress(self, wb) -> None:
        parts = wb.progress()
        done = sum(d for d, _ in parts)
        total = sum(t for _, t in parts) or 1
        self.bar.value = min(100.0, 100.0 * done / total)
        self.bar.animated = done < total
        names = [m.name for m in wb.models]
        self.progress.content = " · ".join(
            f"{n}: {'analysed' if d >= t else f'analysing {d}/{t} frames'}"
            for n, (d, t) in zip(names, parts, strict=True)
        )

    def message(self, text: str) -> None:
        self.note.content = f"⚠ {text}" if text else ""
