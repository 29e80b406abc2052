"""Skill: the skill head's distribution over time against the labels, with a marker at the frame on screen, and a
linear skill probe run from here."""

from __future__ import annotations

import threading

import numpy as np
import plotly.graph_objects as go

from workbench.analysis import skill_probs
from workbench.source import SKILL_KEY

TITLE = "Skill"


class SkillPanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.plot = gui.add_plotly(go.Figure(), aspect=1.6)
        self._lock = threading.Lock()  # the figure is rebuilt (records, step) and its marker moved (frames)
        self._marked: tuple[int, int] | None = None  # (episode, frame) the marker shows; None: no marker
        no_ids = ui.models[0].missing.get("skill")
        self.needs = f"the linear skill probe needs skill ids: {no_ids}" if no_ids else ""
        self.run = gui.add_button(
            "Run linear skill probe",
            hint=self.needs or "logistic regression on each head group's outputs",
            disabled=bool(no_ids),
        )
        self.result = gui.add_markdown(self.needs)
        self.run.on_click(lambda _: self._launch())
        ui.record_listeners.append(lambda ui, m: self.refresh(ui) if m == 0 else None)
        ui.frame_listeners.append(self.follow_frame)

    def _launch(self) -> None:
        if self.needs:  # a disabled button a crafted page clicks: said again, nothing run
            self.result.content = self.needs
            return
        self.ui.submit("linear skill probe", self._probe, key="skill-probe", result=self.result)

    def class_names(self, ui, k: int) -> list[str]:
        names = ui.source.skill_names
        return list(names[:k]) if len(names) >= k else [f"class {i}" for i in range(k)]

    def on_episode(self, ui) -> None:
        self.refresh(ui)

    def on_view(self, ui, changes: dict) -> None:
        if "step" in changes:
            self.refresh(ui)

    def refresh(self, ui) -> None:
        """The timeline of the view's episode at its denoising step, its marker at the view's frame."""
        with self._lock:
            rec, episode = ui.record(0) if ui.record_complete(0) else None, ui.episode()
            fig = go.Figure()
            e, t, step = ui.view.episode, ui.view.frame, ui.view.step
            self._marked = None
            probs = None if rec is None else skill_probs(rec, step)  # [T, C] at the view's denoising step
            if probs is not None:
                names = self.class_names(ui, probs.shape[1])
                fig.add_trace(
                    go.Heatmap(z=probs.T, y=names, colorscale="Viridis", zmin=0, zmax=1, name="skill head")
                )
                if episode.skill_ids is not None:
                    fig.add_trace(
                        go.Scatter(
                            x=np.arange(episode.length),
                            y=[names[i] if i < len(names) else str(i) for i in episode.skill_ids],
                            mode="lines",
                            line={"color": "white", "width": 2},
                            name="label",
                        )
                    )
                label = "vs label" if episode.skill_ids is not None else f"(no {SKILL_KEY}: no label)"
                fig.update_layout(
                    title=f"skill head p(skill | frame) at denoising step {step} {label}",
                    xaxis_title="frame",
                )
                fig.add_vline(x=t, line={"color": "red", "width": 2})  # the frame on screen: `follow_frame`
                self._marked = (e, t)
            else:
                fig.update_layout(
                    title="no skill head in this checkpoint" if rec is not None else "analysing…"
                )
            fig.update_layout(margin={"l": 60, "r": 10, "t": 40, "b": 30}, showlegend=False)
            self.plot.figure = fig

    def follow_frame(self, ui) -> None:
        """Move the marker to the frame on screen (after each rendered frame): only when the frame changed, and
        by moving the one layout shape and sending the same figure again (plotly's JSON of the figure is viser's
        only update, but the figure is not rebuilt)."""
        with self._lock:
            e, t = ui.view.episode, ui.view.frame
            if self._marked is None or self._marked == (e, t) or self._marked[0] != e:
                return  # no marker, it is right, or another episode (whose figure `on_episode` builds)
            fig = self.plot.figure
            fig.layout.shapes[0].update(x0=t, x1=t)
            self._marked = (e, t)
            self.plot.figure = fig

    def _probe(self, job) -> None:
        """probes.skill.skill_probes over every episode, on the session's records (the report's)."""
        from probes.skill import skill_head, skill_probes

        ui = self.ui

        def progress(done: int, total: int) -> None:
            self.result.content = f"probe: extracting head outputs, episode {done}/{total}…"
            job.progress(done, total, "extracting head outputs")

        records = ui.step_records(0, progress)
        self.result.content = "probe: fitting…"
        job.progress(len(records), len(records), "fitting")
        result = skill_probes(records, ui.models[0].model.guidance)
        head = skill_head(records)
        ui.session.write_result(
            f"workbench/skill_probe_{ui.models[0].name}", {"probes": result, "skill_head": head}
        )
        rows = [
            "| features | logreg acc. | chance | shuffled | linear-KL soft acc. |",
            "|---|---|---|---|---|",
        ]
        for row in result["rows"]:
            lr, kl = row["logreg"], row["linear_kl"]
            rows.append(
                f"| {row['features']} | {lr['accuracy']:.2f} | {lr['chance']:.2f} | {lr['shuffled']:.2f} "
                f"| {kl['soft_accuracy']:.2f} |"
            )
        own = (
            f"skill head top-1 {head['top1']:.2f}, soft accuracy {head['soft_accuracy']:.2f}  \n"
            if head
            else ""
        )
        self.result.content = (
            f"linear skill probe done: {result['frames']} frames, {result['episodes']} episodes "
            f"(held-out episodes)  \n{own}\n" + "\n".join(rows)
        )


def build(ui) -> SkillPanel:
    return SkillPanel(ui)
