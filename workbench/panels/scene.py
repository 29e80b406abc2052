"""3D: the front camera's depth as a point cloud (RGB or lifted attention), the camera frustum, and the action
chunk of the frame as hand paths: the expert's, the predicted one, the compared checkpoint's and a "what if" edit.

Each client's scene holds one node per thing drawn, made once when its page is built: one point cloud and, per
path, one line-segment node with a marker at the chunk's end. Moving along the timeline rewrites their properties
(the cloud's points and colours, the paths' points), never adds nodes: viser sends only the changed property, and
the browser refills the cloud's buffers in place, since every frame has the same number of points (a 112 x 112
depth image: 56 x 56 points, float16 positions and uint8 colours, 28 KB a frame).

Each 3D change makes the browser redraw its canvas for 250 ms of frames (viser's render settle window), and on a
software WebGL renderer (headless Chromium's SwiftShader, a 1036 x 1000 canvas) one frame holds the page's main
thread for 70-130 ms: one update costs the page about 0.4 s during which a camera image waits, so the browser
cannot follow a scrub with 3D. A thread per client therefore updates the 3D view once the timeline has rested
REST_S, or at most every PLAY_PERIOD_S while playing, the latest frame winning, and always DEFER_S after the
frame's camera images so that they leave in a websocket flush of their own (viser flushes every 1/60 s): the
images never wait for the 3D view. Nothing drawn here is lit, so the default lights (their cascaded shadow maps
cost about 240 ms a frame there) and the environment map are off, and the floor grid is thin lines (viser's
shaded grid plane costs about 130 ms a frame). benchmarks/bench_workbench_scrub.py measures the result.

Paths that coincide (a what-if that changed nothing, two checkpoints that agree) stay visible: each kind is drawn
thinner and a few millimetres higher than the one before it, with its own end marker, as the legend says.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np

from workbench import inputs, lift, overlay

TITLE = "3D"
REST_S = 0.5  # scrubbing: the 3D view follows once the timeline has rested this long
PLAY_PERIOD_S = 1.0  # playing: at most this often
DEFER_S = 0.025  # after a frame's images: more than viser's 1/60 s flush window
GRID = (1.5, 0.1, (0.0, 0.6, 0.0), (200, 200, 200))  # size, cell (metres), centre, colour of the floor grid
MAX_POINTS = 4096  # per frame: depth images larger than 64x64 are subsampled


@dataclasses.dataclass(frozen=True)
class PathStyle:
    label: str
    colour: tuple[int, int, int]
    thickness: float  # metres
    lift: float  # metres above the true path, so that coincident paths stay visible
    marker: str  # viser point shape at the chunk's end


PATHS = {
    "expert": PathStyle("expert", (40, 200, 80), 0.008, 0.0, "square"),
    "predicted": PathStyle("predicted", (255, 140, 0), 0.0055, 0.002, "circle"),
    "compared": PathStyle("compared", (60, 120, 255), 0.0035, 0.004, "diamond"),
    "whatif": PathStyle("what if", (230, 30, 60), 0.002, 0.006, "sparkle"),
}


def _segments(path: np.ndarray) -> np.ndarray:
    return np.stack([path[:-1], path[1:]], 1).astype(np.float32)


def grid_lines(size: float, cell: float, centre) -> np.ndarray:
    """Segments [n, 2, 3] of a square floor grid (z = centre's z)."""
    ticks = np.arange(-size / 2, size / 2 + cell / 2, cell)
    lo, hi = np.full_like(ticks, -size / 2), np.full_like(ticks, size / 2)
    along_x = np.stack([np.stack([lo, ticks], 1), np.stack([hi, ticks], 1)], 1)
    lines = np.concatenate([along_x, along_x[..., ::-1]])
    return (np.concatenate([lines, np.zeros((*lines.shape[:2], 1))], -1) + np.asarray(centre)).astype(
        np.float32
    )


def fixed_cloud(depth: np.ndarray, camera: lift.PinholeCamera, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """`lift.unproject` with one point per pixel of the stride grid whatever the depth: a pixel without depth
    repeats the first point that has one, so every frame's cloud has the same length."""
    points, pixels = lift.unproject(depth, camera, stride)
    H, W = depth.shape
    n = len(range(0, H, stride)) * len(range(0, W, stride))
    if len(points) == 0:
        return np.repeat(camera.position[None].astype(np.float32), n, 0), np.zeros(n, np.int64)
    pad = n - len(points)
    return np.concatenate([points, np.repeat(points[:1], pad, 0)]), np.concatenate(
        [pixels, pixels[:1].repeat(pad)]
    )


class _Path:
    """One kind of path: its line segments and the marker at its end."""

    def __init__(self, scene, kind: str, style: PathStyle):
        self.style = style
        self.line = scene.add_line_segments(
            f"/paths/{kind}",
            np.zeros((1, 2, 3), np.float32),
            colors=style.colour,
            thickness=style.thickness,
            visible=False,
        )
        self.end = scene.add_point_cloud(
            f"/paths/{kind}_end",
            np.zeros((1, 3), np.float32),
            colors=style.colour,
            point_size=0.012,
            point_shape=style.marker,
            precision="float32",
            visible=False,
        )

    def show(self, path: np.ndarray | None) -> None:
        """Draw `path` [n, 3] (None or a single point: hide it)."""
        if path is None or len(path) < 2:
            self.line.visible = self.end.visible = False
            return
        drawn = np.asarray(path, np.float32) + np.array([0, 0, self.style.lift], np.float32)
        self.line.points = _segments(drawn)
        self.end.points = drawn[-1:]
        self.line.visible = self.end.visible = True


class ScenePanel:
    def __init__(self, ui):
        gui = ui.gui
        self.ui = ui
        self.live = gui.add_checkbox("Live 3D", True, hint="show the frame's point cloud with the timeline")
        self.colour = gui.add_dropdown("Colour points by", ("rgb", "attention"), initial_value="rgb")
        self.size = gui.add_slider("Point size", min=0.002, max=0.02, step=0.001, initial_value=0.006)
        self.controls = inputs.Controls(live=self.live, size=self.size, colour=self.colour)
        self.legend = gui.add_markdown(
            "paths of the frame's action chunk, each kind thinner and 2 mm above the one before, so equal paths "
            "stay visible; the marker is the chunk's end: "
            + " · ".join(
                f"<span style='color:#{bytes(s.colour).hex()}'>{s.label} ({s.marker})</span>"
                for s in PATHS.values()
            )
        )
        self.whatif: tuple[int, int, np.ndarray] | None = None  # (episode, frame, path) of the last what-if
        self._lock = threading.Lock()
        scene = ui.scene
        scene.set_up_direction("+z")
        scene.configure_default_lights(enabled=False, cast_shadow=False)
        scene.configure_environment_map(None)
        size, cell, centre, colour = GRID
        scene.add_line_segments(
            "/grid", grid_lines(size, cell, centre), colors=colour, thickness=1.0, thickness_units="screen"
        )
        self.cloud = None
        cam = self.camera(ui)
        if cam is not None:
            # the viewer starts behind, above and to the right of the front camera: its frustum in the foreground
            # on the left, the viewer looking past it at the table
            ui.set_viewpoint(
                cam.position - 0.4 * cam.forward + 0.45 * cam.up + 0.5 * cam.right,
                cam.position + 0.75 * cam.forward + 0.12 * cam.right,
            )
            scene.add_camera_frustum(
                "/front_camera",
                fov=math.radians(cam.fovy),
                aspect=cam.width / cam.height,
                scale=0.03,
                wxyz=cam.wxyz(),
                position=cam.position,
                color=(200, 200, 200),
            )
            self.stride = max(1, math.ceil(math.sqrt(cam.width * cam.height / MAX_POINTS)))
            points, pixels = self._cloud(ui, ui.view.episode, ui.view.frame)
            self.cloud = scene.add_point_cloud(
                "/cloud", points, self._colours(ui, ui.view, pixels), point_size=self.size.value
            )
        no_depth = ui.models[0].missing.get("depth")
        if no_depth:  # the action paths are drawn all the same
            self.legend.content = f"no point cloud: {no_depth}  \n" + self.legend.content
        self.paths = {kind: _Path(scene, kind, style) for kind, style in PATHS.items()}
        self._wake = threading.Event()
        self._stop = threading.Event()
        for control in (self.live, self.colour):
            control.on_update(lambda _: self._wake.set())
        self.size.on_update(lambda _: self._resize())
        self._moved = 0.0  # when the last frame's images were sent (time.monotonic)
        ui.frame_listeners.append(lambda ui: self._frame_sent())
        ui.record_listeners.append(lambda ui, m: self._wake.set())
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

    # --- what the frame shows ----------------------------------------------------------------------------

    def _cloud(self, ui, e: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        return fixed_cloud(ui.episode(e).depth[t], ui.wb.camera, self.stride)

    def _colours(self, ui, view, pixels: np.ndarray) -> np.ndarray:
        """RGB of the front camera, or the selected attention lifted pixel by pixel when asked and analysed."""
        if self.controls.read(ui, "colour", "rgb") == "attention":
            heat = ui.renderer.heat(0, 0, view)
            if heat is not None:
                lut = overlay.colormap_lut(view.colormap)
                return lut[
                    (overlay.normalise(heat, view.normalise).reshape(-1)[pixels] * 255).astype(np.uint8)
                ]
        return ui.episode(view.episode).cameras[ui.models[0].cameras[0]][view.frame].reshape(-1, 3)[pixels]

    def _paths(self, ui, view) -> dict[str, np.ndarray | None]:
        """Each kind's path on the view's frame (None: nothing to draw)."""
        episode, t = ui.episode(view.episode), view.frame
        hand = episode.state[:, :3]
        A = ui.models[0].model.config.action_horizon
        out: dict[str, np.ndarray | None] = {"expert": hand[t : t + A + 1]}
        for m, kind in enumerate(("predicted", "compared")):
            rec = ui.record(m, view.episode) if m < len(ui.models) else None
            wanted = m == 0 or view.compare
            out[kind] = (
                lift.chunk_trajectory(hand[t], rec.actions[t])
                if wanted and rec and ui.analysed(m, view.episode, t)
                else None
            )
        whatif = self.whatif
        out["whatif"] = whatif[2] if whatif is not None and whatif[:2] == (view.episode, t) else None
        return out

    # --- following the timeline --------------------------------------------------------------------------

    def update(self, ui) -> None:
        """Send the 3D of the frame on screen: new values of the existing nodes' properties (viser sends only
        those that changed), computed first and assigned in one atomic batch."""
        with ui.lock:
            view = dataclasses.replace(ui.view)
        live = self.controls.read(ui, "live", True)
        paths = self._paths(ui, view) if live else dict.fromkeys(PATHS)
        if self.cloud is not None and live:
            points, pixels = self._cloud(ui, view.episode, view.frame)
            colours = self._colours(ui, view, pixels)
        with self._lock, ui.atomic():
            if self.cloud is not None:
                if live:
                    self.cloud.points, self.cloud.colors = points, colours
                self.cloud.visible = live
            for kind, path in paths.items():
                self.paths[kind].show(path)

    def on_whatif(self, ui, path: np.ndarray | None, at: tuple[int, int] | None = None) -> None:
        """A what-if chunk's path, drawn on the (episode, frame) `at` it was computed for (default: the one on
        screen now) and on no other; None removes it."""
        with ui.lock:
            where = at if at is not None else (ui.view.episode, ui.view.frame)
        self.whatif = None if path is None else (*where, np.asarray(path))
        self._wake.set()

    def _frame_sent(self) -> None:
        self._moved = time.monotonic()
        self._wake.set()

    def _resize(self) -> None:
        size = self.controls.read(self.ui, "size", 0.006)
        if self.cloud is not None:
            with self._lock:
                self.cloud.point_size = size

    def _follow(self, ui) -> None:
        """Update the 3D view once the timeline rests REST_S, or every PLAY_PERIOD_S while playing (the latest
        frame wins), and never sooner than DEFER_S after the frame's images were sent."""
        while not self._stop.is_set():
            if not self._wake.wait(0.5):
                continue
            if ui.view.playing:
                time.sleep(PLAY_PERIOD_S)
            else:  # wait for the timeline to rest: a wake that moved the frame restarts the wait; one that did
                # not (an analysis batch or a setting redrawing the same frame) ends it, and so does playback
                shown = (ui.view.episode, ui.view.frame)
                while not ui.view.playing:
                    self._wake.clear()
                    if not self._wake.wait(REST_S):
                        break  # rested
                    if (ui.view.episode, ui.view.frame) == shown:
                        break
                    shown = (ui.view.episode, ui.view.frame)
            time.sleep(max(0.0, self._moved + DEFER_S - time.monotonic()))
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.update(ui)
            except Exception as err:  # keep following after a bad frame
                ui.notify(f"3D update failed: {type(err).__name__}: {err}")

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2)


def build(ui) -> ScenePanel:
    return ScenePanel(ui)
