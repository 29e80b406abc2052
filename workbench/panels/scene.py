"""3D: the front camera's depth as a point cloud (RGB or lifted attention), the camera frustum, and the predicted
action chunk as a hand trajectory beside the expert's (and the compared checkpoint's, and a "what if" edit).

Playback follows viser's record3d pattern: each frame's nodes (cloud, expert path, predicted paths) are built
once per episode under `/episode/t{i}` and the timeline only flips which frame is visible, so the browser never
re-uploads geometry. Any change to the 3D scene makes the browser redraw its canvas, which on a software WebGL
renderer (headless Chromium, SwiftShader) blocks the page for 150-300 ms; so the 3D view follows the timeline once
it has rested for REST_S while scrubbing, and at most every PLAY_PERIOD_S during playback, and the camera images
never wait for it."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from workbench import inputs, lift, overlay

TITLE = "3D"
REST_S = 0.3
PLAY_PERIOD_S = 0.5
MAX_POINTS = 4096  # per frame: depth images larger than 64x64 are subsampled
COLOURS = {"expert": (40, 200, 80), 0: (255, 140, 0), 1: (60, 120, 255), "whatif": (230, 30, 60)}


def _segments(path: np.ndarray) -> np.ndarray:
    return np.stack([path[:-1], path[1:]], 1).astype(np.float32)


class ScenePanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.live = gui.add_checkbox("Live 3D", True, hint="show the frame's point cloud with the timeline")
        self.colour = gui.add_dropdown("Colour points by", ("rgb", "attention"), initial_value="rgb")
        self.size = gui.add_slider("Point size", min=0.002, max=0.02, step=0.001, initial_value=0.006)
        self.controls = inputs.Controls(size=self.size, colour=self.colour)
        self.legend = gui.add_markdown(
            "trajectories: <span style='color:#28c850'>expert</span> · "
            "<span style='color:#ff8c00'>predicted</span> · <span style='color:#3c78ff'>compared</span> · "
            "<span style='color:#e61e3c'>what if</span>"
        )
        self.whatif: np.ndarray | None = None  # [A+1, 3] edited trajectory, set by the what-if panel
        self._lock = threading.RLock()
        self._episode: int | None = None
        self._frames: list = []  # per frame: the parent node
        self._clouds: list = []
        self._pixels: list[np.ndarray] = []  # per frame: the flat pixel index of each point
        self._predicted: dict[int, list] = {}  # model -> per-frame path nodes
        self._shown: int | None = None
        scene = ui.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=1.5, height=1.5, cell_size=0.1, position=(0.0, 0.6, 0.0))
        self._whatif_node = scene.add_line_segments(
            "/whatif",
            np.zeros((1, 2, 3), np.float32),
            colors=COLOURS["whatif"],
            thickness=0.004,
            visible=False,
        )
        self.live.on_update(lambda _: self.show(ui))
        self.colour.on_update(lambda _: self._repaint(ui))
        self.size.on_update(lambda _: self._resize())
        ui.frame_listeners.append(lambda ui: self._wake.set())
        ui.record_listeners.append(lambda ui, m: self._add_predictions(ui, m))
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, args=(ui,), name="workbench-3d", daemon=True)
        self._thread.start()

    def camera(self, ui) -> lift.PinholeCamera | None:
        episode = ui.episode()
        if episode.depth is None:
            return None
        if ui.wb.camera is None:
            H, W = episode.depth.shape[1:]
            ui.wb.camera = lift.front_camera(W, H, ui.source.dataset.info)
        return ui.wb.camera

    # --- building an episode's nodes ---------------------------------------------------------------------

    def _build(self, ui) -> None:
        """Nodes of every frame of the current episode (replacing the previous episode's)."""
        e, episode, scene = ui.view.episode, ui.episode(), ui.scene
        for node in self._frames:
            node.remove()
        self._frames, self._clouds, self._pixels, self._predicted, self._shown = [], [], [], {}, None
        cam = self.camera(ui)
        if cam is not None and not hasattr(self, "_frustum"):
            # the viewer starts behind and above the front camera, looking where it looks
            ui.set_viewpoint(
                cam.position - 0.35 * cam.forward + 0.25 * cam.up, cam.position + 0.8 * cam.forward
            )
            self._frustum = scene.add_camera_frustum(
                "/front_camera",
                fov=math.radians(cam.fovy),
                aspect=cam.width / cam.height,
                scale=0.03,
                wxyz=cam.wxyz(),
                position=cam.position,
                color=(200, 200, 200),
            )
        A = ui.models[0].model.config.action_horizon
        hand = episode.state[:, :3]
        stride = max(1, math.ceil(math.sqrt(episode.depth[0].size / MAX_POINTS))) if cam is not None else 1
        rgb = episode.cameras[ui.models[0].cameras[0]]
        with ui.atomic():
            for t in range(episode.length):
                parent = scene.add_frame(f"/episode/t{t}", show_axes=False, visible=False)
                self._frames.append(parent)
                if cam is not None:
                    points, pixels = lift.unproject(episode.depth[t], cam, stride)
                    self._clouds.append(
                        scene.add_point_cloud(
                            f"/episode/t{t}/cloud",
                            points=points,
                            colors=rgb[t].reshape(-1, 3)[pixels],
                            point_size=self.controls.read(ui, "size", 0.006),
                        )
                    )
                    self._pixels.append(pixels)
                path = hand[t : t + A + 1]
                if len(path) > 1:
                    scene.add_line_segments(
                        f"/episode/t{t}/expert", _segments(path), colors=COLOURS["expert"], thickness=0.004
                    )
        self._episode = e
        for m in range(len(ui.models)):
            self._add_predictions(ui, m)

    def _add_predictions(self, ui, m: int) -> None:
        """Predicted-chunk paths of model m on every frame, once its record is complete."""
        with self._lock:
            if self._episode != ui.view.episode or m in self._predicted or not ui.record_complete(m):
                return
            rec, episode, scene = ui.record(m), ui.episode(), ui.scene
            hand = episode.state[:, :3]
            nodes = []
            for t in range(episode.length):
                path = lift.chunk_trajectory(hand[t], rec.actions[t])
                nodes.append(
                    scene.add_line_segments(
                        f"/episode/t{t}/predicted{m}",
                        _segments(path),
                        colors=COLOURS[m],
                        thickness=0.004,
                        visible=m == 0 or ui.view.compare,
                    )
                )
            self._predicted[m] = nodes

    # --- following the timeline --------------------------------------------------------------------------

    def show(self, ui) -> None:
        """Make the current frame's nodes the visible ones (a visibility flip; builds the episode if new)."""
        with self._lock:
            if self._episode != ui.view.episode:
                self._build(ui)
            t = min(ui.view.frame, len(self._frames) - 1)
            live = bool(self.live.value)
            with ui.atomic():
                if self._shown is not None and (self._shown != t or not live):
                    self._frames[self._shown].visible = False
                if live:
                    self._frames[t].visible = True
                for m, nodes in self._predicted.items():
                    want = m == 0 or ui.view.compare
                    if m > 0 and nodes[t].visible != want:
                        for node in nodes:
                            node.visible = want
                if self._whatif_node.visible and self.whatif is None:
                    self._whatif_node.visible = False
            self._shown = t if live else None

    def on_whatif(self, ui, path: np.ndarray | None) -> None:
        with self._lock:
            self.whatif = path
            if path is None:
                self._whatif_node.visible = False
            else:
                self._whatif_node.points = _segments(path)
                self._whatif_node.visible = True

    def _repaint(self, ui) -> None:
        """Colour the shown frame's cloud by RGB or by the selected attention, lifted pixel by pixel."""
        with self._lock:
            if self._shown is None or not self._clouds:
                return
            t, cloud, pixels = self._shown, self._clouds[self._shown], self._pixels[self._shown]
            episode = ui.episode()
            colours = episode.cameras[ui.models[0].cameras[0]][t].reshape(-1, 3)[pixels]
            if self.controls.read(ui, "colour", "rgb") == "attention":
                heat = ui.renderer.heat(0, 0, ui.view)
                if heat is not None:
                    lut = overlay.colormap_lut(ui.view.colormap)
                    colours = lut[(overlay.normalise(heat).reshape(-1)[pixels] * 255).astype(np.uint8)]
            cloud.colors = colours

    def _resize(self) -> None:
        size = self.controls.read(self.ui, "size", 0.006)
        with self._lock:
            for cloud in self._clouds:
                cloud.point_size = size

    def _follow(self, ui) -> None:
        """Follow the timeline: after it rests for REST_S, or every PLAY_PERIOD_S while playing."""
        while not self._stop.is_set():
            if not self._wake.wait(0.5):
                continue
            if ui.view.playing:
                time.sleep(PLAY_PERIOD_S)
                self._wake.clear()
            else:
                self._wake.clear()
                while self._wake.wait(REST_S):  # still moving: wait for it to rest
                    self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.show(ui)
                if self.colour.value == "attention":
                    self._repaint(ui)
            except Exception as err:  # keep following after a bad frame
                ui.notify(f"3D update failed: {type(err).__name__}: {err}")

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2)


def build(ui) -> ScenePanel:
    return ScenePanel(ui)
