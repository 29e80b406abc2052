"""Sweeps: launch a factor-quality sweep (probes.sweep) from the page and follow every sweep cell the session
holds for this checkpoint and dataset (done, running with its rollouts so far, failed, pending), grouped by
sweep (factor-mode and the parameters its results depend on), with one success-vs-quality curve per sweep.

Cells live in the shared session: a launch adds its cells to what is shown, a finished cell is read back, never
rerun, and every client's panel reads the same cells again whenever a cell of this process changes (cells that
another process, e.g. `guidedvla-sweep --session`, writes show up on "Reload cells")."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import plotly.graph_objects as go

from guidedvla.errors import UserError
from workbench import inputs
from workbench.worker import JobCancelledError

TITLE = "Sweeps"

log = logging.getLogger("workbench")

# cell file -> (job id, rollouts done, rollouts in the cell) of the cells this process is rolling out: shared by
# every client's panel (the session's cell files say only "running")
_LIVE: dict[Path, tuple[int, int, int]] = {}
_LIVE_LOCK = threading.Lock()


def parse_levels(text: str) -> tuple[float, ...]:
    """ "0, 0.5, 1" -> (0.0, 0.5, 1.0); anything but numbers in [0, 1] is refused with one sentence."""
    try:
        levels = tuple(float(x) for x in text.replace(";", ",").split(",") if x.strip())
    except ValueError:
        raise UserError(
            f"sweep levels {text!r} must be numbers separated by commas, e.g. 0, 0.5, 1"
        ) from None
    if not levels or any(not 0.0 <= v <= 1.0 for v in levels) or len(levels) > 12:
        raise UserError(f"sweep levels {text!r} must be 1 to 12 numbers in [0, 1]")
    return levels


def sweep_label(sweep: str, params: dict) -> str:
    """The heading of one sweep's cells: its name and the parameters (besides the level) its results depend on.
    Inference cells that differ only in the fine-tuning settings they never use share a heading."""
    n = params.get("episodes")
    parts = [f"**{sweep}**", f"{n} rollout{'s' * (n != 1)} per task", f"condition {params.get('condition')}"]
    if params.get("tasks"):
        parts.append("tasks " + ", ".join(params["tasks"]))
    if params.get("probe_episodes"):
        parts.append(f"quality on {params['probe_episodes']} episodes")
    if params.get("mode") == "finetune":
        parts.append(f"{params.get('finetune_steps')} fine-tuning steps, batch {params.get('batch_size')}")
    parts.append(f"seed {params.get('seed')}")
    return " · ".join(parts)


def cell_row(cell) -> dict | str:
    """A cell as its table row: the result of a done cell, else its status in words."""
    state = cell.state()
    status = state["status"]
    if status == "done":
        return state["result"]
    if status == "failed":
        return f"failed: {state.get('error')}"
    if status == "running":
        with _LIVE_LOCK:
            live = _LIVE.get(cell.path)
        if live is not None:
            return f"running {live[1]}/{live[2]} rollouts"
        return "interrupted (a launch reruns it)" if cell.interrupted else "running"
    return status


class SweepPanel:
    def __init__(self, ui):
        from probes.sweep import FACTORS, dataset_tasks, factor_labels

        gui = ui.gui
        self.ui = ui
        self.factor = gui.add_dropdown("Factor", ("depth", "object", "skill"), initial_value="depth")
        self.mode = gui.add_dropdown("Mode", ("inference", "finetune"), initial_value="inference")
        self.levels = gui.add_text("Levels", "0, 0.5, 1")
        self.episodes = gui.add_slider(
            "Rollouts per task",
            min=1,
            max=20,
            step=1,
            initial_value=2,
            hint="closed-loop rollouts of each task in each cell; a cell rolls out tasks x this many",
        )
        self.total = gui.add_markdown("")
        self.launch = gui.add_button("Launch sweep")
        self.reload = gui.add_button(
            "Reload cells", hint="read the session's cells again (another process's too)"
        )
        self.cells = gui.add_markdown("")
        self.plot = gui.add_plotly(go.Figure(layout={"title": "success vs factor quality"}), aspect=1.4)
        self.controls = inputs.Controls(
            factor=self.factor, mode=self.mode, levels=self.levels, episodes=self.episodes
        )
        self.launch.on_click(
            lambda _: inputs.submit_checked(
                ui, lambda c: f"sweep {c.name} levels {list(c.levels)}", self.config, self._run
            )
        )
        self.reload.on_click(lambda _: self.refresh())
        self.episodes.on_update(lambda _: self._show_total())
        self.factor.on_update(lambda _: self._show_total())
        # per factor, the sentence naming the column its quality needs and the dataset lacks (None: has it)
        self.lacking = {f: factor_labels(f, ui.source.dataset) for f in FACTORS}
        self.evaluate_fn = None  # probes' closed-loop rollout by default; tests put a stand-in here
        try:
            self.tasks: tuple[str, ...] | str = dataset_tasks(ui.source.root)
        except UserError as err:
            self.tasks = str(err)  # told in place of the total; a launch fails its cells with the same words
        self.checkpoint_id = ui.session.checkpoint_id(ui.models[0].path)
        self.rows: dict[str, dict[float, dict | str]] = {}  # sweep heading -> level -> row (`cell_row`)
        self._lock = threading.Lock()
        self._show_total()
        self.refresh()

    def config(self):
        """The sweep the page asks for, every value checked against what the controls offer (UserError)."""
        from probes.sweep import SweepConfig

        values = self.controls.values()
        if self.lacking[values["factor"]]:
            raise UserError(self.lacking[values["factor"]])
        return SweepConfig(
            factor=values["factor"],
            levels=parse_levels(values["levels"]),
            mode=values["mode"],
            episodes=values["episodes"],
        )

    def _show_total(self) -> None:
        """How many rollouts one cell makes: the rollouts per task times the dataset's tasks."""
        try:
            per_task, factor = self.controls.value("episodes"), self.controls.value("factor")
        except UserError:
            return  # a value the page could not offer: the launch refuses it and says so
        if self.lacking[factor]:
            self.total.content = self.lacking[factor]
            return
        if isinstance(self.tasks, str):
            self.total.content = self.tasks
            return
        n = len(self.tasks)
        self.total.content = (
            f"each cell: {per_task} rollouts per task × {n} task{'s' * (n != 1)} "
            f"({', '.join(self.tasks)}) = **{per_task * n} rollouts**"
        )

    def refresh(self) -> None:
        """Read this checkpoint's and dataset's sweep cells from the session and show them (under the panel's
        lock: of two refreshes at once, the later read is the one shown)."""
        with self._lock:
            rows: dict[str, dict[float, dict | str]] = {}
            for cell in self.ui.session.cells():
                params = cell.params
                if (
                    "level" not in params
                    or params.get("checkpoint") != self.checkpoint_id
                    or params.get("dataset") != self.ui.wb.dataset_id
                ):
                    continue
                group = rows.setdefault(sweep_label(cell.sweep, params), {})
                row, level = cell_row(cell), float(params["level"])
                # of two cells under one heading at one level, the done one is shown
                if level not in group or isinstance(row, dict):
                    group[level] = row
            self.rows = {label: dict(sorted(group.items())) for label, group in sorted(rows.items())}
            self._show()

    def _refresh_all(self) -> None:
        """Every client's sweep panel reads the cells again (they share the session)."""
        for ui in self.ui.wb.views():
            panel = ui.panels.get("sweep")
            try:
                if panel is not None:
                    panel.refresh()
            except Exception:  # one page that cannot redraw must not stop the sweep
                log.error("the sweep panel of a client could not redraw", exc_info=True)

    def _run(self, job, config) -> None:
        from probes.sweep import cell_params, run_cell

        ui, session = self.ui, self.ui.session
        checkpoint, data = str(ui.models[0].path), str(ui.source.root)
        cells = [
            session.cell(config.name, cell_params(session, checkpoint, data, config, v))
            for v in config.levels
        ]
        self._refresh_all()  # the launched cells, written pending, join the table on every page
        n = len(cells)
        for i, (level, cell) in enumerate(zip(config.levels, cells, strict=True)):
            job.progress(i, n, f"level {level:g}")

            def progress(done: int, total: int, i=i, level=level, cell=cell) -> None:
                with _LIVE_LOCK:
                    _LIVE[cell.path] = (job.id, done, total)
                self._refresh_all()
                job.progress(i, n, f"level {level:g}: {done}/{total} rollouts")  # raises once cancelled

            try:
                run_cell(
                    str(session.root),
                    checkpoint,
                    data,
                    config,
                    level,
                    evaluate_fn=self.evaluate_fn,
                    progress=progress,
                )
            except (UserError, JobCancelledError):
                raise
            except Exception as err:  # the cell is recorded failed and shown so; the next level runs
                ui.notify(f"sweep {config.name} level {level:g} failed: {type(err).__name__}: {err}")
            finally:
                with _LIVE_LOCK:
                    if _LIVE.get(cell.path, (None,))[0] == job.id:
                        del _LIVE[cell.path]
                self._refresh_all()
        not_done = [
            f"{level:g} ({c.state()['status']})"
            for level, c in zip(config.levels, cells, strict=True)
            if c.state()["status"] != "done"
        ]
        if not_done:  # e.g. a cell another job or process runs, or one that failed: the job says so
            raise UserError(f"sweep {config.name}: levels {', '.join(not_done)} are not done; see the table")
        job.progress(n, n)

    def _show(self) -> None:
        if not self.rows:
            self.cells.content = "no sweep cells of this checkpoint and dataset in the session yet"
        else:
            table = []
            for label, group in self.rows.items():
                table += [label, "", "| level | status | quality | success |", "|---|---|---|---|"]
                for level, row in group.items():
                    if isinstance(row, dict):
                        q, s = row["quality"]["value"], row["success"]
                        table.append(
                            f"| {level:g} | done | {q:.3f} ({row['quality']['metric']}) "
                            f"| {s:.2f} ({row['successes']}/{row['episodes']}) |"
                        )
                    else:
                        table.append(f"| {level:g} | {row} | | |")
                table.append("")
            self.cells.content = "\n".join(table)
        fig = go.Figure()
        for label, group in self.rows.items():
            done = [(level, row) for level, row in group.items() if isinstance(row, dict)]
            if not done:
                continue
            ys = [row["success"] for _, row in done]
            fig.add_trace(
                go.Scatter(
                    x=[row["quality"]["value"] for _, row in done],
                    y=ys,
                    name=label.replace("**", ""),
                    mode="lines+markers+text",
                    text=[f"{level:g}" for level, _ in done],
                    textposition="top center",
                    error_y={
                        "type": "data",
                        "symmetric": False,
                        "array": [row["ci"][1] - y for (_, row), y in zip(done, ys, strict=True)],
                        "arrayminus": [y - row["ci"][0] for (_, row), y in zip(done, ys, strict=True)],
                    },
                )
            )
        fig.update_layout(
            title="success vs measured factor quality, per sweep",
            xaxis_title="measured factor quality (each sweep's metric)",
            yaxis_title="closed-loop success",
            yaxis_range=[0, 1.05],
            legend={"orientation": "h", "y": -0.25},
            margin={"l": 50, "r": 10, "t": 40, "b": 40},
        )
        self.plot.figure = fig


def build(ui) -> SweepPanel:
    return SweepPanel(ui)
