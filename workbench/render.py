"""Drawing what the view selects: attention heat over a camera's pixels from the episode record, blended over the
frame with the mask outline and upscaled, for display with a colour bar strip under it that says what the colours
mean; rendered images are kept in an LRU bounded in bytes.

The `Workbench` owns one `Renderer`; the camera panel, the 3D scene and the export ask it for images.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import threading

import numpy as np

from workbench import overlay

# images are upscaled (nearest, by a whole factor) to about these sizes: `frame_image`'s tiles (export, keyframe
# grids) and the camera panel's images (two cameras with their bars fit a 1000 px high window)
TILE_SIZE = 224
DISPLAY_SIZE = 336
RENDER_CACHE_BYTES = 128 << 20  # the LRU's bound: ~350 displayed images (336 px + bar) or ~890 tiles (224 px)


@dataclasses.dataclass(frozen=True)
class ColourBar:
    """What the colours of one displayed image mean: when an overlay is `drawn`, value `lo` (x uniform) is the
    colormap's start and `hi` its end (the range `overlay.normalise` applied to this frame); `caption` says which
    heads and scale, or why nothing is drawn."""

    colormap: str
    mode: str
    lo: float
    hi: float
    caption: str
    drawn: bool

    @property
    def ticks(self) -> list[tuple[float, str]]:
        return overlay.bar_ticks(self.lo, self.hi) if self.drawn else []

    def strip(self, width: int) -> np.ndarray:
        """The bar as an RGB strip [overlay.BAR_HEIGHT, width, 3]."""
        return overlay.colour_bar(width, self.colormap, self.lo, self.hi, self.caption)


@dataclasses.dataclass(frozen=True)
class Displayed:
    """A camera image as the panel shows it: the upscaled frame over its colour bar strip, and that bar."""

    image: np.ndarray
    bar: ColourBar


class Renderer:
    """Heat maps and display images of the workbench `wb`'s records (read through `wb.record`)."""

    def __init__(self, wb):
        self.wb = wb
        self._images: collections.OrderedDict[tuple, tuple] = collections.OrderedDict()  # key: (value, bytes)
        self._bytes = 0  # of the values kept, at most RENDER_CACHE_BYTES
        self._lock = threading.Lock()
        self.stats = {"hits": 0, "misses": 0}

    def heat(self, m: int, cam: int, view) -> np.ndarray | None:
        """The selected attention over camera slot `cam`'s source pixels [H, W] for the view's frame, in units
        of the uniform share of a patch (depth token), or None when the frame is not analysed yet or the selection
        has nothing on this camera."""
        wb = self.wb
        handle, rec = wb.models[m], wb.record(m, view.episode)
        if rec is None or not wb.analysed(m, view.episode, view.frame):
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

    def _overlaid(self, m: int, cam: int, view) -> tuple[np.ndarray, ColourBar]:
        """Camera slot `cam`'s RGB at source size with the overlay and mask outline, and what its colours mean."""
        wb = self.wb
        name = wb.models[m].cameras[cam]
        episode = wb.episode(view.episode)
        rgb = episode.cameras[name][view.frame]
        bar = functools.partial(ColourBar, view.colormap, view.normalise)
        shown = bar(0.0, 0.0, "overlay off", False)
        if view.show_overlay and not wb.analysed(m, view.episode, view.frame):
            shown = bar(0.0, 0.0, "no overlay yet: frame not analysed", False)
        elif view.show_overlay:
            heat = self.heat(m, cam, view)
            if heat is None:
                shown = bar(0.0, 0.0, f"no {view.group}-head attention on this camera", False)
            else:
                lo, hi = overlay.value_range(heat, view.normalise)
                scale = "this frame's min to max" if view.normalise == "frame" else "absolute"
                flat = "" if hi > lo else f", flat: {lo:.3g} everywhere"
                shown = bar(lo, hi, f"{view.group} heads, x uniform share ({scale}){flat}", True)
                rgb = overlay.blend(rgb, overlay.normalise(heat, view.normalise), view.colormap, view.opacity)
        if view.show_mask and name in episode.masks:
            rgb = overlay.draw_outline(rgb, episode.masks[name][view.frame])
        return rgb, shown

    def _cached(self, key: tuple, make):
        """The value kept under `key`, or `make()` kept there (the oldest dropped past RENDER_CACHE_BYTES)."""
        with self._lock:
            if key in self._images:
                self._images.move_to_end(key)
                self.stats["hits"] += 1
                return self._images[key][0]
        self.stats["misses"] += 1
        value = make()
        size = (value.image if isinstance(value, Displayed) else value).nbytes
        with self._lock:
            if key not in self._images:
                self._images[key] = (value, size)
                self._bytes += size
            while self._bytes > RENDER_CACHE_BYTES and len(self._images) > 1:
                self._bytes -= self._images.popitem(last=False)[1][1]
        return value

    def _key(self, m: int, cam: int, view) -> tuple:
        """Everything an image of model m's camera slot `cam` depends on."""
        name = self.wb.models[m].cameras[cam]
        analysed = self.wb.analysed(m, view.episode, view.frame)
        key = (m, view.episode, view.frame, name, view.show_mask, view.show_overlay and analysed)
        return key + (view.overlay_key() if view.show_overlay else ())

    def frame_image(self, m: int, cam: int, view) -> np.ndarray:
        """Camera slot `cam`'s tile for model m: RGB, overlay, mask outline, upscaled to about TILE_SIZE (cached)."""

        def make():
            rgb = self._overlaid(m, cam, view)[0]
            return overlay.upscale(rgb, max(1, TILE_SIZE // max(rgb.shape[:2])))

        return self._cached(self._key(m, cam, view) + ("tile",), make)

    def display(self, m: int, cam: int, view) -> Displayed:
        """What the camera panel shows of camera slot `cam` for model m: the frame upscaled to about
        DISPLAY_SIZE over its colour bar strip (cached)."""

        def make():
            rgb, bar = self._overlaid(m, cam, view)
            image = overlay.upscale(rgb, max(1, DISPLAY_SIZE // max(rgb.shape[:2])))
            return Displayed(np.concatenate([image, bar.strip(image.shape[1])], 0), bar)

        return self._cached(self._key(m, cam, view) + ("display",), make)
