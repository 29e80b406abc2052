"""Every camera of the frame, with the selected overlay; a second row for the compared checkpoint."""

from __future__ import annotations

import numpy as np

from workbench.state import DISPLAY_SIZE


class CamerasPanel:
    def __init__(self, wb):
        gui = wb.server.gui
        blank = np.zeros((DISPLAY_SIZE, DISPLAY_SIZE, 3), np.uint8)
        self.rows = []
        for m, handle in enumerate(wb.models):
            with gui.add_folder(f"Cameras · {handle.name}", visible=m == 0) as folder:
                images = [
                    gui.add_image(blank, label=f"{cam} · {handle.name}", format="jpeg", jpeg_quality=90)
                    for cam in handle.cameras
                ]
            self.rows.append((folder, images))

    def show(self, wb, view) -> None:
        for m, (folder, images) in enumerate(self.rows):
            visible = m == 0 or view.compare
            if folder.visible != visible:
                folder.visible = visible
            if not visible:
                continue
            for cam, image in enumerate(images):
                image.image = wb.frame_image(m, cam, view)
