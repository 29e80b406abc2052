"""Export: the current episode to a rerun `.rrd` (verified with `rerun rrd verify`) and a keyframe-grid PNG, both
into the session's recordings/ and figures/ folders."""

from __future__ import annotations

import re
from pathlib import Path

from guidedvla.errors import UserError
from sessions.layout import FIGURES_DIR, RECORDINGS_DIR
from workbench import export, inputs
from workbench.state import resolve_inside

TITLE = "Export"


class ExportPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.name = gui.add_text(
            "Name", "", hint="file name inside the session (default: checkpoint_episodeNNN)"
        )
        self.rrd = gui.add_button("Export episode to .rrd")
        self.grid = gui.add_button(
            "Save keyframe grid PNGs", hint="one per head group, like the paper's figures"
        )
        self.result = gui.add_markdown("")
        self.controls = inputs.Controls(name=self.name)
        self.rrd.on_click(
            lambda _: inputs.submit_checked(
                ui, lambda t: f"export episode {t[0]} to .rrd", self._target, self._rrd, result=self.result
            )
        )
        self.grid.on_click(
            lambda _: inputs.submit_checked(
                ui,
                lambda t: f"keyframe grids of episode {t[0]}",
                self._target,
                self._grid,
                result=self.result,
            )
        )

    def _target(self) -> tuple[int, str]:
        """(episode on screen, export name): the typed name, checked to be a plain file name, or
        checkpoint_episodeNNN."""
        e = self.ui.view.episode
        name = self.controls.values()["name"].strip() or f"{self.ui.models[0].name}_episode{e:03d}"
        if name.startswith(".") or "/" in name or "\\" in name:
            root = self.ui.session.root.resolve()
            raise UserError(
                f"export name {name!r} must be a plain file name (no folders, not starting with a dot); "
                f"the files go into {root / RECORDINGS_DIR} and {root / FIGURES_DIR}"
            )
        return e, name

    @staticmethod
    def _inside(path: Path) -> Path:
        """`path`, a file the session named from the browser's name, refused unless it stays in its folder
        (a symbolic link planted there cannot lead the write elsewhere)."""
        return resolve_inside(path.parent, path.name)

    def _rrd(self, job, target: tuple[int, str]) -> None:
        ui, (e, name) = self.ui, target
        path = self._inside(ui.session.recording_path(name))
        self.result.content = f"exporting episode {e}…"

        def progress(done, total):
            if done % 10 == 0 or done == total:
                self.result.content = f"exporting episode {e}: {done}/{total} frames"
                job.progress(done, total, "frames")
            else:
                job.check()

        export.export_rrd(ui, e, path, progress)
        ok, text = export.verify_rrd(path)
        size = path.stat().st_size / 1e6
        verdict = "rrd verify: OK" if ok else f"rrd verify FAILED: {text}"
        self.result.content = f"wrote {code(path.name)} ({size:.1f} MB) · {verdict}  \nin {code(path.parent)}"

    def _grid(self, job, target: tuple[int, str]) -> None:
        ui, (e, name) = self.ui, target
        groups = [g for g in ui.models[0].groups if g != "all"]
        paths = []
        for i, g in enumerate(groups):
            job.progress(i, len(groups), f"{g} heads")
            paths.append(
                export.keyframe_grid(
                    ui, e, self._inside(ui.session.figure_path(f"{name}_keyframes_{g}")), group=g
                )
            )
        self.result.content = (
            "wrote " + ", ".join(code(p.name) for p in paths) + f"  \nin {code(paths[0].parent)}"
        )


def code(text: str | Path) -> str:
    """`text` (a path or file name) as markdown code that wraps after each "/" to fit the panel (inline code
    would not: a long path ran off its edge); every punctuation mark escaped, so a name is only ever text."""
    escaped = re.sub(r"([!-/:-@[-`{-~])", r"\\\1", str(text))
    return "<code>" + escaped.replace("\\/", "/<wbr>") + "</code>"


def build(ui) -> ExportPanel:
    return ExportPanel(ui)
