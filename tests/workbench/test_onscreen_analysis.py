"""The workbench analyses what is on screen first: the frame a page shows, then its neighbours outwards; a scrub
moves the next block (latest wins) and keeps what was analysed; the finished record is bit for bit the one an
in-order extraction stores, and a partial one never reaches the session. Real server, model and dataset."""

import dataclasses
import threading

import numpy as np
import pytest
import torch

from guidedvla.config import preset
from guidedvla.model import Pi0Model
from probes import extract
from sessions import Session
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from workbench import analysis
from workbench.panels.status import analysis_text
from workbench.state import FIRST_BATCH

LENGTH = 40  # blocks [0, 2), [2, 10), [10, 18), [18, 26), [26, 34), [34, 40)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("onscreen")
    data = synthetic_dataset(root / "data", episodes=3, length=LENGTH)
    guided, _ = checkpoints(root / "ckpt")
    return data, guided


def runs_seen(wb, ui, m: int, e: int) -> list:
    """Record (analysed runs, status text) of model m on episode e after each render of the page."""
    seen = []

    def look(ui):
        runs = wb.analysed_ranges(m, e)
        if runs and (not seen or seen[-1][0] != runs):
            seen.append((runs, ui.panels["status"].progress.content))

    ui.frame_listeners.append(look)
    return seen


def assert_same_record(a: extract.EpisodeRecord, b: extract.EpisodeRecord) -> None:
    for field in dataclasses.fields(extract.EpisodeRecord):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=field.name, strict=True)
        else:
            assert x == y, field.name


def test_a_jump_is_analysed_there_first_a_scrub_moves_the_next_block_and_the_record_is_the_in_order_one(
    inputs, tmp_path
):
    data, guided = inputs
    wb = builders.open_workbench(data, [guided], tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        assert wb.wait_idle(120)
        seen = runs_seen(wb, ui, 0, 1)
        scrubbed = threading.Event()

        def scrub_after_first_block(
            ui,
        ):  # the page moves on as soon as the frame it jumped to has its overlay
            if seen and not scrubbed.is_set():
                scrubbed.set()
                ui.set_frame(3)

        ui.frame_listeners.append(scrub_after_first_block)
        ui.go_to(1, 30)
        assert wait_for(lambda: wb.record_complete(0, 1), 120)
        # the block holding frame 30 first, never the episode's start; its status names those frames
        assert seen[0][0] == [(26, 33)]
        assert "analysing 8/40 frames (overlays on frames 26-33)" in seen[0][1]
        # then the block of the frame scrubbed to (not the neighbours of 30), then outwards from frame 3
        assert seen[1][0] == [(2, 9), (26, 33)]
        assert "analysing 16/40 frames (overlays on frames 2-9, 26-33)" in seen[1][1]
        assert seen[2][0] == [(0, 9), (26, 33)]  # outwards from frame 3: 2 frames behind before 7 ahead
        assert wb.analysed(0, 1, 3) and wb.analysis_state(0, 1)[0] == "analysed"
        # complete: bit for bit what an in-order extraction computes, and what the session holds
        handle = wb.models[0]
        in_order = extract.extract_episode(
            handle.model,
            handle.frames,
            1,
            Session.open(tmp_path / "in-order", create=True),
            handle.spec,
            first_batch=FIRST_BATCH,
        )
        assert_same_record(wb.record(0, 1), in_order)
        assert_same_record(
            extract.cached_episode(handle.model, handle.frames, 1, wb.session, handle.spec), in_order
        )
    finally:
        wb.close()
        wb.server.stop()


def test_leaving_mid_analysis_keeps_its_frames_stores_nothing_and_a_return_computes_each_block_once(
    inputs, tmp_path, monkeypatch
):
    data, guided = inputs
    computed, gate, inside = [], threading.Event(), threading.Event()
    real = extract.EpisodeBuffer.compute

    def counted(buffer, i):  # the real computation; the first block of episode 2 waits for the page to leave
        real(buffer, i)
        computed.append((buffer.episode, i))
        if buffer.episode == 2 and not gate.is_set():
            inside.set()
            gate.wait(30)

    monkeypatch.setattr(extract.EpisodeBuffer, "compute", counted)
    wb = builders.open_workbench(data, [guided], tmp_path / "session")
    ui = wb.attach(wb.server)
    try:
        assert wb.wait_idle(120)
        handle = wb.models[0]
        ui.go_to(2, 20)
        assert inside.wait(60)
        ui.select_episode(0)  # leaves it after one block: stopped, its frames kept, nothing in the session
        gate.set()
        assert wait_for(lambda: not wb.worker.busy())
        assert wb.analysis_state(0, 2)[:2] == ("stopped", 8) and wb.analysed(0, 2, 20)
        assert extract.cached_episode(handle.model, handle.frames, 2, wb.session, handle.spec) is None
        ui.go_to(2, 20)
        assert wait_for(lambda: wb.record_complete(0, 2), 120)
        blocks = [i for e, i in computed if e == 2]
        assert sorted(blocks) == list(range(6))  # every block once: the kept one was not computed again
        assert extract.cached_episode(handle.model, handle.frames, 2, wb.session, handle.spec) is not None
    finally:
        gate.set()
        wb.close()
        wb.server.stop()


def test_a_stopped_extraction_stores_nothing_and_resumed_in_any_order_gives_the_in_order_record(
    inputs, tmp_path
):
    data, guided = inputs
    model = extract.load_model(None, guided)
    frames = extract.open_frames(data, model)
    spec, session = extract.ExtractSpec(), Session.open(tmp_path / "s", create=True)
    buffer = extract.EpisodeBuffer(model, frames, 0, spec, FIRST_BATCH)
    stop = lambda done, total, partial: False  # noqa: E731
    assert extract.extract_episode(model, frames, 0, session, spec, on_batch=stop, buffer=buffer) is None
    assert (
        buffer.done.sum() == FIRST_BATCH and extract.cached_episode(model, frames, 0, session, spec) is None
    )
    with pytest.raises(ValueError, match="not computed yet"):
        buffer.result()  # what a store would take: refused while frames are missing
    last_first = lambda b: max(i for i, (lo, _) in enumerate(b.blocks) if not b.done[lo])  # noqa: E731
    backwards = extract.extract_episode(model, frames, 0, session, spec, buffer=buffer, next_block=last_first)
    fresh = Session.open(tmp_path / "in-order", create=True)
    assert_same_record(
        backwards, extract.extract_episode(model, frames, 0, fresh, spec, first_batch=FIRST_BATCH)
    )
    assert_same_record(extract.cached_episode(model, frames, 0, session, spec), backwards)


def test_the_status_names_the_frames_that_have_overlays():
    assert analysis_text("m", "analysing", 5, 120, "", [(148, 152)]) == (
        "m: analysing 5/120 frames (overlays on frames 148-152)"
    )
    text = analysis_text("m", "analysing", 4, 120, "", [(0, 1), (7, 7), (20, 21), (50, 50), (90, 90)])
    assert text == "m: analysing 4/120 frames (overlays on frames 0-1, 7, 20-21 and 2 more runs)"
    assert (
        analysis_text("m", "analysing", 1, 9, "", [(4, 4)]) == "m: analysing 1/9 frames (overlays on frame 4)"
    )
    assert analysis_text("m", "analysing", 3, 10, "") == "m: analysing 3/10 frames (overlays on frames 0-2)"


def test_a_pi0_size_model_is_analysed_one_frame_per_batch(inputs):
    data, guided = inputs
    with torch.device("meta"):  # the pi0 preset's parameters, none allocated
        big = Pi0Model(preset("pi0"))
    small = analysis.load_model(guided, analysis.DatasetSource(data))
    assert analysis.ModelHandle("pi0", small.path, big, small.frames).spec.batch_size == 1
    assert small.spec.batch_size == 8


def test_partial_analyses_of_episodes_no_page_shows_are_bounded(inputs, tmp_path, monkeypatch):
    """However many episodes a page visits, the workbench keeps the partial analyses of the episodes on screen
    and of the KEPT_BUFFERS begun last; an older one is dropped with its "stopped" state (a visit starts afresh)."""
    from workbench import state

    data, guided = inputs
    monkeypatch.setattr(state, "KEPT_BUFFERS", 1)
    wb = builders.open_workbench(data, [guided], tmp_path / "session")
    try:
        ui = wb.attach(wb.server)
        ui.select_episode(2)
        assert wait_for(lambda: wb.record_complete(0, 2) and not wb.worker.busy(), 60)  # nothing running now
        with wb.lock:
            wb._buffers.clear()
            for e in (0, 1, 2):  # begun in this order: 0 oldest
                wb._buffers[(0, e)] = object()
                wb._analysis[(0, e)] = ("stopped", "")
            wb._trim_buffers()
            assert list(wb._buffers) == [(0, 1), (0, 2)]  # 2 is on screen, 1 the latest of the others
            assert (0, 0) not in wb._analysis and wb._analysis[(0, 1)] == ("stopped", "")
            wb._buffers.clear()
    finally:
        wb.close()
        wb.server.stop()
