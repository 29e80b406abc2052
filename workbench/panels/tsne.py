"""t-SNE of per-head outputs (one point per head per frame), coloured by head group; clicking a point jumps to
its episode and frame.

A click on a point types "episode:frame" into the "Jump to" field (`inputs.send_click_script`); the server parses
that text as two integers and nothing else."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go

from workbench import inputs

TITLE = "t-SNE"
JUMP_LABEL = "Jump to (episode:frame)"
GROUP_COLOURS = {"object": "#e6550d", "skill": "#3182bd", "depth": "#31a354", "free": "#969696"}
MAX_FRAMES = 400


class TsnePanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.run = gui.add_button("Compute t-SNE of head outputs")
        self.plot = gui.add_plotly(go.Figure(layout={"title": "t-SNE: press the button"}), aspect=1.0)
        self.jump = gui.add_text(JUMP_LABEL, "", hint="click a point, or type e.g. 0:12")
        self.info = gui.add_markdown("")
        inputs.send_click_script(ui, "t-SNE", JUMP_LABEL, "__wbHooked")
        self.run.on_click(
            lambda _: ui.submit("t-SNE of head outputs", self._compute, key="tsne", result=self.info)
        )
        self.jump.on_update(lambda _: self._jump(self.jump.value))

    def _jump(self, text: str) -> None:
        pair = inputs.integer_pair(text)
        if pair is None:
            return
        e, t = pair
        if not 0 <= e < len(self.ui.episodes):
            self.ui.notify(f"episode {e} is out of range 0..{len(self.ui.episodes) - 1}")
            return
        self.ui.go_to(e, min(t, self.ui.episodes[e].length - 1))

    def _compute(self, job) -> None:
        """Head outputs of the guided layers (probes' records), one point per (frame, layer, head), embedded
        with probes.embed.tsne; each point remembers its episode and frame."""
        from probes.embed import tsne
        from probes.grounding import head_groups, probe_layers

        ui = self.ui

        def extracting(done: int, total: int) -> None:
            self.info.content = f"extracting head outputs, episode {done}/{total}…"
            job.progress(done, total, "extracting head outputs")

        records = ui.step_records(0, extracting)
        model = ui.models[0].model
        N = model.config.expert.num_heads
        names = head_groups(model.guidance, N)
        total = sum(r.num_frames for r in records)
        stride = max(1, -(-total // MAX_FRAMES))
        feats, meta = [], []
        for record in records:
            rows = record.rows(probe_layers(model.guidance, record.num_layers))
            for t in range(0, record.num_frames, stride):
                for row in rows:
                    for h in range(N):
                        feats.append(record.head_out[t, row, h])
                        meta.append((record.episode, t, h, names[h]))
        self.info.content = f"t-SNE of {len(feats)} head outputs (every {stride} frames)…"

        def embedding(done: int, total: int) -> None:  # raises once the job is cancelled: openTSNE stops
            self.info.content = f"t-SNE of {len(feats)} head outputs: iteration {done}/{total}…"
            job.progress(done, total, "t-SNE iterations")

        xy = tsne(np.stack(feats), progress=embedding)
        job.check()
        fig = go.Figure()
        for group in dict.fromkeys(m[3] for m in meta):
            rows = [i for i, m in enumerate(meta) if m[3] == group]
            fig.add_trace(
                go.Scattergl(
                    x=xy[rows, 0],
                    y=xy[rows, 1],
                    mode="markers",
                    marker={"size": 5, "color": GROUP_COLOURS.get(group, "#444")},
                    name=f"{group} heads",
                    customdata=[list(meta[i][:3]) for i in rows],
                    hovertemplate="episode %{customdata[0]} frame %{customdata[1]} head %{customdata[2]}",
                )
            )
        fig.update_layout(
            title="t-SNE of head outputs (click a point to jump)", margin={"l": 10, "r": 10, "t": 40}
        )
        self.plot.figure = fig
        self.info.content = (
            f"{len(feats)} points: one per head per guided layer per frame, {len(records)} episodes"
        )


def build(ui) -> TsnePanel:
    return TsnePanel(ui)
