"""Drawing what the view selects: attention heat over a camera's pixels from the episode record, blended over the
frame with the mask outline and upscaled for display; rendered images are kept in a bounded LRU.

The `Workbench` owns one `Renderer`; the camera panel, the 3D scene and the export ask it for images.
"""

from __future__ import annotations

import collections
import math
import threading

import numpy as np

from workbench import overlay

DISPLAY_SIZE = 224  # camera images are shown upscaled (nearest) to about this size
RENDER_CACHE = 400  # rendered images kept (150 KB each at 224 px): two cameras x two checkpoints x 100 frames


class Renderer:
    """Heat maps and display images of the workbench `wb`'s records (read through `wb.record`)."""

    def __init__(self, wb):
        self.wb = wb
        self._images: collections.OrderedDict[tuple, np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.stats = {"hits": 0, "misses": 0}

    def heat(self, m: int, cam: int, view) -> np.ndarray | None:
        """The selected attention over camera slot `cam`'s source pixels [H, W] for the view's frame, in units
        of the uniform share of a patch (depth token), or None when the frame is not analysed yet or the selection
        has nothing on this camera."""
        wb = self.wb
        handle, rec = wb.models[m], wb.record(m, view.episode)
        if rec is None or view.frame >= rec.num_frames:
            return None
        episode = wb.episode(view.episode)
        H, W = episode.cameras[handle.cameras[cam]].shape[1:3]
        if view.layer != "mean" and int(view.layer) not in rec.layers:
            return None  # a compared checkpoint of another size may not have this layer
        layers = handle.layers if view.layer == "mean" else (int(view.layer),)
        rows = rec.rows(layers)
        heads = handle.heads(view.group)
        if view.head != "mean":
            if int(view.head) not in heads:
                return None
            heads = (int(view.head),)
        step = min(view.step, rec.num_steps - 1)
        if view.group == "depth" and rec.depth_attn is not None:
            if cam != 0:
                return None  # the depth heads read the front camera's depth features only
            tokens = rec.depth_attn[view.frame, step][rows][:, list(heads)].astype(np.float32).mean((0, 1))
            feat_h, _ = handle.depth_feature_shape
            stride = handle.image_size // feat_h
            grid = math.isqrt(
                len(tokens)
            )  # square token grids: the tiny encoder's depth_grid, DA3's merged patches
            # depth attention sums to 1 over the Td tokens: x Td is "x uniform"
            return overlay.depth_tokens_to_pixels(
                tokens * len(tokens), grid, handle.image_size, stride, H, W, handle.processor.pad_images
            )
        patches = rec.attn[view.frame, step][rows][:, list(heads), cam].astype(np.float32).mean((0, 1))
        index = overlay.patch_index_map(
            H, W, handle.image_size, handle.patch_size, handle.processor.pad_images
        )
        return overlay.patches_to_pixels(patches * len(patches), index)

    def frame_image(self, m: int, cam: int, view) -> np.ndarray:
        """The displayed image of camera slot `cam` for model m: RGB, overlay, mask outline, upscaled (cached)."""
        wb = self.wb
        name = wb.models[m].cameras[cam]
        analysed = wb.analysed(m, view.episode, view.frame)
        key = (m, view.episode, view.frame, name, view.show_mask, view.show_overlay and analysed)
        key += view.overlay_key() if view.show_overlay else ()
        with self._lock:
            if key in self._images:
                self._images.move_to_end(key)
                self.stats["hits"] += 1
                return self._images[key]
        self.stats["misses"] += 1
        episode = wb.episode(view.episode)
        rgb = episode.cameras[name][view.frame]
        if view.show_overlay:
            heat = self.heat(m, cam, view)
            if heat is not None:
                rgb = overlay.blend(rgb, overlay.normalise(heat, view.normalise), view.colormap, view.opacity)
        if view.show_mask and name in episode.masks:
            rgb = overlay.draw_outline(rgb, episode.masks[name][view.frame])
        image = overlay.upscale(rgb, max(1, DISPLAY_SIZE // rgb.shape[0]))
        with self._lock:
            self._images[key] = image
            while len(self._images) > RENDER_CACHE:
                self._images.popitem(last=False)
        return image
