"""Every camera of the frame with the selected overlay and, under each image, a colour bar with the values (x the
uniform share) its colours stand for; with compare on, each camera shows the two checkpoints side by side (same
frame, same overlay settings, each with its own bar), left the primary, right the compared one."""

from __future__ import annotations

import numpy as np

from workbench.overlay import BAR_HEIGHT
from workbench.render import DISPLAY_SIZE

GAP = 6  # white pixels between the two checkpoints' images
MARGIN = 24  # the panel's padding around its images
SINGLE_WIDTH = DISPLAY_SIZE + MARGIN
COMPARE_WIDTH = 2 * DISPLAY_SIZE + GAP + MARGIN  # room for the two checkpoints side by side


class CamerasPanel:
    def __init__(self, ui):
        gui = ui.gui
        blank = np.zeros((DISPLAY_SIZE + BAR_HEIGHT, DISPLAY_SIZE, 3), np.uint8)
        self.names = [m.name for m in ui.models]
        self.cameras = ui.models[0].cameras
        self.bars: list[list] = [[] for _ in self.cameras]  # per camera, the `ColourBar` of each image shown
        # a panel of its own, docked left: the images get the width, the controls stay on the right; it widens
        # for compare mode and narrows back
        self.panel = gui.add_panel()
        self.panel.dock_left()
        self.width = SINGLE_WIDTH
        self.panel.set_width(self.width)
        with self.panel.add_tab("Cameras"):
            self.images = [
                gui.add_image(blank, label=self._label(cam, False), format="jpeg", jpeg_quality=90)
                for cam in self.cameras
            ]

    def _label(self, cam: str, compare: bool) -> str:
        return f"{cam} · {' | '.join(self.names) if compare else self.names[0]}"

    def show(self, ui, view) -> None:
        compare = view.compare and len(ui.models) > 1
        width = COMPARE_WIDTH if compare else SINGLE_WIDTH
        if width != self.width:
            self.width = width
            self.panel.set_width(width)
        for cam, image in enumerate(self.images):
            label = self._label(self.cameras[cam], compare)
            if image.label != label:
                image.label = label
            shown = [ui.renderer.display(m, cam, view) for m in range(2 if compare else 1)]
            frame = shown[0].image
            if compare:
                gap = np.full((frame.shape[0], GAP, 3), 255, np.uint8)
                frame = np.concatenate([frame, gap, shown[1].image], axis=1)
            self.bars[cam] = [s.bar for s in shown]
            image.image = frame
