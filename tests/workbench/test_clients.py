"""Several clients, honest status and the long-job queue, on a real viser server with real websocket clients (what
a browser tab is to the server), a real dataset and real checkpoints."""

import threading
import time

import pytest

from guidedvla.errors import UserError
from sessions import Session
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from tests.workbench.pages import Page
from workbench import analysis
from workbench.panels.status import analysis_text
from workbench.source import DatasetSource
from workbench.state import Workbench
from workbench.worker import JobQueue

LENGTH = 6


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("clients")
    data = synthetic_dataset(root / "data", episodes=3, length=LENGTH)
    guided, pi0 = checkpoints(root / "ckpt")
    return data, guided, pi0, root


def open_workbench(inputs, session_dir) -> Workbench:
    data, guided, pi0, _ = inputs
    return builders.open_workbench(data, [guided, pi0], session_dir)


def test_each_client_has_its_own_view_and_the_page_counts_them(inputs, tmp_path):
    wb = open_workbench(inputs, tmp_path / "session")
    pages = []
    try:
        pages = [Page(wb.server.get_port()) for _ in range(2)]
        assert wait_for(lambda: len(wb.views()) == 2)
        one, two = sorted(wb.views(), key=lambda ui: id(ui.target))
        assert wait_for(lambda: all("shown" in ui.panels["status"].frame.content for ui in (one, two)))
        assert one.target is not two.target and one.view is not two.view
        for ui in (one, two):  # the controls live on each client's own GUI, not the server's shared one
            assert ui.panels["replay"].frame._impl.gui_api is ui.target.gui is not wb.server.gui
        assert wait_for(lambda: "2 clients connected" in one.panels["status"].clients.content)
        page_of = {one: pages[0], two: pages[1]}
        if one.target.client_id > two.target.client_id:
            page_of = {one: pages[1], two: pages[0]}
        # the first page moves its own frame slider and head group: only its view follows
        page_of[one].set(one.panels["replay"].frame, 4)
        page_of[one].set(one.panels["heads"].group, "depth")
        assert wait_for(lambda: (one.view.frame, one.view.group) == (4, "depth"))
        assert (two.view.frame, two.view.group) == (0, "object")
        assert "frame 0 / " in two.panels["status"].frame.content
        assert wait_for(lambda: "frame 4 / " in one.panels["status"].frame.content)
        # an episode chosen on the second page: the first stays where it was
        labels = two.panels["replay"].episode.options
        page_of[two].set(two.panels["replay"].episode, labels[2])
        assert wait_for(lambda: two.view.episode == 2)
        assert (one.view.episode, one.view.frame) == (0, 4)
        # the second page's episode is analysed although the first page looks elsewhere
        assert wait_for(lambda: wb.record_complete(0, 2), 120)
        page_of[two].close()
        assert wait_for(lambda: len(wb.views()) == 1)
        assert wait_for(lambda: "1 client connected" in one.panels["status"].clients.content)
    finally:
        for page in pages:
            if not page.closed.is_set():
                page.close()
        wb.close()
        wb.server.stop()


def test_the_status_says_queued_or_analysing_until_the_overlays_exist(inputs, tmp_path):
    wb = open_workbench(inputs, tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        assert wb.wait_idle(120)
        gate = threading.Event()
        wb.worker.submit("hold", lambda ticket: gate.wait(30))  # the worker is busy: episode 1 waits
        assert wait_for(lambda: wb.worker.busy("hold") and not wb.worker._pending)
        ui.select_episode(1)
        status = ui.panels["status"]
        assert "queued (no overlays yet)" in status.progress.content
        assert "analysed" not in status.progress.content
        assert status.frame.content.endswith("no overlay yet (frame not analysed)")
        gate.set()
        assert wait_for(lambda: wb.record_complete(0, 1) and wb.record_complete(1, 1), 120)
        assert wait_for(lambda: "guided: analysed (6 frames with overlays)" in status.progress.content)
        ui.render()
        assert status.frame.content.endswith("overlay: object heads")
    finally:
        wb.close()
        wb.server.stop()


def test_a_failed_analysis_says_why_and_retry_runs_it_again(inputs, tmp_path, monkeypatch):
    from probes import extract

    real, calls = extract.extract_episode, []

    def failing_once(*args, **kwargs):
        calls.append(args[2])
        if len(calls) == 1:
            raise UserError("the episode's parquet file is truncated; re-collect it")
        return real(*args, **kwargs)

    monkeypatch.setattr(extract, "extract_episode", failing_once)
    wb = open_workbench(inputs, tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        assert wb.worker.wait_idle(120)
        status = ui.panels["status"]
        text = status.progress.content
        assert "guided: analysis failed: the episode's parquet file is truncated; re-collect it" in text
        assert status.retry.visible
        wb.retry(0)
        assert wait_for(lambda: wb.record_complete(0, 0), 120)
        assert wait_for(lambda: not status.retry.visible and "guided: analysed" in status.progress.content)
    finally:
        wb.close()
        wb.server.stop()


def test_analysis_text_never_claims_overlays_it_does_not_have():
    assert analysis_text("m", "analysing", 0, 10, "") == "m: analysing 0/10 frames (no overlays yet)"
    assert analysis_text("m", "analysing", 3, 10, "") == "m: analysing 3/10 frames (overlays on frames 0-2)"
    assert "analysed" not in analysis_text("m", "queued", 0, 10, "")
    assert "Retry" in analysis_text("m", "stopped", 4, 10, "")


def test_long_jobs_run_beside_each_other_report_progress_and_cancel():
    changes, started = [], threading.Event()
    queue = JobQueue(on_change=lambda job: changes.append((job.id, job.state, job.done)), max_running=2)

    def long(job):
        started.set()
        for i in range(1000):
            job.progress(i, 1000, "rollouts")
            time.sleep(0.01)

    sweep = queue.submit("sweep", long)
    assert started.wait(5)
    export = queue.submit("export", lambda job: job.progress(1, 1))  # does not wait for the sweep
    assert wait_for(lambda: export.state == "done", 5) and sweep.state == "running"
    assert wait_for(lambda: sweep.done > 0) and "running" in sweep.describe() and "/1000" in sweep.describe()
    assert queue.cancel(sweep.id)
    assert wait_for(lambda: sweep.state == "cancelled", 5) and sweep.done < 999
    assert not queue.cancel(sweep.id)  # finished: nothing to cancel
    failed = queue.submit("bad", lambda job: (_ for _ in ()).throw(UserError("levels must be numbers")))
    assert wait_for(lambda: failed.state == "failed") and failed.describe().endswith("levels must be numbers")
    assert (sweep.id, "running", 0) in changes and (sweep.id, "cancelled", sweep.done) in changes
    queue.stop()


def test_a_third_job_waits_for_a_free_slot_and_a_keyed_job_replaces_its_predecessor():
    gate = threading.Event()
    queue = JobQueue(max_running=2)
    first = queue.submit("a", lambda job: (gate.wait(10), job.check()), key="x", owner="me")
    second = queue.submit("b", lambda job: gate.wait(10))
    third = queue.submit("c", lambda job: None)
    assert wait_for(lambda: second.state == "running") and third.state == "queued"
    again = queue.submit("a again", lambda job: None, key="x", owner="me")  # the same client's next click
    assert first.stale  # told to stop; it ends at its next check
    gate.set()
    assert queue.wait_idle(10)
    assert [j.state for j in (second, third, again)] == ["done"] * 3 and first.state == "cancelled"
    # a cancelled job that finished its work without checking is done, not "cancelled"
    unchecked = queue.submit("grid", lambda job: time.sleep(0.3))
    assert wait_for(lambda: unchecked.state == "running") and queue.cancel(unchecked.id)
    assert queue.wait_idle(10) and unchecked.state == "done"
    queue.stop()


def test_leaving_an_episode_and_coming_back_finishes_its_analysis(inputs, tmp_path, monkeypatch):
    from probes import extract

    real, inside, gate = extract.extract_episode, threading.Event(), threading.Event()

    def held(*args, on_batch=None, **kwargs):  # the first analysis of episode 1 pauses after its first batch
        def pause(done, total, partial):
            keep = on_batch(done, total, partial)
            if args[2] == 1 and not gate.is_set():
                inside.set()
                gate.wait(30)
            return keep

        return real(*args, on_batch=pause, **kwargs)

    monkeypatch.setattr(extract, "extract_episode", held)
    long = synthetic_dataset(tmp_path / "long", episodes=3, length=40)  # several batches per episode
    wb = open_workbench((long, *inputs[1:]), tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        assert wb.wait_idle(120)
        ui.select_episode(1)
        assert inside.wait(60) and wb.analysis_state(0, 1)[0] == "analysing"
        ui.select_episode(2)  # leaves it mid-analysis: stopped at once
        assert wb.analysis_state(0, 1)[0] == "stopped"
        ui.select_episode(1)  # and comes back before the stopped job noticed: queued again
        assert wb.analysis_state(0, 1)[0] == "queued"
        gate.set()
        assert wait_for(lambda: wb.record_complete(0, 1) and wb.record_complete(1, 1), 120)
        assert wb.analysis_state(0, 1)[0] == "analysed"
    finally:
        gate.set()
        wb.close()
        wb.server.stop()


def test_one_pages_failing_panel_does_not_fail_the_shared_analysis(inputs, tmp_path):
    wb = open_workbench(inputs, tmp_path / "session")
    ui = wb.attach(wb.server)
    try:

        def broken(ui):
            raise RuntimeError("a panel bug")

        ui.frame_listeners.append(broken)
        ui.record_listeners.append(lambda ui, m: broken(ui))
        assert wb.wait_idle(120)
        ui.select_episode(2)
        assert wait_for(lambda: wb.record_complete(0, 2) and wb.record_complete(1, 2), 120)
        assert wb.analysis_state(0, 2)[0] == "analysed"
    finally:
        wb.close()
        wb.server.stop()


def test_a_client_that_leaves_while_its_page_is_built_leaves_no_threads(inputs, tmp_path):
    wb = open_workbench(inputs, tmp_path / "session")
    try:
        assert wb.wait_idle(120)
        before = {t.name for t in threading.enumerate()}
        for _ in range(3):
            Page(wb.server.get_port()).close()  # connects and leaves at once, often before its page is built
        assert wait_for(lambda: not wb.clients, 30)
        time.sleep(1.0)
        assert wait_for(lambda: not wb.clients)
        playback = [
            t for t in threading.enumerate() if t.name == "workbench-playback" and t.name not in before
        ]
        assert wait_for(
            lambda: not [t for t in threading.enumerate() if t.name == "workbench-playback"], 10
        ), playback
    finally:
        wb.close()
        wb.server.stop()


def test_text_a_page_sent_is_shown_as_text_never_as_markup(inputs, tmp_path):
    import html

    wb = open_workbench(inputs, tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        evil = "<img src=x onerror=alert(1)> | [link](javascript:alert(1))"
        job = ui.submit(evil, lambda job: (_ for _ in ()).throw(UserError(f"bad name {evil}")))
        assert wait_for(lambda: job.finished)
        table, note = ui.panels["jobs"].table.content, ui.panels["status"].note.content
        for shown in (table, note):
            assert "<img" not in shown and "](" not in shown and evil in html.unescape(shown)
        assert table.count("\n") == 2  # header, rule, one row: the | in the title made no cell
    finally:
        wb.close()
        wb.server.stop()


def test_the_first_frames_are_analysed_in_a_batch_of_their_own(inputs, tmp_path):
    import numpy as np

    from probes import extract
    from workbench.state import FIRST_BATCH

    data, guided, _, _ = inputs
    source = DatasetSource(data)
    handle = analysis.load_model(guided, source)
    seen = []
    first = extract.extract_episode(
        handle.model,
        handle.frames,
        0,
        Session.open(tmp_path / "a", create=True),
        handle.spec,
        on_batch=lambda done, total, partial: seen.append(done),
        first_batch=FIRST_BATCH,
    )
    plain = extract.extract_episode(
        handle.model, handle.frames, 0, Session.open(tmp_path / "b", create=True), handle.spec
    )
    assert seen == [FIRST_BATCH, LENGTH]  # the first overlay waits for 2 frames, not a whole batch
    np.testing.assert_allclose(first.actions, plain.actions, rtol=1e-4, atol=1e-5)  # float32 rounding only
    np.testing.assert_allclose(first.attn.astype(np.float32), plain.attn.astype(np.float32), atol=2e-3)
