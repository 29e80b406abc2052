"""Status above the cameras: who is connected, which frame is shown, what the analysis of this episode is really
doing (queued, analysing with progress, analysed, stopped, failed with its message and a retry), the long jobs
running, and the last message."""

from __future__ import annotations

from workbench.inputs import plain

TITLE = "Status"


def frame_runs(runs: list[tuple[int, int]], most: int = 3) -> str:
    """Runs of frames as the page says them: "frames 0-1, 148-155" (the first `most`, then how many more)."""
    shown = ", ".join(f"{lo}-{hi}" if hi > lo else f"{lo}" for lo, hi in runs[:most])
    more = f" and {len(runs) - most} more runs" if len(runs) > most else ""
    return f"frame{'s' if len(runs) > 1 or runs[0][1] > runs[0][0] else ''} {shown}{more}"


def analysis_text(
    name: str, state: str, done: int, total: int, error: str, runs: list[tuple[int, int]] | None = None
) -> str:
    """One checkpoint's analysis of the episode on screen, as the page says it; `runs`: the (first, last) runs
    of frames analysed (None: the first `done` frames)."""
    runs = runs if runs is not None else [(0, done - 1)] if done else []
    return {
        "analysed": f"{name}: analysed ({total} frames with overlays)",
        "analysing": f"{name}: analysing {done}/{total} frames (overlays on {frame_runs(runs)})"
        if runs
        else f"{name}: analysing 0/{total} frames (no overlays yet)",
        "queued": f"{name}: queued (no overlays yet)",
        "stopped": f"{name}: stopped at {done}/{total} frames (press Retry to finish)",
        "failed": f"{name}: analysis failed: {plain(error)}",
        "not started": f"{name}: not analysed",
    }[state]


class StatusPanel:
    def __init__(self, ui):
        gui = ui.gui
        names = " vs ".join(m.describe for m in ui.models)
        self.header = gui.add_markdown(f"**GuidedVLA Workbench** · {names}")
        self.clients = gui.add_markdown("")
        self.frame = gui.add_markdown("loading…")
        self.bar = gui.add_progress_bar(0.0, animated=True)
        self.progress = gui.add_markdown("")
        self.retry = gui.add_button("Retry analysis", visible=False)
        self.jobs = gui.add_markdown("")
        self.note = gui.add_markdown("")
        self.retry.on_click(lambda _: ui.wb.retry(ui.view.episode))
        self.show_clients(ui)

    def show_clients(self, ui) -> None:
        n = len(ui.wb.clients)
        self.clients.content = f"{n} client{'s' if n != 1 else ''} connected · each has its own view"

    def show_frame(self, ui, view) -> None:
        """The frame on screen and what its images show: the overlay is drawn on a checkpoint's images exactly
        when its record covers the frame (`Renderer.frame_image`); the colour bar under each image says what
        its own overlay holds (e.g. no depth-head attention on the wrist camera)."""
        T = ui.episodes[view.episode].length
        shown = ui.models[: 2 if view.compare else 1]
        missing = [m.name for i, m in enumerate(shown) if not ui.wb.analysed(i, view.episode, view.frame)]
        if not view.show_overlay:
            drawn = "overlay off"
        elif len(missing) == len(shown):
            drawn = "no overlay yet (frame not analysed)"
        else:
            drawn = f"overlay: {view.group} heads" + (f" ({missing[0]}: not analysed yet)" if missing else "")
        self.frame.content = f"episode {view.episode} · frame {view.frame} / {T - 1} shown · {drawn}"

    def show_progress(self, ui) -> None:
        e = ui.view.episode
        states = [ui.wb.analysis_state(m, e) for m in range(len(ui.models))]
        done = sum(d for _, d, _, _ in states)
        total = sum(t for _, _, t, _ in states) or 1
        self.bar.value = min(100.0, 100.0 * done / total)
        self.bar.animated = any(s in ("queued", "analysing") for s, *_ in states)
        self.progress.content = "  \n".join(
            analysis_text(m.name, *s, ui.wb.analysed_ranges(i, e))
            for i, (m, s) in enumerate(zip(ui.models, states, strict=True))
        )
        self.retry.visible = any(s in ("failed", "stopped") for s, *_ in states)

    def show_jobs(self, ui) -> None:
        jobs = ui.jobs.jobs()
        running = [j for j in jobs if j.state == "running"]
        queued = [j for j in jobs if j.state == "queued"]
        if not running and not queued:
            self.jobs.content = ""
            return
        parts = [f"#{j.id} {plain(j.title)}" + (f" {j.done}/{j.total}" if j.total else "") for j in running]
        self.jobs.content = (
            f"jobs: {len(running)} running ({', '.join(parts)})"
            + (f", {len(queued)} queued" if queued else "")
            + " · see the Jobs tab"
        )

    def message(self, text: str) -> None:
        self.note.content = f"⚠ {plain(text)}" if text else ""
