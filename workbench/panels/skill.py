"""Skill: the skill head's distribution over time against the labels, and a linear skill probe run from here."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go

from workbench.analysis import skill_probs

TITLE = "Skill"


class SkillPanel:
    def __init__(self, wb):
        gui = wb.server.gui
        self.wb = wb
        self.plot = gui.add_plotly(go.Figure(), aspect=1.6)
        self.run = gui.add_button(
            "Run linear skill probe", hint="logistic regression on each head group's outputs"
        )
        self.result = gui.add_markdown("")
        self.run.on_click(lambda _: wb.worker.submit("probe", self._probe))
        wb.record_listeners.append(lambda wb, m: self.refresh(wb) if m == 0 else None)

    def class_names(self, wb, k: int) -> list[str]:
        names = wb.source.skill_names
        return list(names[:k]) if len(names) >= k else [f"class {i}" for i in range(k)]

    def on_episode(self, wb) -> None:
        self.refresh(wb)

    def on_view(self, wb, changes: dict) -> None:
        if "step" in changes:
            self.refresh(wb)

    def refresh(self, wb) -> None:
        rec, episode = wb.record(0), wb.episode()
        fig = go.Figure()
        step = wb.view.step
        probs = None if rec is None else skill_probs(rec, step)  # [T, C] at the view's denoising step
        if probs is not None:
            names = self.class_names(wb, probs.shape[1])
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
            fig.update_layout(
                title=f"skill head p(skill | frame) at denoising step {step} vs label", xaxis_title="frame"
            )
        else:
            fig.update_layout(title="no skill head in this checkpoint" if rec is not None else "analysing…")
        fig.update_layout(margin={"l": 60, "r": 10, "t": 40, "b": 30}, showlegend=False)
        self.plot.figure = fig

    def _probe(self, ticket) -> None:
        """probes.skill.skill_probes over every episode, on the session's records (the report's)."""
        from probes.skill import skill_head, skill_probes

        wb = self.wb
        records = wb.step_records(
            0,
            lambda done, total: setattr(
                self.result, "content", f"probe: extracting head outputs, episode {done}/{total}…"
            ),
        )
        if ticket.stale:
            return
        self.result.content = "probe: fitting…"
        result = skill_probes(records, wb.models[0].model.guidance)
        head = skill_head(records)
        wb.session.write_result(
            f"workbench/skill_probe_{wb.models[0].name}", {"probes": result, "skill_head": head}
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


def build(wb) -> SkillPanel:
    return SkillPanel(wb)
