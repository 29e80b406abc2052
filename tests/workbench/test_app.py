"""The workbench without a browser: its command line, its safety rules, the worker, the session cache, what-if
edits and exports, on a real viser server with a real dataset and real checkpoints."""

import asyncio
import math
import socket
import threading
import time

import numpy as np
import pytest
import torch
import viser
from viser import _messages
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from guidedvla.capture import ScaleHeads
from guidedvla.errors import UserError
from tests.e2e import browser, builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from tests.workbench import pages
from workbench import analysis, app, export
from workbench.source import DatasetSource
from workbench.state import resolve_inside
from workbench.worker import Worker

LENGTH = 6


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("wb")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH)
    guided, pi0 = checkpoints(root / "ckpt")
    return data, guided, pi0, root


def open_workbench(inputs, session_dir):
    data, guided, pi0, _ = inputs
    wb = builders.open_workbench(data, [guided, pi0], session_dir)
    return wb.attach(wb.server)  # the panels on the server's own handles: one view, driven without a browser


@pytest.fixture(scope="module")
def workbench(inputs):
    wb = open_workbench(inputs, inputs[3] / "session")
    assert wb.wait_idle(120)
    yield wb
    wb.wb.close()
    wb.server.stop()


def test_binds_loopback_by_default_and_warns_when_exposed(capsys):
    assert app.build_parser().parse_args(["--demo"]).host == "127.0.0.1"
    assert not app.warn_if_exposed("127.0.0.1") and not app.warn_if_exposed("localhost")
    assert app.warn_if_exposed("0.0.0.0")
    assert "reachable from other machines" in capsys.readouterr().err


async def _as_a_page(port: int, messages=(), origin: str | None = None) -> None:
    """Open the app's websocket as a viser client would (Origin `origin`), register as a client with a camera
    message, then send `messages`: what a crafted page, or any script that reaches the port, can do."""
    camera = pages.camera_message()
    heard = asyncio.Event()

    async def drain(ws):  # read everything the server sends, so that it never waits on us
        async for _ in ws:
            heard.set()

    async with connect(
        f"ws://127.0.0.1:{port}", origin=origin, subprotocols=[f"viser-v{viser.__version__}"], max_size=None
    ) as ws:
        reader = asyncio.create_task(drain(ws))
        await asyncio.wait_for(heard.wait(), 10)  # the server talks to us: the connection is really open
        for message in (camera, *messages):
            await ws.send(pages.encode(message))
            await asyncio.sleep(0.2)
        reader.cancel()


def _origin_verdict(port: int, origin: str | None) -> int:
    """101 when a client sending `origin` gets a working websocket, else the HTTP status it was refused with."""
    try:
        asyncio.run(_as_a_page(port, origin=origin))
    except InvalidStatus as err:
        return err.response.status_code
    return 101


def _set(handle, value):
    """The message a page sends when the user (or a script) sets `handle` to `value` (a button: clicks it)."""
    return _messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})


def test_websocket_refuses_other_web_pages_and_accepts_the_apps_own():
    server = app.start_server("127.0.0.1", browser.free_port(), verbose=False)
    port = server.get_port()
    try:
        for foreign in (
            "http://evil.example",
            f"http://127.0.0.1:{port + 1}",
            "null",
            f"https://evil.example:{port}",
        ):
            assert _origin_verdict(port, foreign) == 403, foreign
        for own in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", f"https://127.0.0.1:{port}"):
            assert _origin_verdict(port, own) == 101, own
        assert _origin_verdict(port, None) == 101  # no Origin: not a browser page (browsers always send one)
    finally:
        server.stop()


def test_allow_origin_admits_the_named_page_and_a_malformed_one_fails_up_front(inputs, capsys):
    policy = app.OriginPolicy.for_host("127.0.0.1", ["http://Lab-Proxy.example:8443/"])
    server = app.start_server("127.0.0.1", browser.free_port(), policy, verbose=False)
    try:
        assert _origin_verdict(server.get_port(), "http://lab-proxy.example:8443") == 101
        assert _origin_verdict(server.get_port(), "http://lab-proxy.example:8444") == 403
    finally:
        server.stop()
    data, guided, _, _ = inputs
    for bad in ("lab-proxy.example", "http://x.example/path", "*"):
        assert app.main(["--ckpt", str(guided), "--data", str(data), "--allow-origin", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: --allow-origin ") for line in err)


def test_bound_beyond_loopback_the_machine_name_and_the_arrival_address_are_own_origins():
    policy = app.OriginPolicy.for_host("0.0.0.0")
    here = ("192.168.7.5", 8080)  # the address and port a LAN browser reached
    assert policy.allows([f"http://{socket.gethostname()}:8080"], here)
    assert policy.allows(["http://192.168.7.5:8080"], here)
    assert not policy.allows(["http://192.168.7.6:8080"], here) and not policy.allows(
        ["http://evil.example"], here
    )
    assert not app.OriginPolicy.for_host("127.0.0.1").allows([f"http://{socket.gethostname()}:8080"], here)
    assert not policy.allows(["http://192.168.7.5:8080", "http://192.168.7.5:8080"], here)  # two: refused


def test_bad_input_is_one_sentence_not_a_traceback(inputs, tmp_path, capsys):
    data = inputs[0]
    assert app.main(["--ckpt", str(tmp_path / "missing.safetensors"), "--data", str(data)]) == 2
    pickle = tmp_path / "model.pt"
    pickle.write_bytes(b"\x80\x04not a safetensors file")
    assert app.main(["--ckpt", str(pickle), "--data", str(data)]) == 2
    assert app.main(["--ckpt", str(inputs[1]), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)
    assert (
        "does not exist" in err[0] and "safetensors only" in err[1] and "not a LeRobot dataset" in err[2]
    )


def test_demo_opens_the_shipped_guidedvla_and_pi0_checkpoints_on_the_demo_episodes(inputs, monkeypatch):
    from guidedvla import demo

    data, guided, pi0, _ = inputs
    shipped = {"demo:guidedvla": guided, "demo:pi0": pi0, "demo:data": data}
    monkeypatch.setattr(demo, "resolve", lambda name: shipped[name])
    assert app.resolve_inputs(app.build_parser().parse_args(["--demo"])) == (guided, data, pi0)
    args = app.build_parser().parse_args(["--demo", "--ckpt", str(pi0)])  # an explicit path still wins
    assert app.resolve_inputs(args)[0] == pi0


def test_a_checkpoint_with_a_training_processor_is_read_with_its_own_stats(inputs, tmp_path):
    from guidedvla.checkpoint import load_checkpoint, save_checkpoint
    from guidedvla.processor import Processor
    from guidedvla.tokenizer import WordTokenizer

    data, guided, _, _ = inputs
    model, extras = load_checkpoint(guided)
    stats = {k: {"mean": np.full(4, 0.5), "std": np.full(4, 2.0)} for k in ("observation.state", "action")}
    processor = Processor.from_stats(stats, WordTokenizer.from_json(extras["tokenizer"]))
    save_checkpoint(tmp_path / "trained.safetensors", model, {"processor": processor.to_json()})
    handle = analysis.load_model(tmp_path / "trained.safetensors", DatasetSource(data))
    np.testing.assert_array_equal(handle.processor.action_norm.std, 2.0)
    np.testing.assert_array_equal(handle.frames.action_norm.std, 2.0)  # the records are made with these
    assert handle.cameras == ["front", "wrist"]


def test_names_from_the_browser_never_leave_their_folder(tmp_path):
    assert resolve_inside(tmp_path, "a.rrd") == (tmp_path / "a.rrd").resolve()
    for bad in ("../x", "/etc/passwd", "a/../../b", ""):
        with pytest.raises(UserError):
            resolve_inside(tmp_path, bad)


def test_values_the_page_could_not_offer_are_refused(workbench):
    before = workbench.view.group
    for change in ({"group": "../../etc"}, {"head": "99"}, {"step": 10_000}, {"colormap": "__import__"}):
        workbench.update_view(**change)
    assert workbench.view.group == before and workbench.view.head == "mean" and workbench.view.step == 0
    assert "not one of the values this page offers" in workbench.panels["status"].note.content
    workbench.update_view(group="depth", head="4")
    assert (workbench.view.group, workbench.view.head) == ("depth", "4")
    workbench.update_view(group="object", head="mean")


def test_the_worker_runs_only_the_latest_job_of_a_key():
    ran, gate = [], threading.Event()
    worker = Worker()
    worker.submit("block", lambda t: gate.wait(5))
    for i in range(20):
        worker.submit("frame", lambda t, i=i: ran.append(i))
    gate.set()
    assert worker.wait_idle(10)
    worker.stop()
    assert ran == [19]


def test_a_cancelled_job_stops_and_waiting_ones_are_dropped():
    steps, started = [], threading.Event()

    def long_job(ticket):
        started.set()
        while not ticket.stale:
            time.sleep(0.01)
        steps.append("stopped")

    worker = Worker()
    worker.submit("analyse:0:1", long_job)
    worker.submit("analyse:0:2", lambda t: steps.append("ran"))
    assert started.wait(5)
    worker.cancel(lambda key: key.startswith("analyse:"))
    assert worker.wait_idle(5)
    worker.stop()
    assert steps == ["stopped"]


def test_episode_records_have_the_documented_axes(workbench):
    rec, handle = workbench.record(0, 0), workbench.models[0]
    cfg = handle.model.config
    K, L, N = (
        cfg.num_steps,
        len(handle.layers),
        cfg.expert.num_heads,
    )  # the workbench records the guided layers
    assert rec.attn.shape == (LENGTH, K, L, N, cfg.num_cameras, cfg.tokens_per_view)
    assert rec.depth_attn.shape == (LENGTH, K, L, N, handle.model.guidance.depth_grid**2)
    assert rec.actions.shape == (LENGTH, cfg.action_horizon, 4)  # un-normalised to the dataset's 4 dims
    assert (
        rec.layers == list(handle.layers) == list(handle.model.guided_layers)
        and rec.num_layers == cfg.expert.depth
    )
    guided_rows = [rec.layers.index(layer) for layer in handle.model.guided_layers]
    depth = rec.depth_attn[:, :, guided_rows][:, :, :, [4, 5]].astype(np.float32)
    np.testing.assert_allclose(depth.sum(-1), 1.0, rtol=3e-3)  # float16
    assert np.all(
        rec.attn[:, :, guided_rows][:, :, :, [4, 5]] == 0
    )  # depth heads attend the depth tokens only


def test_reopening_an_episode_reads_the_session_and_computes_nothing(inputs, workbench):
    again = open_workbench(inputs, inputs[3] / "session")
    try:
        assert again.record_complete(0, 0) and again.record_complete(1, 0)
        assert not again.worker.busy()
        np.testing.assert_array_equal(again.record(0, 0).actions, workbench.record(0, 0).actions)
    finally:
        again.wb.close()
        again.server.stop()


def test_scrubbing_renders_each_frame_once_then_serves_it_from_the_cache(workbench):
    for t in range(LENGTH):
        workbench.set_frame(t)
    misses = workbench.renderer.stats["misses"]
    started = time.perf_counter()
    for t in range(LENGTH):
        workbench.set_frame(t)
    assert workbench.renderer.stats["misses"] == misses
    assert (time.perf_counter() - started) / LENGTH < 0.1


def test_zeroing_the_object_heads_changes_the_action_chunk(workbench):
    handle = workbench.models[0]
    original = analysis.sample(handle, 0, [2])
    # the record sampled the frame in a batch of 6: only float32 rounding differs from a batch of 1
    np.testing.assert_allclose(original, workbench.record(0, 0).actions[2:3], rtol=1e-3, atol=1e-5)
    edited = analysis.sample(handle, 0, [2], [ScaleHeads(heads="object", scale=0.0)])
    assert np.abs(edited - original).max() > 1e-4


def test_each_what_if_edit_recomputes_a_different_chunk(workbench):
    panel, episode = workbench.panels["whatif"], workbench.episode(0)
    handle = workbench.models[0]
    original = analysis.sample(handle, 0, [3])
    for control, value in [(panel.clamp, True), (panel.delta, 0.0), (panel.control_off, True)]:
        control.value = value
        edits = panel.interventions(episode, 3, panel.controls.values())
        assert len(edits) == 1
        assert np.abs(analysis.sample(handle, 0, [3], edits) - original).max() > 1e-4
        control.value = {True: False, 0.0: 1.0}[value]
    assert panel.interventions(episode, 3, panel.controls.values()) == []
    panel.delta.value = 0.0  # the depth noise has the episode's feature statistics, not the one frame's
    (mix,) = panel.interventions(episode, 3, panel.controls.values())
    mean, std = analysis.depth_stats(handle, 0)
    assert torch.allclose(mix.mean, mean) and torch.allclose(mix.std, std) and mix.std.min() > 0
    panel.delta.value = 1.0


def _stand_in_rollouts(calls: list):
    def evaluate(model, *, intervene, episodes, **_):  # stands in for closed-loop rollouts
        calls.append((intervene[0].delta, episodes))
        return {"successes": round(episodes * intervene[0].delta), "episodes": episodes}

    return evaluate


def test_a_sweep_asking_more_rollouts_than_the_slider_offers_is_refused_and_runs_nothing(workbench):
    panel, calls, note = workbench.panels["sweep"], [], workbench.panels["status"].note
    panel.evaluate_fn = _stand_in_rollouts(calls)
    port = workbench.server.get_port()
    crafted = {  # each value a message can carry, none of which the page's controls offer
        "Rollouts per task = 1000000": _set(panel.episodes, 1_000_000),
        "Factor = '../../etc'": _set(panel.factor, "../../etc"),
        "sweep levels 'nan'": _set(panel.levels, "nan"),
    }
    try:
        for expected, message in crafted.items():
            asyncio.run(_as_a_page(port, [message, _set(panel.launch, True)], f"http://127.0.0.1:{port}"))
            assert wait_for(lambda e=expected: e in note.content), note.content
            assert "nothing was run" in note.content
            assert workbench.wait_idle(10) and calls == [] and panel.rows == {}
            panel.episodes.value, panel.factor.value, panel.levels.value = 2, "depth", "0, 0.5, 1"
        # the same path with values the page offers does launch (the crafted clicks reached the handler)
        asyncio.run(_as_a_page(port, [_set(panel.levels, "0.5"), _set(panel.launch, True)]))
        assert wait_for(lambda: bool(calls)) and workbench.wait_idle(120)
        assert calls[0][0] == 0.5
    finally:
        panel.levels.value = "0, 0.5, 1"
        workbench.notify("")


def test_what_if_values_the_page_could_not_offer_compute_nothing(workbench):
    panel, note = workbench.panels["whatif"], workbench.panels["status"].note
    port = workbench.server.get_port()
    before = panel.result.content
    try:
        for handle, value, expected, reset in [
            (panel.alpha, math.nan, "Object mass α = nan", 1.0),
            (panel.delta, 7.5, "Depth mix δ = 7.5", 1.0),
            (panel.zero, "../../etc", "Zero head group = '../../etc'", "none"),
        ]:
            asyncio.run(_as_a_page(port, [_set(handle, value), _set(panel.run, True)]))
            assert wait_for(lambda e=expected: e in note.content), note.content
            assert workbench.wait_idle(10) and panel.result.content == before
            handle.value = reset
    finally:
        workbench.notify("")


def test_export_names_from_the_browser_stay_inside_the_session(workbench, tmp_path):
    panel, note = workbench.panels["export"], workbench.panels["status"].note
    port, recordings = workbench.server.get_port(), workbench.session.root / "recordings"
    try:
        for name in ("../../escaped", "sub/../../x", ".hidden", "/tmp/abs"):
            asyncio.run(_as_a_page(port, [_set(panel.name, name), _set(panel.rrd, True)]))
            assert wait_for(lambda: "must be a plain file name" in note.content), note.content
            workbench.notify("")
        outside = tmp_path / "victim.rrd"  # a link planted in recordings/ does not lead the export out
        outside.write_bytes(b"keep")
        recordings.mkdir(parents=True, exist_ok=True)
        (recordings / "planted.rrd").symlink_to(outside)
        asyncio.run(_as_a_page(port, [_set(panel.name, "planted"), _set(panel.rrd, True)]))
        assert wait_for(lambda: "is not a name inside" in note.content), note.content
        assert workbench.wait_idle(10) and outside.read_bytes() == b"keep"
        assert not list(workbench.session.root.parent.glob("escaped*"))
    finally:
        (recordings / "planted.rrd").unlink(missing_ok=True)
        panel.name.value = ""
        workbench.notify("")


def test_a_sweep_launched_from_the_page_fills_its_cells_and_curve_once(workbench):
    panel, calls = workbench.panels["sweep"], []
    panel.evaluate_fn = _stand_in_rollouts(calls)
    panel.levels.value = "0, 1"
    for _ in range(2):  # the second launch reads the finished cells back
        workbench.submit("sweep", lambda job: panel._run(job, panel.config()))
        assert workbench.wait_idle(120)
    assert calls == [(0.0, 2), (1.0, 2)], panel.rows
    (cells,) = panel.rows.values()  # one sweep: depth-inference, 2 rollouts per task (with the 0.5 above)
    assert [cells[level]["success"] for level in (0.0, 1.0)] == [0.0, 1.0]
    assert cells[1.0]["quality"]["metric"] == "depth probe R^2"
    assert len(panel.plot.figure.data[0].x) == len(cells) and "| 1 | done |" in panel.cells.content


def test_export_writes_an_rrd_that_rerun_verifies_and_a_keyframe_grid(workbench, tmp_path):
    path = export.export_rrd(workbench, 0, tmp_path / "episode.rrd")
    ok, text = export.verify_rrd(path)
    assert ok, text
    grid = export.keyframe_grid(workbench, 0, tmp_path / "grid.png", columns=3)
    from PIL import Image

    width, height = Image.open(grid).size
    assert width == 150 + 3 * 224 and height == 22 + 4 * 224  # 2 checkpoints x 2 cameras, 224 px tiles


def test_the_workbench_shows_the_report_object_mass_and_reads_its_records_without_a_forward_pass(
    inputs, tmp_path, monkeypatch
):
    from probes import extract
    from probes.grounding import frame_masses, probe_layers
    from probes.report import build_report
    from workbench.analysis import frame_object_mass

    data, guided, pi0, _ = inputs
    out, session = tmp_path / "report", tmp_path / "s"
    results = build_report(guided, data, out, compare=pi0, session_dir=session, progress=False)
    forwards = []
    monkeypatch.setattr(extract, "run_batch", lambda *args, **kwargs: forwards.append(args))
    wb = open_workbench(inputs, session)
    try:
        assert wb.wait_idle(60)
        assert forwards == [] and not wb.worker.busy()
        handle, masses = wb.models[0], []
        for e in range(2):
            wb.wb.ensure_records(e)  # from the session: no job is queued
            assert wb.record_complete(0, e) and wb.record_complete(1, e) and not wb.worker.busy()
            for t in range(LENGTH):
                by_view = frame_object_mass(wb.record(0, e), handle, t, step=0)
                if by_view is not None:
                    masses.append(by_view.sum())
        # the report's object-head mass is the mean of what the workbench shows frame by frame
        assert np.mean(masses) == pytest.approx(
            results["models"]["A"]["grounding"]["object"]["mass"], abs=1e-6
        )
        step = wb.record(0, 1).at("first")
        m, _, valid = frame_masses(step)
        rows = step.rows(probe_layers(handle.model.guidance, handle.model.config.expert.depth))
        t = int(np.flatnonzero(valid)[0])
        shown = frame_object_mass(wb.record(0, 1), handle, t, step=0).sum()
        assert shown == pytest.approx(float(m[t, rows][:, [0, 1]].mean()), abs=1e-6)
    finally:
        wb.wb.close()
        wb.server.stop()


def test_workbench_arguments_are_checked_by_the_shared_types_before_anything_loads(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for argv, flag in (
        (["--demo", "--port", "70000"], "--port"),
        (["--demo", "--session", str(tmp_path / "file" / "s")], "--session"),
        (["--ckpt", "demo:nothing", "--data", "demo:data"], "--ckpt"),
    ):
        assert app.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {flag}: "), err


def test_replay_scene_and_heads_values_the_page_could_not_offer_are_told_and_not_used(workbench):
    replay, scene, heads = (workbench.panels[k] for k in ("replay", "scene", "heads"))
    note, port = workbench.panels["status"].note, workbench.server.get_port()
    try:
        # the playback thread reads the speed: a crafted one is told once and reset, and playback survives
        asyncio.run(_as_a_page(port, [_set(replay.speed, "abc")]))
        assert wait_for(lambda: "Speed = 'abc'" in note.content), note.content
        assert wait_for(lambda: replay.speed.value == "1x") and replay._thread.is_alive()
        workbench.notify("")
        asyncio.run(_as_a_page(port, [_set(scene.size, 5.0)]))
        assert wait_for(lambda: "Point size = 5.0" in note.content), note.content
        assert scene.cloud.point_size <= 0.02
        workbench.notify("")
        group = workbench.view.group
        asyncio.run(_as_a_page(port, [_set(heads.group, "../../etc")]))
        assert wait_for(lambda: "not one of the values this page offers" in note.content), note.content
        assert workbench.view.group == group and "../../etc" not in heads.head.options
    finally:
        replay.speed.value, scene.size.value, heads.group.value = "1x", 0.006, workbench.view.group
        workbench.notify("")


def test_a_what_if_computes_the_frame_on_screen_at_the_click(workbench):
    from workbench import inputs

    panel = workbench.panels["whatif"]
    workbench.set_frame(2)
    panel.zero.value = "object"
    try:
        assert inputs.submit_checked(workbench, "whatif", panel._read, panel._compute)
        workbench.set_frame(4)  # moving on before the job runs does not change what it computes
        assert workbench.wait_idle(60)
        assert panel.result.content.startswith("frame 2, edits: ScaleHeads")
        assert "mean |Δa| per step" in panel.result.content
    finally:
        panel.zero.value = "none"


def test_the_skill_timeline_follows_the_denoising_step_on_screen(workbench):
    panel, rec = workbench.panels["skill"], workbench.record(0, 0)
    try:
        for step in (0, 3):
            workbench.update_view(step=step)
            heat = panel.plot.figure.data[0]
            expected = torch.softmax(torch.from_numpy(rec.skill_logits[:, step]).float(), -1).numpy()
            np.testing.assert_allclose(np.asarray(heat.z), expected.T, rtol=1e-6)
            assert f"denoising step {step}" in panel.plot.figure.layout.title.text
        assert not np.allclose(rec.skill_logits[:, 0], rec.skill_logits[:, 3])  # the steps do differ
    finally:
        workbench.update_view(step=0)
