"""The 3D panel as a browser client receives it: real viser clients (websockets that register as a page does and
decode what the server sends) connect to a real workbench, so each one gets its own `ClientView` and scene."""

import threading
import time

import numpy as np
import pytest

from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import wait_for
from tests.workbench.pages import Page
from workbench import lift
from workbench.panels import scene

LENGTH = 8


@pytest.fixture(scope="module")
def wb(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH)
    guided, pi0 = checkpoints(root / "ckpt")
    workbench = builders.open_workbench(data, [guided, pi0], root / "session")
    server = workbench.server
    workbench.ensure_records(1)
    assert workbench.wait_idle(300)
    yield workbench
    workbench.close()
    server.stop()


@pytest.fixture
def opened(wb):
    """A page and the `ClientView` the workbench built for it, once its 3D scene has arrived."""
    pages = []

    def open_page():
        before = set(wb.clients)
        page = Page(wb.server.get_port())
        pages.append(page)
        assert wait_for(lambda: set(wb.clients) - before and wb.clients[max(set(wb.clients) - before)].ready)
        ui = wb.clients[max(set(wb.clients) - before)]
        assert wait_for(lambda: any(m["name"] == "/grid" for m in page.scene()))
        return page, ui

    yield open_page
    for page in pages:
        page.close()


def expected_cloud(ui, e: int, t: int) -> np.ndarray:
    """The frame's depth lifted through the front camera (what the page must hold, at float16)."""
    points, _ = lift.unproject(ui.episode(e).depth[t], ui.wb.camera, ui.panels["scene"].stride)
    return points.astype(np.float16)


def shows(page: Page, ui, e: int, t: int) -> bool:
    received = page.last("/cloud", "points")
    if received is None:
        return False
    received = received.reshape(-1, 3)
    want = expected_cloud(ui, e, t)
    return received.shape[0] >= len(want) and np.array_equal(received[: len(want)], want)


def test_scrubbing_rewrites_the_properties_of_the_same_nodes_and_sends_one_frame(wb, opened):
    page, ui = opened()
    created = {m["name"] for m in page.scene() if "props" in m}
    assert "/cloud" in created and all(f"/paths/{kind}" in created for kind in scene.PATHS)
    first = page.last("/cloud", "points")
    frame_bytes = first.nbytes + page.last("/cloud", "colors").nbytes
    for e, t in [(0, 3), (1, 2), (1, 5), (0, 6)]:
        mark = len(page.messages)
        ui.go_to(e, t)
        assert wait_for(lambda e=e, t=t: shows(page, ui, e, t)), (e, t)
        moved = page.scene(mark)
        # property updates of the nodes made when the page opened: no node added, replaced or removed
        assert {m["type"] for m in moved} <= {"SceneNodeUpdateMessage", "SetSceneNodeVisibilityMessage"}, (
            e,
            t,
        )
        assert {m["name"] for m in moved} <= created
        sent = sum(
            v.nbytes for m in moved for v in m.get("updates", {}).values() if isinstance(v, np.ndarray)
        )
        # one frame, not an episode (8 frames): at most one more copy of the same frame, which a redraw of the
        # frame on screen sends when it lands during the wait (seen once on a loaded CI machine)
        assert sent < 2.5 * frame_bytes, (e, t, sent, frame_bytes)
        # every frame has as many points as the first (the browser refills its buffers in place)
        assert page.last("/cloud", "points").size == first.size
        path = page.last("/paths/predicted", "points").reshape(-1, 2, 3)
        chunk = lift.chunk_trajectory(ui.episode(e).state[t, :3], ui.record(0, e).actions[t])
        np.testing.assert_allclose(path[:, 0, :2], chunk[:-1, :2], atol=1e-6)


def test_a_what_if_path_shows_only_on_the_frame_it_was_computed_for(wb, opened):
    page, ui = opened()
    ui.go_to(0, 2)
    assert wait_for(lambda: shows(page, ui, 0, 2))
    start = ui.episode(0).state[2, :3]
    edited = lift.chunk_trajectory(start, np.full((ui.models[0].model.config.action_horizon, 4), 0.5))
    ui.show_whatif(edited)
    assert wait_for(lambda: page.last("/paths/whatif", "visible") is True)
    np.testing.assert_allclose(
        page.last("/paths/whatif", "points").reshape(-1, 2, 3)[-1, 1, :2], edited[-1, :2]
    )
    for e, t, visible in [(0, 3, False), (0, 2, True), (1, 2, False), (0, 2, True)]:
        ui.go_to(e, t)
        assert wait_for(lambda e=e, t=t: shows(page, ui, e, t))
        assert page.last("/paths/whatif", "visible") is visible, (e, t)
    # a what-if computed for another frame than the one on screen waits for that frame
    ui.panels["scene"].on_whatif(ui, edited, at=(0, 4))
    ui.go_to(0, 3)
    assert wait_for(lambda: shows(page, ui, 0, 3)) and page.last("/paths/whatif", "visible") is False
    ui.go_to(0, 4)
    assert wait_for(lambda: shows(page, ui, 0, 4)) and page.last("/paths/whatif", "visible") is True
    ui.show_whatif(None)
    assert wait_for(lambda: page.last("/paths/whatif", "visible") is False)


def test_coincident_paths_are_drawn_apart_with_their_own_marker(wb, opened):
    page, ui = opened()
    ui.update_view(compare=True)
    ui.go_to(0, 1)
    start = ui.episode(0).state[1, :3]
    predicted = lift.chunk_trajectory(start, ui.record(0, 0).actions[1])
    ui.show_whatif(predicted)  # a what-if that changed nothing: the same path as the prediction
    assert wait_for(lambda: page.last("/paths/whatif", "visible") and page.last("/paths/compared", "visible"))
    drawn = {kind: page.last(f"/paths/{kind}", "points").reshape(-1, 3) for kind in ("predicted", "whatif")}
    heights = drawn["whatif"][:, 2] - drawn["predicted"][:, 2]
    assert np.all(heights > 0.003)  # the edit is drawn above the prediction it equals
    np.testing.assert_allclose(drawn["whatif"][:, :2], drawn["predicted"][:, :2], atol=1e-6)
    kinds = [f"/paths/{kind}" for kind in scene.PATHS]
    thickness = [page.last(name, "thickness") for name in kinds]
    assert thickness == sorted(thickness, reverse=True) and len(set(thickness)) == len(kinds)
    assert len({page.last(f"{name}_end", "point_shape") for name in kinds}) == len(kinds)
    ui.update_view(compare=False)
    ui.show_whatif(None)


def test_two_pages_have_independent_scenes(wb, opened):
    a, ui_a = opened()
    b, ui_b = opened()
    assert ui_a is not ui_b and ui_a.scene is not ui_b.scene
    mark = len(b.messages)
    ui_a.go_to(1, 4)
    assert wait_for(lambda: shows(a, ui_a, 1, 4))
    time.sleep(scene.REST_S + 0.2)
    assert not [m for m in b.scene(mark) if m["name"] == "/cloud"]  # b's cloud was not touched
    assert shows(b, ui_b, 0, 0) and (ui_b.view.episode, ui_b.view.frame) == (0, 0)


def test_the_viewer_starts_looking_past_the_camera_frustum_at_the_table(wb, opened):
    page, ui = opened()
    assert wait_for(lambda: any(m["type"] == "SetCameraLookAtMessage" for m in page.messages))
    eye = np.array([m["position"] for m in page.messages if m["type"] == "SetCameraPositionMessage"][-1])
    target = np.array([m["look_at"] for m in page.messages if m["type"] == "SetCameraLookAtMessage"][-1])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, (0, 0, 1))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)

    def screen(points):
        rel = np.asarray(points, np.float64) - eye
        depth = rel @ forward
        assert np.all(depth > 0)  # in front of the viewer
        return np.stack([rel @ right, rel @ up], -1) / depth[:, None]

    cam = ui.wb.camera
    # the frustum's corners as viser draws it (CameraFrustumVariants.tsx: tan(fov/2)-sized, volume-normalised)
    y = np.tan(np.radians(cam.fovy) / 2)
    x, z = y * cam.width / cam.height, 1.0
    scale = 0.03 / np.cbrt(x * y * z / 3)
    corners = [cam.position] + [
        cam.position + scale * (sx * x * cam.right + sy * y * cam.up + z * cam.forward)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    frustum, cloud = screen(corners), screen(lift.unproject(ui.episode(0).depth[0], cam)[0])
    # beside the table, not in front of it: left or right of every point of the cloud, whatever the frame holds
    beside = frustum[:, 0].max() < cloud[:, 0].min() or frustum[:, 0].min() > cloud[:, 0].max()
    assert beside, (frustum.min(0), frustum.max(0), cloud.min(0), cloud.max(0))


def test_a_cloud_keeps_its_length_where_the_depth_has_no_return():
    cam = lift.front_camera(8, 8)
    depth = np.full((8, 8), 0.9, np.float32)
    holed = depth.copy()
    holed[2:5, 3:7] = 0.0
    for d in (depth, holed):
        points, pixels = scene.fixed_cloud(d, cam, 2)
        assert points.shape == (16, 3) and pixels.shape == (16,)
    points, pixels = scene.fixed_cloud(holed, cam, 2)
    valid, _ = lift.unproject(holed, cam, 2)
    np.testing.assert_array_equal(points[: len(valid)], valid)
    assert np.all(points[len(valid) :] == valid[0])  # the holes repeat a real point: nothing new is drawn


def test_the_3d_view_waits_for_a_scrub_to_rest_but_follows_playback_and_redraws():
    import types

    from workbench.panels import scene

    panel = object.__new__(scene.ScenePanel)  # the follow loop alone, against a view the test moves
    panel._wake, panel._stop, panel._moved = threading.Event(), threading.Event(), 0.0
    updates: list[tuple[int, bool]] = []
    view = types.SimpleNamespace(playing=False, episode=0, frame=0)
    panel.update = lambda ui: updates.append((view.frame, view.playing))
    follow = threading.Thread(target=panel._follow, args=(types.SimpleNamespace(view=view, notify=print),))
    follow.start()
    try:
        for t in range(1, 16):  # scrubbing: a new frame every 0.1 s
            view.frame = t
            panel._wake.set()
            time.sleep(0.1)
        assert updates == []  # nothing while the timeline moves
        assert wait_for(lambda: updates == [(15, False)], 3)  # once it rests, the frame it rests on
        panel._wake.set()  # the same frame redrawn (an analysis batch): followed at once
        assert wait_for(lambda: len(updates) == 2, 2)
        view.playing = True
        for t in range(16, 31):  # playback at 5 frames a second for 3 s
            view.frame = t
            panel._wake.set()
            time.sleep(0.2)
        assert sum(playing for _, playing in updates) >= 2  # about one per play period
    finally:
        panel._stop.set()
        panel._wake.set()
        follow.join(3)
