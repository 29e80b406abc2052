"""The workbench on a plain LeRobot dataset (cameras, state, action, task; no object masks, skill ids, depth or
suite vocabulary), driven through every tab by a browserless page (tests/workbench/pages.py) on a real server with
real checkpoints: everything that needs no label works, what needs one says which column is missing, and nothing
fails or logs an error on the way."""

from __future__ import annotations

import contextlib
import html
import logging

import numpy as np
import pytest

from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from tests.workbench.pages import Page

NO_MASKS = "no object masks in this dataset (observation.object_mask.front, observation.object_mask.wrist)"
NO_SKILL = "no skill ids in this dataset (observation.skill_id)"
NO_DEPTH = "no depth in this dataset (observation.depth)"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("unlabelled")
    data = synthetic_dataset(root / "data", episodes=2, length=6, annotations=False)
    guided, pi0 = checkpoints(root / "ckpt")
    return data, guided, pi0


class Heard(logging.Handler):
    """Every record the workbench logs at warning level or above (notes, failed jobs, panel errors)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextlib.contextmanager
def page_on(data, checkpoint_paths, session):
    """A workbench over `data` and one connected page; yields (page, its ClientView, what was logged)."""
    heard, log = Heard(), logging.getLogger("workbench")
    log.addHandler(heard)
    wb = builders.open_workbench(data, checkpoint_paths, session)
    page = Page(wb.server.get_port())
    try:
        assert wait_for(lambda: len(wb.views()) == 1, 30)
        (ui,) = wb.views()
        assert wait_for(lambda: all(wb.record_complete(m, 0) for m in range(len(wb.models))), 120)
        yield page, ui, heard
    finally:
        page.close()
        wb.close()
        wb.server.stop()
        log.removeHandler(heard)


def note(ui) -> str:
    """The status panel's last message as the page shows it (the markdown escapes punctuation)."""
    return html.unescape(ui.panels["status"].note.content)


def click(page: Page, ui, button) -> None:
    page.set(button, True)  # what a page sends for a click


def test_every_tab_without_annotations(inputs, tmp_path):
    data, guided, pi0 = inputs
    with page_on(data, [guided, pi0], tmp_path / "session") as (page, ui, heard):
        handle, panels = ui.models[0], ui.panels
        assert handle.missing == {"object": NO_MASKS, "skill": NO_SKILL, "depth": NO_DEPTH}
        # Replay: the page's frame slider moves its view
        page.set(panels["replay"].frame, 3)
        assert wait_for(lambda: ui.view.frame == 3 and "frame 3 / 5" in panels["status"].frame.content)
        # Heads: every group's overlay is drawn on the front camera (attention needs no mask); no outline
        heads = panels["heads"]
        assert heads.show_mask.disabled and not heads.show_mask.value and NO_MASKS in heads.legend.content
        for group in handle.groups:
            page.set(heads.group, group)
            assert wait_for(lambda g=group: ui.view.group == g)
            assert wait_for(lambda: panels["cameras"].bars[0][0].drawn), group
        page.set(heads.group, "object")
        head = str(handle.heads("object")[0])
        assert wait_for(lambda: ui.view.group == "object" and heads.legend.content.startswith("object heads"))
        page.set(heads.head, head)  # after the group change has reset the head list
        assert wait_for(lambda: ui.view.head == head)
        assert wait_for(lambda: panels["cameras"].bars[0][0].drawn)
        # 3D: no point cloud, said; the action paths are still drawn
        assert panels["scene"].cloud is None and NO_DEPTH in panels["scene"].legend.content
        # Skill: the head's distribution without a label line; the probe says what it needs and runs nothing
        skill = panels["skill"]
        figure = skill.plot.figure
        assert [trace.name for trace in figure.data] == ["skill head"]
        assert "no observation.skill_id" in figure.layout.title.text
        rec = ui.record(0)
        assert np.asarray(figure.data[0].z).shape == (rec.skill_logits.shape[-1], rec.num_frames)
        assert skill.run.disabled and NO_SKILL in skill.result.content
        click(page, ui, skill.run)
        assert wait_for(lambda: ui.wait_idle(1) and NO_SKILL in skill.result.content)
        assert not ui.jobs.jobs()  # nothing was submitted
        # t-SNE of the head outputs: no label needed
        tsne = panels["tsne"]
        click(page, ui, tsne.run)
        assert wait_for(lambda: "points: one per head" in tsne.info.content, 120), tsne.info.content
        # What if: every edit but the clamp runs; the clamp says it needs masks
        whatif = panels["whatif"]
        assert whatif.clamp.disabled and NO_MASKS in whatif.result.content
        for control, value in (
            (whatif.zero, "object"),
            (whatif.delta, 0.5),
            (whatif.control_off, True),
        ):
            page.set(control, value)
            assert wait_for(lambda c=control, v=value: c.value == v)
        click(page, ui, whatif.run)
        assert wait_for(lambda: "mean |Δa| per step" in whatif.result.content, 60), whatif.result.content
        text = whatif.result.content
        assert "ScaleHeads" in text and "MixDepth" in text and "ControlOff" in text
        page.set(whatif.clamp, True)  # a crafted page sets the disabled box: the click is refused, in words
        assert wait_for(lambda: whatif.clamp.value)
        click(page, ui, whatif.run)
        refusal = f"Clamp object mass is disabled (needs object masks: {NO_MASKS}); it cannot be set to True"
        assert wait_for(lambda: refusal in note(ui)), note(ui)
        page.set(whatif.clamp, False)
        # Compare: side by side; the mass-in-mask column names the missing column instead of a number
        compare = panels["compare"]
        page.set(compare.toggle, True)
        assert wait_for(lambda: ui.view.compare)
        assert wait_for(lambda: "action chunks differ by" in compare.numbers.content)
        for name in (m.name for m in ui.models):
            assert f"| {name} | {NO_MASKS} |" in compare.numbers.content
        assert wait_for(lambda: all(bar.drawn for bar in panels["cameras"].bars[0]))
        # Sweeps: each factor names the column it lacks, and a launch is refused with that sentence
        sweep = panels["sweep"]
        for factor, sentence in (("depth", NO_DEPTH), ("object", NO_MASKS), ("skill", NO_SKILL)):
            page.set(sweep.factor, factor)
            assert wait_for(lambda s=sentence: s in sweep.total.content), (factor, sweep.total.content)
            assert sweep.total.content.startswith(f"the {factor} sweep cannot measure")
            click(page, ui, sweep.launch)
            assert wait_for(lambda s=sentence: s in note(ui)), note(ui)
            assert "nothing was run" in note(ui)
        assert not ui.jobs.jobs() or all(not j.title.startswith("sweep") for j in ui.jobs.jobs())
        # Export: the episode's .rrd without masks, depth or skill labels
        export = panels["export"]
        click(page, ui, export.rrd)
        assert wait_for(lambda: "rrd verify: OK" in export.result.content, 120), export.result.content
        assert ui.wait_idle(60)
    failures = [r for r in heard.records if r.levelno >= logging.ERROR or r.exc_info]
    assert not failures, [r.getMessage() for r in failures]
    notes = [r.getMessage() for r in heard.records]
    # what was logged is the refusals the test asked for, each one sentence naming a column
    assert notes and all("nothing was run" in n and "observation." in n for n in notes), notes
