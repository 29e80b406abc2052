"""Every camera of the frame with the selected overlay; with compare on, each camera shows the two checkpoints
side by side (same frame, same overlay settings), left the primary, right the compared one."""

from __future__ import annotations

import numpy as np

from workbench.render import DISPLAY_SIZE

GAP = 6  # white pixels between the two checkpoints' images
PANEL_WIDTH = 2 * DISPLAY_SIZE + GAP + 24  # room for the two checkpoints side by side


class CamerasPanel:
    def __init__(self, ui):
        gui = ui.gui
        blank = np.zeros((DISPLAY_SIZE, DISPLAY_SIZE, 3), np.uint8)
        self.names = [m.name for m in ui.models]
        self.cameras = ui.models[0].cameras
        # a panel of its own, docked left: the images get the width, the controls stay on the right
        self.panel = gui.add_panel()
        self.panel.dock_left()
        self.panel.set_width(PANEL_WIDTH)
        with self.panel.add_tab("Cameras"):
            self.images = [
                gui.add_image(blank, label=self._label(cam, False), format="jpeg", jpeg_quality=90)
                for cam in self.cameras
            ]

    def _label(self, cam: str, compare: bool) -> str:
        return f"{cam} · {' | '.join(self.names) if compare else self.names[0]}"

    def show(self, ui, view) -> None:
        compare = view.compare and len(ui.models) > 1
        for cam, image in enumerate(self.images):
            label = self._label(self.cameras[cam], compare)
            if image.label != label:
                image.label = label
            frame = ui.renderer.frame_image(0, cam, view)
            if compare:
                other = ui.renderer.frame_image(1, cam, view)
                gap = np.full((frame.shape[0], GAP, 3), 255, np.uint8)
                frame = np.concatenate([frame, gap, other], axis=1)
            image.image = frame
