"""Jobs: the long jobs of every client (sweeps, probes, t-SNE, exports) with their state and progress, and cancel.
They run beside the interactive work (scrubbing, overlays, what-if), several at once."""

from __future__ import annotations

from workbench import inputs
from workbench.inputs import plain

TITLE = "Jobs"


class JobsPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.table = gui.add_markdown("no jobs yet")
        self.pick = gui.add_text(
            "Job to cancel (#)", "", hint="the number of a queued or running job, e.g. 3"
        )
        self.cancel = gui.add_button("Cancel job")
        self.result = gui.add_markdown("")
        self.controls = inputs.Controls(pick=self.pick)
        self.cancel.on_click(lambda _: self._cancel(ui))

    def _cancel(self, ui) -> None:
        text = self.controls.read(ui, "pick", "").strip().lstrip("#")
        if not (text.isascii() and text.isdigit() and len(text) < 10) or ui.jobs.get(int(text)) is None:
            self.result.content = (
                f"no job #{plain(text)} in the list; type the number of a queued or running job"
            )
            return
        ok = ui.jobs.cancel(int(text))
        self.result.content = f"cancelling job #{text}" if ok else f"job #{text} has already finished"

    def refresh(self, ui) -> None:
        jobs = ui.jobs.jobs()
        rows = ["| # | job | state |", "|---|---|---|"]
        for job in reversed(jobs):
            rows.append(f"| {job.id} | {plain(job.title)} | {plain(job.describe().split(': ', 1)[1])} |")
        self.table.content = "\n".join(rows) if jobs else "no jobs yet"
        ui.panels["status"].show_jobs(ui)


def build(ui) -> JobsPanel:
    return JobsPanel(ui)
