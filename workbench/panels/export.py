"""Export: the current episode to a rerun `.rrd` (verified with `rerun rrd verify`) and a keyframe-grid PNG, both
into the session's recordings/ and figures/ folders."""

from __future__ import annotations

from workbench import export
from workbench.state import resolve_inside

TITLE = "Export"


class ExportPanel:
    def __init__(self, wb):
        gui = wb.server.gui
        self.wb = wb
        self.name = gui.add_text(
            "Name", "", hint="file name inside the session (default: checkpoint_episodeNNN)"
        )
        self.rrd = gui.add_button("Export episode to .rrd")
        self.grid = gui.add_button(
            "Save keyframe grid PNGs", hint="one per head group, like the paper's figures"
        )
        self.result = gui.add_markdown("")
        self.rrd.on_click(lambda _: wb.worker.submit("export-rrd", self._rrd))
        self.grid.on_click(lambda _: wb.worker.submit("export-grid", self._grid))

    def _name(self) -> str:
        """The typed name (a plain name: it must stay inside the session folder) or the default."""
        name = self.name.value.strip() or f"{self.wb.models[0].name}_episode{self.wb.view.episode:03d}"
        resolve_inside(self.wb.session.root / "recordings", name)
        return name

    def _rrd(self, ticket) -> None:
        wb, e = self.wb, self.wb.view.episode
        path = wb.session.recording_path(self._name())
        self.result.content = f"exporting episode {e}…"

        def progress(done, total):
            if done % 10 == 0 or done == total:
                self.result.content = f"exporting episode {e}: {done}/{total} frames"

        export.export_rrd(wb, e, path, progress)
        ok, text = export.verify_rrd(path)
        size = path.stat().st_size / 1e6
        verdict = "rrd verify: OK" if ok else f"rrd verify FAILED: {text}"
        self.result.content = f"wrote `{path}` ({size:.1f} MB) · {verdict}"

    def _grid(self, ticket) -> None:
        wb, name = self.wb, self._name()
        groups = [g for g in wb.models[0].groups if g != "all"]
        paths = [
            export.keyframe_grid(
                wb, wb.view.episode, wb.session.figure_path(f"{name}_keyframes_{g}"), group=g
            )
            for g in groups
        ]
        self.result.content = (
            "wrote " + ", ".join(f"`{p.name}`" for p in paths) + f" into `{paths[0].parent}`"
        )


def build(wb) -> ExportPanel:
    return ExportPanel(wb)
