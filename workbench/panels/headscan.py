"""Head scan: knock out each (layer, head) of the action expert, and each head group (`probes.headscan`: zero, the
head's mean over the scanned frames, or the pi0 value of a guided branch) and see how far the action chunk moves:
a layer x head heat map, the head groups and the ranked heads with 95% intervals over frames; then the top k heads
in closed loop on the built-in suite, each paired with the unknocked model on the same scenes and noise.

The scan's cells are cached in the shared session: a second scan of the same frames reads them back. Clicking a
cell of the heat map types "layer:head" into the "Head (layer:head)" field (`inputs.send_click_script`); the server
parses that text as two integers and nothing else."""

from __future__ import annotations

import plotly.graph_objects as go

from guidedvla.errors import UserError
from workbench import inputs

TITLE = "Head scan"
RUN_LABEL = "Run head scan"
CLOSED_LOOP_LABEL = "Closed loop top k"
PICK_LABEL = "Head (layer:head)"
SCOPES = ("this episode", "all episodes")
TOP_ROWS = 10  # heads in the ranked table
FIGURE_TITLE = "head scan"  # the click script hooks the figures whose title holds this


def ci(summary: dict, signed: bool = False, digits: int = 4) -> str:
    """ "0.0123 [0.0101, 0.0150]": a mean with its 95% interval (`probes.headscan.interval`)."""
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    lo, hi = summary["ci95"]
    return f"{f.format(summary['mean'])} [{f.format(lo)}, {f.format(hi)}]"


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' * (n != 1)}"


def suite_problem(ui) -> str | None:
    """Why the primary checkpoint cannot be rolled out on the dataset's tasks (one sentence), or None: the
    dataset must name built-in suite tasks and the processor fit the suite robot."""
    from guidedvla import rollout
    from guidedvla.sim.tasks import resolve_tasks
    from probes.sweep import dataset_tasks

    try:
        resolve_tasks(tasks=list(dataset_tasks(ui.source.root)))
        rollout.check_suite_fit(ui.models[0].processor)
    except UserError as err:
        return str(err)
    return None


class HeadScanPanel:
    def __init__(self, ui):
        from probes.headscan import CLOSED_LOOP_CELLS, MODES

        gui = ui.gui
        self.ui = ui
        handle = ui.models[0]
        branch = bool(handle.model.control_layers)
        self.no_branch = (
            None
            if branch
            else "mode pi0 switches a factor branch off head by head; this checkpoint has none (a plain pi0)"
        )
        self.mode = gui.add_dropdown(
            "Knockout mode",
            MODES if branch else tuple(m for m in MODES if m != "pi0"),
            initial_value="zero",
            hint=self.no_branch
            or "zero: the head outputs 0; mean: its mean over the scanned frames; pi0: the branch head off",
        )
        self.stride = gui.add_slider(
            "Frame stride", min=1, max=50, step=1, initial_value=8, hint="scan every n-th frame"
        )
        self.scope = gui.add_dropdown("Frames", SCOPES, initial_value=SCOPES[0])
        self.run = gui.add_button(
            RUN_LABEL, hint="cells already in the session are read back, not recomputed"
        )
        self.result = gui.add_markdown(self.no_branch or "")
        self.plot = gui.add_plotly(
            go.Figure(layout={"title": f"{FIGURE_TITLE}: press the button"}), aspect=1.4
        )
        self.pick = gui.add_text(PICK_LABEL, "", hint="click a heat-map cell, or type e.g. 2:5")
        self.details = gui.add_markdown("")
        self.tables = gui.add_markdown("")
        self.suite_error = suite_problem(ui)
        self.top_k = gui.add_slider("Top k heads", min=1, max=10, step=1, initial_value=3)
        self.scenes = gui.add_slider(
            "Scenes per task",
            min=1,
            max=20,
            step=1,
            initial_value=2,
            hint="closed-loop scenes of each task, the same for the knocked and the unknocked model",
        )
        self.cells = gui.add_dropdown(
            "Closed-loop knockouts",
            CLOSED_LOOP_CELLS,
            initial_value="top",
            hint="top: the top k heads; groups: each head group over the group layers; both",
        )
        self.closed = gui.add_button(
            CLOSED_LOOP_LABEL,
            disabled=self.suite_error is not None,
            hint=self.suite_error or "the top k heads of the last scan knocked out in closed loop",
        )
        self.closed_result = gui.add_markdown(inputs.plain(self.suite_error or ""))
        self.controls = inputs.Controls(mode=self.mode, stride=self.stride, scope=self.scope)
        self.loop_controls = inputs.Controls(top_k=self.top_k, scenes=self.scenes, cells=self.cells)
        self.scanned: dict | None = None  # the last scan's result (`probes.headscan.scan`)
        self.loop: dict | None = None  # its closed loop (`probes.headscan.closed_loop`)
        self.max_steps: int | None = None  # steps per closed-loop rollout (None: the suite's)
        inputs.send_click_script(ui, FIGURE_TITLE, PICK_LABEL, "__wbHeadScan")
        self.run.on_click(
            lambda _: inputs.submit_checked(
                ui,
                lambda v: f"head scan ({v[1]['mode']}, every {v[1]['stride']} frames)",
                inputs.telling(self._read, self.result),
                self._scan,
                key="headscan",
                result=self.result,
            )
        )
        self.closed.on_click(
            lambda _: inputs.submit_checked(
                ui,
                lambda v: f"closed loop ({v[1]['cells']}, top {v[1]['top_k']})",
                inputs.telling(self._read_loop, self.closed_result),
                self._closed_loop,
                key="headscan-closed-loop",
                result=self.closed_result,
            )
        )
        self.pick.on_update(lambda _: self.show_head(self.pick.value))

    def _read(self) -> tuple[list[int] | None, dict]:
        """(episodes, checked values) at the click: "this episode" is the one on screen then."""
        values = self.controls.values()
        with self.ui.lock:
            e = self.ui.view.episode
        return ([e] if values["scope"] == SCOPES[0] else None), values

    def _scan(self, job, target) -> None:
        from probes.headscan import scan

        ui, handle = self.ui, self.ui.models[0]
        episodes, values = target
        where = f"episode {episodes[0]}" if episodes else "every episode"
        self.result.content = f"head scan of {where} (mode {values['mode']}) running…"

        def progress(done: int, total: int) -> None:  # raises once the job is cancelled: the scan stops
            self.result.content = f"head scan of {where} (mode {values['mode']}): {done}/{total} knockouts…"
            job.progress(done, total, "knockouts (cell x frame)")

        result = scan(
            handle.model,
            handle.frames,
            ui.session,
            episodes=episodes,
            mode=values["mode"],
            stride=values["stride"],
            seed=handle.spec.seed,
            progress=progress,
        )
        job.check()
        self.scanned, self.loop = result, None
        self.show(result)

    def show(self, result: dict) -> None:
        """The heat map, the result line and the group / ranked-head tables of a scan's `result`."""
        timing = result["timing"]
        episodes = ", ".join(map(str, result["episodes"]))
        self.result.content = (
            f"head scan done: mode {result['mode']}, {result['frames']} frames (stride {result['stride']}) of "
            f"episode{'s' * (len(result['episodes']) != 1)} {episodes}: {timing['cells_computed']} cells "
            f"computed, {timing['cells_cached']} read from the session cache, {timing['seconds']:.1f} s  \n"
            f"distances: {result['space']}; intervals: {result['interval']}  \n"
            f"the original chunk's distance to the expert: {ci(result['original']['to_expert'])}"
        )
        self.plot.figure = heatmap(result)
        groups = [
            "| group | layers | heads | to original | to expert change |",
            "|---|---|---|---|---|",
            *(
                f"| {g['group']} | {','.join(map(str, g['layers']))} | {','.join(map(str, g['heads']))} "
                f"| {ci(g['to_original'])} | {ci(g['to_expert_change'], True)} |"
                for g in result["groups"]
            ),
        ]
        heads = [
            "| rank | layer | head | group | to original | to expert change |",
            "|---|---|---|---|---|---|",
            *(
                f"| {i + 1} | {r['layer']} | {r['head']} | {r['group']} | {ci(r['to_original'])} "
                f"| {ci(r['to_expert_change'], True)} |"
                for i, r in enumerate(result["rows"][:TOP_ROWS])
            ),
        ]
        self.tables.content = (
            "**head groups** (knocked out together over the group layers)\n\n" + "\n".join(groups)
            + f"\n\n**top {min(TOP_ROWS, len(result['rows']))} heads** by distance to the original chunk\n\n"
            + "\n".join(heads)
        )  # fmt: skip

    def show_head(self, text: str) -> None:
        """The numbers of the head `text` ("layer:head") names in the last scan, with its closed loop if run."""
        pair = inputs.integer_pair(text, (4, 4))
        if pair is None:
            if (text or "").strip():
                self.details.content = f"{PICK_LABEL} takes two whole numbers, e.g. 2:5"
            return
        result = self.scanned
        if result is None:
            self.details.content = "run the head scan first: its numbers are what a cell shows"
            return
        layer, head = pair
        rank = next(
            (i for i, r in enumerate(result["rows"]) if (r["layer"], r["head"]) == (layer, head)), None
        )
        if rank is None:
            scanned = sorted({r["layer"] for r in result["rows"]})
            self.details.content = (
                f"layer {layer} head {head} is not in this scan (mode {result['mode']} scans layers "
                f"{','.join(map(str, scanned))}, heads 0..{len(result['head_groups']) - 1})"
            )
            return
        r = result["rows"][rank]
        lines = [
            f"**layer {layer} head {head}** ({r['group']} head), rank {rank + 1} of {len(result['rows'])}  ",
            f"to original {ci(r['to_original'])} · to expert {ci(r['to_expert'])} · "
            f"to expert change {ci(r['to_expert_change'], True)}",
        ]
        loop = next(
            (c for c in (self.loop or {}).get("rows", []) if (c["layer"], c["head"]) == (layer, head)), None
        )
        if loop is not None:
            lines[-1] += "  "
            lines.append(
                f"closed loop: success {loop['success_knockout']:.2f} knocked out vs {loop['success_original']:.2f}"
                f", difference {ci(loop['difference'], True, 2)}"
            )
        self.details.content = "\n".join(lines)

    def _read_loop(self) -> tuple[dict, dict]:
        """(the scan, checked values) at the click; UserError off the suite or before a scan."""
        if self.suite_error:
            raise UserError(self.suite_error)
        values = self.loop_controls.values()
        if self.scanned is None:
            raise UserError(f"run the head scan first: {CLOSED_LOOP_LABEL} rolls out its knockouts")
        return self.scanned, values

    def _closed_loop(self, job, target) -> None:
        from probes.headscan import closed_loop

        ui, handle = self.ui, self.ui.models[0]
        result, values = target
        k, scenes, which = values["top_k"], values["scenes"], values["cells"]
        self.closed_result.content = f"closed loop ({which}) running…"
        job.progress(0, 1, f"closed loop: {which}")  # closed_loop reports no progress: one step
        loop = closed_loop(
            handle.model,
            handle.frames,
            result,
            session=ui.session,
            episodes=scenes,
            top_k=k,
            cells=which,
            max_steps=self.max_steps,
            workers=1,  # in this process, with the model loaded here (the env workers still batch it)
        )
        job.check()
        if result is self.scanned:
            self.loop = loop
        self.closed_result.content = loop_text(result, loop, scenes)


def loop_text(result: dict, loop: dict, scenes: int) -> str:
    """The closed loop's result line and its table: per knockout (heads, then groups) both success rates, the
    paired difference with its interval, the discordant counts, McNemar's p and the scenes a 10-point difference
    needs."""
    tasks, timing = loop["tasks"], loop["timing"]
    rows = [
        "| knockout | scenes | success original | success knockout | difference | original only "
        "| knockout only | McNemar p | scenes for ±10 points |",
        "|---" * 9 + "|",
    ]
    named = [(f"layer {r['layer']} head {r['head']} ({r['group']})", r) for r in loop["rows"]]
    named += [(f"{g['group']} heads {','.join(map(str, g['heads']))}", g) for g in loop["groups"]]
    for name, r in named:
        rows.append(
            f"| {name} | {r['scenes']} | {r['success_original']:.2f} | {r['success_knockout']:.2f} "
            f"| {ci(r['difference'], True, 2)} | {r['original_only']} | {r['knockout_only']} "
            f"| {r['mcnemar_p']:.3g} | {r['scenes_needed'] or '–'} |"
        )
    return (
        f"closed loop done: {plural(len(loop['rows']), 'head')} and {plural(len(loop['groups']), 'head group')}"
        f" of the {result['mode']} scan, {plural(scenes, 'scene')} per task × {plural(len(tasks), 'task')} "
        f"({', '.join(tasks)}), knocked out vs original on the same scenes and noise; "
        f"{timing['arms_computed']} arms rolled out, {timing['arms_cached']} read from the session "
        f"({timing['seconds']:.1f} s)  \n{loop['interval']}\n\n" + "\n".join(rows)
    )


def heatmap(result: dict) -> go.Figure:
    """The layer x head heat map of `to_original` (blank where not scanned), hover: layer, head, group, mean
    with its 95% interval, to_expert_change."""
    names = result["head_groups"]
    rows = {(r["layer"], r["head"]): r for r in result["rows"]}
    z = result["matrix"]["to_original"]
    custom = []
    for layer in range(len(z)):
        line = []
        for h in range(len(names)):
            r = rows.get((layer, h))
            lo, hi = r["to_original"]["ci95"] if r else (None, None)
            change = r["to_expert_change"]["mean"] if r else None
            line.append([layer, h, names[h], lo, hi, change])
        custom.append(line)
    fig = go.Figure(
        go.Heatmap(
            z=z,
            x=list(range(len(names))),
            y=list(range(len(z))),
            customdata=custom,
            colorscale="Viridis",
            colorbar={"title": "to original"},
            hoverongaps=False,
            hovertemplate=(
                "layer %{customdata[0]} head %{customdata[1]} (%{customdata[2]})<br>"
                "to original %{z:.4f} [%{customdata[3]:.4f}, %{customdata[4]:.4f}]<br>"
                "to expert change %{customdata[5]:+.4f}<extra></extra>"
            ),
        )
    )
    fig.update_layout(
        title=f"{FIGURE_TITLE} ({result['mode']}): distance to the original chunk (click a cell)",
        xaxis={
            "title": "head",
            "tickvals": list(range(len(names))),
            "ticktext": [f"{h} {g[:3]}" for h, g in enumerate(names)],
        },
        yaxis={"title": "expert layer", "dtick": 1},
        margin={"l": 50, "r": 10, "t": 40, "b": 50},
    )
    return fig


def build(ui) -> HeadScanPanel:
    return HeadScanPanel(ui)
