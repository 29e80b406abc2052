"""3D: the front camera's depth as a point cloud (RGB or lifted attention), the camera frustum, and the predicted
action chunk as a hand trajectory beside the expert's (and the compared checkpoint's, and a "what if" edit)."""

from __future__ import annotations

import math

import numpy as np

from workbench import lift, overlay

TITLE = "3D"
COLOURS = {"expert": (40, 200, 80), 0: (255, 140, 0), 1: (60, 120, 255), "whatif": (230, 30, 60)}


class ScenePanel:
    def __init__(self, wb):
        gui = wb.server.gui
        self.live = gui.add_checkbox("Live 3D", True, hint="update the point cloud with the timeline")
        self.colour = gui.add_dropdown("Colour points by", ("rgb", "attention"), initial_value="rgb")
        self.size = gui.add_slider("Point size", min=0.002, max=0.02, step=0.001, initial_value=0.006)
        self.legend = gui.add_markdown(
            "trajectories: <span style='color:#28c850'>expert</span> · "
            "<span style='color:#ff8c00'>predicted</span> · <span style='color:#3c78ff'>compared</span> · "
            "<span style='color:#e61e3c'>what if</span>"
        )
        self.cloud = None
        self.whatif: np.ndarray | None = None  # [A+1, 3] edited trajectory to draw, set by the what-if panel
        wb.server.scene.set_up_direction("+z")
        wb.server.initial_camera.position = (0.9, 0.1, 0.75)  # behind and above the front camera
        wb.server.initial_camera.look_at = (0.0, 0.65, 0.05)
        wb.server.scene.add_grid("/grid", width=1.5, height=1.5, cell_size=0.1, position=(0.0, 0.6, 0.0))
        for control in (self.colour, self.size, self.live):
            control.on_update(lambda _: self.update(wb))
        wb.frame_listeners.append(self.update)

    def camera(self, wb) -> lift.PinholeCamera | None:
        episode = wb.episode()
        if episode.depth is None:
            return None
        if wb.camera is None:
            H, W = episode.depth.shape[1:]
            wb.camera = lift.front_camera(W, H, wb.source.dataset.info)
        return wb.camera

    def update(self, wb) -> None:
        if not self.live.value:
            return
        view, episode = wb.view, wb.episode()
        cam = self.camera(wb)
        scene = wb.server.scene
        t = min(view.frame, episode.length - 1)
        if cam is not None:
            points, pixels = lift.unproject(episode.depth[t], cam)
            rgb = episode.cameras[wb.models[0].cameras[0]][t].reshape(-1, 3)
            colours = rgb[pixels]
            if self.colour.value == "attention":
                heat = wb.heat(0, 0)
                if heat is not None:
                    lut = overlay.colormap_lut(view.colormap)
                    colours = lut[(overlay.normalise(heat).reshape(-1)[pixels] * 255).astype(np.uint8)]
            if self.cloud is None:
                self.cloud = scene.add_point_cloud(
                    "/front/cloud", points=points, colors=colours, point_size=float(self.size.value)
                )
                scene.add_camera_frustum(
                    "/front/camera",
                    fov=math.radians(cam.fovy),
                    aspect=cam.width / cam.height,
                    scale=0.08,
                    wxyz=cam.wxyz(),
                    position=cam.position,
                    color=(200, 200, 200),
                )
            else:
                self.cloud.points, self.cloud.colors = points, colours
                self.cloud.point_size = float(self.size.value)
        self._trajectories(wb, episode, t)

    def _trajectories(self, wb, episode, t: int) -> None:
        scene = wb.server.scene
        A = wb.models[0].model.config.action_horizon
        hand = episode.state[:, :3]
        paths = {"expert": hand[t : t + A + 1]}
        for m in range(len(wb.models)):
            rec = wb.record(m)
            if rec is not None and t < len(rec["actions"]) and (m == 0 or wb.view.compare):
                paths[m] = lift.chunk_trajectory(hand[t], rec["actions"][t])
        if self.whatif is not None:
            paths["whatif"] = self.whatif
        for name, path in paths.items():
            if len(path) < 2:
                continue
            segments = np.stack([path[:-1], path[1:]], 1).astype(np.float32)
            scene.add_line_segments(f"/trajectory/{name}", segments, colors=COLOURS[name], thickness=0.004)
        for name in ("whatif", 1):
            if name not in paths:
                scene.add_line_segments(
                    f"/trajectory/{name}", np.zeros((1, 2, 3), np.float32), colors=(0, 0, 0), visible=False
                )


def build(wb) -> ScenePanel:
    return ScenePanel(wb)
