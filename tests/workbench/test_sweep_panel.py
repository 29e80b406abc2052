"""The Sweeps panel on a real viser server, real checkpoints, a real dataset and a real session: it shows the
session's cells of its checkpoint and dataset (a launch adds to them), a cell's rollouts as they finish, in its
row and in the job list, a cancel that stops a cell between rollouts, and every page the same cells. Rollouts are
a stand-in (the closed loop is covered by the last test and tests/guidedvla/test_rollout.py)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from probes.sweep import dataset_tasks
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from tests.workbench.pages import Page
from workbench.state import Workbench


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep-panel")
    data = synthetic_dataset(root / "data", episodes=2, length=6)
    guided, _ = checkpoints(root / "ckpt")
    return data, guided, root


@pytest.fixture(scope="module")
def ui(inputs):
    """One page on the server's own handles (as tests/workbench/test_app.py drives the panels). Each test runs its
    sweeps with its own rollouts per task: its own sweep in the shared session."""
    data, guided, root = inputs
    wb = builders.open_workbench(data, [guided], root / "s")
    server = wb.server
    view = wb.attach(server)
    assert view.wait_idle(120)
    yield view
    wb.close()
    server.stop()


def stand_in(rollouts: list, during=None):
    """An evaluate_fn standing in for the closed loop: one "rollout" after another, each reported through
    `progress` as the real one does; `during(done)` runs while rollout `done` runs."""

    def evaluate(model, *, intervene, data, tasks, episodes, progress=None, **_):
        total = episodes * len(tasks or dataset_tasks(data))
        for done in range(1, total + 1):
            rollouts.append((intervene[0].delta, done))
            if during is not None:
                during(done)
            if progress is not None:
                progress(done, total)
        return {"successes": round(total * intervene[0].delta), "episodes": total}

    return evaluate


def launch(ui, levels: str, per_task: int, evaluate) -> None:
    """Set the controls and click "Launch sweep" as the page does; wait for the job."""
    panel = ui.panels["sweep"]
    panel.evaluate_fn = evaluate
    panel.levels.value, panel.episodes.value = levels, per_task
    panel.launch.value = True  # a click: runs the button's handler
    assert ui.wait_idle(120)


def group_of(panel, per_task: int) -> dict:
    (label,) = [label for label in panel.rows if f"· {per_task} rollouts per task ·" in label]
    return panel.rows[label]


def test_a_second_launch_adds_its_cells_to_the_table_and_the_curve(ui):
    panel, rollouts = ui.panels["sweep"], []
    launch(ui, "0, 1", 2, stand_in(rollouts))
    launch(ui, "0.5", 2, stand_in(rollouts))
    cells = group_of(panel, 2)
    assert list(cells) == [0.0, 0.5, 1.0] and all(isinstance(row, dict) for row in cells.values())
    assert [cells[v]["success"] for v in (0.0, 0.5, 1.0)] == [0.0, 0.5, 1.0]
    for level in ("0", "0.5", "1"):
        assert f"| {level} | done |" in panel.cells.content
    (curve,) = [t for t in panel.plot.figure.data if " 2 rollouts per task " in t.name]
    assert list(curve.text) == ["0", "0.5", "1"]
    # a sweep with other parameters is its own group, with its own curve; the first stays as it was
    launch(ui, "0", 7, stand_in(rollouts))
    assert list(group_of(panel, 7)) == [0.0] and list(group_of(panel, 2)) == [0.0, 0.5, 1.0]
    assert {t.name.split(" · ")[1] for t in panel.plot.figure.data} >= {
        "2 rollouts per task",
        "7 rollouts per task",
    }
    assert rollouts.count((1.0, 1)) == 1  # a done cell is read back, never rolled out again


def test_a_cells_rollouts_reach_its_row_and_the_job_list(ui):
    panel, rollouts, seen = ui.panels["sweep"], [], []

    def during(done):
        (job,) = ui.jobs.running()
        seen.append((done, job.describe(), panel.cells.content, ui.panels["jobs"].table.content))

    launch(ui, "0.5", 4, stand_in(rollouts, during))
    assert [d for d, *_ in seen] == [1, 2, 3, 4]
    done, job, row, jobs_tab = seen[2]  # while the third rollout runs, two are done
    assert "level 0.5: 2/4 rollouts" in job and "level 0.5: 2/4 rollouts" in jobs_tab
    assert "| 0.5 | running 2/4 rollouts |" in row
    assert isinstance(group_of(panel, 4)[0.5], dict) and "| 0.5 | done |" in panel.cells.content
    assert "running" not in panel.cells.content  # nothing left shown as running


def test_cancelling_mid_cell_stops_before_the_remaining_rollouts_and_the_cell_is_not_done(ui):
    panel, rollouts, jobs = ui.panels["sweep"], [], ui.panels["jobs"]

    def cancel_at_two(done):
        if done == 2:  # the user cancels from the Jobs tab while the second rollout runs
            (job,) = ui.jobs.running()
            jobs.pick.value = str(job.id)
            jobs.cancel.value = True

    launch(ui, "0.25, 0.75", 3, stand_in(rollouts, cancel_at_two))
    assert rollouts == [(0.25, 1), (0.25, 2)]  # the third rollout and the second cell never ran
    assert ui.jobs.jobs()[-1].state == "cancelled"
    cells = {c.params["level"]: c.state() for c in ui.session.cells() if c.params["episodes"] == 3}
    assert cells[0.25]["status"] == "failed" and cells[0.25]["error"] == "cancelled"
    assert cells[0.75]["status"] == "pending"
    assert group_of(panel, 3) == {0.25: "failed: cancelled", 0.75: "pending"}
    launch(ui, "0.25, 0.75", 3, stand_in(rollouts))  # launched again, the cancelled cell runs anew
    assert ui.session.cell(*_key(ui, 0.25, 3)).state()["attempts"] == 2
    assert all(isinstance(row, dict) for row in group_of(panel, 3).values())


def _key(ui, level: float, per_task: int):
    from probes.sweep import cell_params

    config = ui.panels["sweep"].config()
    assert config.episodes == per_task
    params = cell_params(ui.session, str(ui.models[0].path), str(ui.source.root), config, level)
    return config.name, params


@contextlib.contextmanager
def another_page(wb: Workbench):
    """A second browser client: a websocket that stays open (as a page does) until the block ends; yields its
    `ClientView` once its page is built."""
    before = set(wb.views())
    page = Page(wb.server.get_port())
    try:
        assert wait_for(lambda: set(wb.views()) - before, 30), "the second page was not built"
        (view,) = set(wb.views()) - before
        yield view
    finally:
        page.close()


def test_a_second_page_shows_the_same_cells_and_follows_their_changes(ui):
    panel, rollouts, seen = ui.panels["sweep"], [], []
    launch(ui, "0.2", 5, stand_in(rollouts))
    with another_page(ui.wb) as other:
        theirs = other.panels["sweep"]
        assert theirs.rows == panel.rows and theirs.cells.content == panel.cells.content  # read when built
        assert 0.2 in group_of(theirs, 5)
        launch(ui, "0.4", 5, stand_in(rollouts, lambda done: seen.append(theirs.cells.content)))
        assert "| 0.4 | running 1/5 rollouts |" in seen[1]  # the other page follows the cell as it runs
        assert list(group_of(theirs, 5)) == [0.2, 0.4] and theirs.rows == panel.rows
        assert len(theirs.plot.figure.data) == len(panel.plot.figure.data)


def test_cells_another_process_wrote_show_on_reload(ui):
    from probes.sweep import SweepConfig, run_cell

    panel = ui.panels["sweep"]
    config = SweepConfig("depth", (0.6,), mode="inference", episodes=9)
    # as `guidedvla-sweep --session` would: into the same session, not through the panel
    run_cell(
        str(ui.session.root),
        str(ui.models[0].path),
        str(ui.source.root),
        config,
        0.6,
        evaluate_fn=stand_in([]),
    )
    assert not any(" 9 rollouts per task " in label for label in panel.rows)
    panel.reload.value = True  # a click
    assert list(group_of(panel, 9)) == [0.6] and "| 0.6 | done |" in panel.cells.content


def test_the_rollouts_slider_says_per_task_and_the_panel_shows_a_cells_total(ui):
    panel = ui.panels["sweep"]
    assert panel.episodes.label == "Rollouts per task" and "each task" in panel.episodes.hint
    assert panel.tasks == ("push",)  # the dataset's suite tasks
    panel.episodes.value = 6
    assert "6 rollouts per task × 1 task (push) = **6 rollouts**" in panel.total.content
    panel.episodes.value = 1_000_000  # a value the page cannot offer is not shown as a total
    assert "1000000" not in panel.total.content
    panel.episodes.value = 2


def test_a_closed_loop_evaluation_reports_each_episode_and_stops_when_its_callback_raises():
    from guidedvla.processor import Processor
    from guidedvla.rollout import RandomChunkPolicy, evaluate
    from guidedvla.sim.tasks import TASKS
    from guidedvla.tokenizer import WordTokenizer

    stats = {k: {"mean": np.zeros(4), "std": np.ones(4)} for k in ("observation.state", "action")}
    processor = Processor.from_stats(
        stats, WordTokenizer.from_texts([text for t in TASKS.values() for text in t.instructions])
    )
    reported = []

    class StopError(Exception):
        pass

    def on_episode(done, total):
        reported.append((done, total))
        if done == 2:
            raise StopError  # as a cancelled job's progress does

    policy = RandomChunkPolicy().eval()
    with pytest.raises(StopError):
        evaluate(
            policy,
            processor,
            ["button-press-topdown"],
            episodes=5,
            workers=1,
            max_steps=2,
            progress=False,
            on_episode=on_episode,
        )
    assert reported == [(1, 5), (2, 5)]  # the three episodes left never started
