"""Sweeps: launch a factor-quality sweep (probes.sweep) from the page, watch its cells complete, and see the
success-vs-quality curve. Cells live in the session, so a finished cell is read back, never rerun."""

from __future__ import annotations

import plotly.graph_objects as go

from guidedvla.errors import UserError
from workbench import inputs

TITLE = "Sweeps"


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


class SweepPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.factor = gui.add_dropdown("Factor", ("depth", "object", "skill"), initial_value="depth")
        self.mode = gui.add_dropdown("Mode", ("inference", "finetune"), initial_value="inference")
        self.levels = gui.add_text("Levels", "0, 0.5, 1")
        self.episodes = gui.add_slider("Rollouts per cell", min=1, max=20, step=1, initial_value=2)
        self.launch = gui.add_button("Launch sweep")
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
        self.evaluate_fn = None  # probes' closed-loop rollout by default; tests put a stand-in here
        self.rows: dict[float, dict | str] = {}

    def config(self):
        """The sweep the page asks for, every value checked against what the controls offer (UserError)."""
        from probes.sweep import SweepConfig

        values = self.controls.values()
        return SweepConfig(
            factor=values["factor"],
            levels=parse_levels(values["levels"]),
            mode=values["mode"],
            episodes=values["episodes"],
        )

    def _run(self, job, config) -> None:
        from probes.sweep import run_cell

        ui = self.ui
        checkpoint, data = str(ui.models[0].path), str(ui.source.root)
        rows = self.rows = {level: "pending" for level in config.levels}
        self._show(config, rows)
        for i, level in enumerate(config.levels):
            job.progress(i, len(config.levels), f"level {level:g}")
            rows[level] = "running"
            self._show(config, rows)
            try:
                state = run_cell(
                    str(ui.session.root), checkpoint, data, config, level, evaluate_fn=self.evaluate_fn
                )
            except UserError:
                raise
            except Exception as err:
                rows[level] = f"failed: {type(err).__name__}: {err}"
            else:
                rows[level] = state.get("result") or f"{state['status']}: {state.get('error')}"
            self._show(config, rows)
        job.progress(len(config.levels), len(config.levels))

    def _show(self, config, rows: dict) -> None:
        table = [
            f"**{config.name}** sweep",
            "",
            "| level | status | quality | success |",
            "|---|---|---|---|",
        ]
        xs, ys, lo, hi, labels = [], [], [], [], []
        for level, row in rows.items():
            if isinstance(row, dict):
                q, s = row["quality"]["value"], row["success"]
                table.append(f"| {level:g} | done | {q:.3f} ({row['quality']['metric']}) | {s:.2f} |")
                xs.append(q)
                ys.append(s)
                lo.append(s - row["ci"][0])
                hi.append(row["ci"][1] - s)
                labels.append(f"{level:g}")
            else:
                table.append(f"| {level:g} | {row} | | |")
        self.cells.content = "\n".join(table)
        fig = go.Figure(
            go.Scatter(
                x=xs,
                y=ys,
                mode="lines+markers+text",
                text=labels,
                textposition="top center",
                error_y={"type": "data", "symmetric": False, "array": hi, "arrayminus": lo},
            )
        )
        fig.update_layout(
            title=f"success vs {config.factor} quality",
            xaxis_title="measured factor quality",
            yaxis_title="closed-loop success",
            yaxis_range=[0, 1.05],
            margin={"l": 50, "r": 10, "t": 40, "b": 40},
        )
        self.plot.figure = fig


def build(ui) -> SweepPanel:
    return SweepPanel(ui)
