"""Overlays: patch grids and depth-token grids mapped back to source pixels exactly, colormaps, mask outlines.

The model sees each camera resized to S x S (stretched, or with padding; `annotate.resize_geometry`) and cut
into a G x G raster of patches (P = G^2, `KeyLayout` order). A source pixel belongs to the patch that contains
its centre in model coordinates; pixels whose centre falls into padding belong to no patch (value 0). The depth
heads' Td = g x g tokens come from the depth encoder's feature map (stride s over the model image), area-pooled
to 2g x 2g and merged 2 x 2 (`TokenMerging2D`); a token's weight is spread over the feature cells its pooling
averaged, in the pooling's own proportions, then over the pixels of those cells. A colour bar strip says what the
colours of a frame's overlay mean, in the units the heat maps are in (x the uniform share).
"""

from __future__ import annotations

import functools

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from guidedvla.data.annotate import resize_geometry

COLORMAPS = ("viridis", "magma", "inferno", "turbo")
ABSOLUTE_SATURATION = 4.0  # "absolute" overlays saturate at 4x the uniform share
BAR_HEIGHT = 40  # pixels of the colour bar strip: caption, gradient with tick marks, tick values
BAR_TICKS = 5


@functools.cache
def colormap_lut(name: str) -> np.ndarray:
    """uint8 [256, 3] lookup table of matplotlib's colormap `name`."""
    if name not in COLORMAPS:
        raise ValueError(f"unknown colormap {name!r}; choose one of {COLORMAPS}")
    from matplotlib import colormaps

    return (colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).round().astype(np.uint8)


@functools.lru_cache(maxsize=64)
def patch_index_map(
    height: int, width: int, image_size: int, patch_size: int, pad: bool = False
) -> np.ndarray:
    """int [H, W]: the patch (raster index into the G x G grid) under each source pixel's centre, -1 where the
    centre lies in padding (outside the resized image)."""
    geometry = resize_geometry(height, width, image_size, pad)
    grid = image_size // patch_size
    h, w = geometry.resized_hw

    def axis(n: int, scale: float, offset: int, extent: int) -> np.ndarray:
        centre = offset + (np.arange(n) + 0.5) * scale  # model coordinates of source pixel centres
        cell = np.floor(centre / patch_size).astype(np.int64)
        inside = (centre >= offset) & (centre < offset + extent) & (cell >= 0) & (cell < grid)
        return np.where(inside, cell, -1)

    rows = axis(height, geometry.scale_y, geometry.offset_y, h)
    cols = axis(width, geometry.scale_x, geometry.offset_x, w)
    index = rows[:, None] * grid + cols[None, :]
    index[(rows[:, None] < 0) | (cols[None, :] < 0)] = -1
    index.setflags(write=False)
    return index


def patches_to_pixels(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Patch values [..., P] -> per-pixel values [..., H, W] through a `patch_index_map` (0 in padding)."""
    values = np.asarray(values, np.float32)
    padded = np.concatenate([values, np.zeros((*values.shape[:-1], 1), np.float32)], -1)
    return padded[..., np.where(index < 0, values.shape[-1], index)]


def _adaptive_pool_weights(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in]: torch adaptive_avg_pool1d as a matrix (bin i averages [floor(i*n/m), ceil((i+1)*n/m)))."""
    weights = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        lo, hi = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        weights[i, lo:hi] = 1.0 / (hi - lo)
    return weights


@functools.lru_cache(maxsize=16)
def depth_token_cells(feat_h: int, feat_w: int, grid: int) -> np.ndarray:
    """[g*g, h, w]: how much each depth-encoder feature cell contributes to each merged depth token (each
    token's weights sum to 1). Token (r, c) merges pooled cells (2r..2r+1, 2c..2c+1) of the 2g x 2g pool."""
    wy = _adaptive_pool_weights(feat_h, 2 * grid)  # [2g, h]
    wx = _adaptive_pool_weights(feat_w, 2 * grid)
    ty = 0.5 * (wy[0::2] + wy[1::2])  # [g, h]
    tx = 0.5 * (wx[0::2] + wx[1::2])
    cells = ty[:, None, :, None] * tx[None, :, None, :]  # [g, g, h, w]
    return cells.reshape(grid * grid, feat_h, feat_w).astype(np.float32)


def depth_tokens_to_pixels(
    values: np.ndarray,
    grid: int,
    image_size: int,
    feature_stride: int,
    height: int,
    width: int,
    pad: bool = False,
) -> np.ndarray:
    """Depth-token values [Td] -> a per-source-pixel map [H, W]: token -> feature cells (pooling weights,
    normalised to the cell's share) -> model pixels (each feature cell covers stride x stride pixels) -> source
    pixels (by pixel centre, as for patches)."""
    feat = -(-image_size // feature_stride)
    cell_map = np.tensordot(np.asarray(values, np.float32), depth_token_cells(feat, feat, grid), axes=1)
    index = patch_index_map(height, width, image_size, feature_stride, pad)
    return patches_to_pixels(cell_map.reshape(-1), index)


def value_range(heat: np.ndarray, mode: str = "frame") -> tuple[float, float]:
    """The heat values (x uniform) that `normalise` maps to 0 and to 1: this frame's min and max ("frame"), or 0
    and `ABSOLUTE_SATURATION` ("absolute")."""
    if mode == "absolute":
        return 0.0, ABSOLUTE_SATURATION
    heat = np.nan_to_num(np.asarray(heat, np.float32))
    return float(heat.min()), float(heat.max())


def normalise(heat: np.ndarray, mode: str = "frame") -> np.ndarray:
    """Scale a heat map to [0, 1]. `heat` is in units of the uniform share (1 = what a token would get if the
    attention were spread evenly): "frame" stretches this frame's own min..max (where attention concentrates),
    "absolute" saturates at 4x uniform (comparable across frames, heads and checkpoints); `value_range` says
    which values became 0 and 1."""
    heat = np.nan_to_num(np.asarray(heat, np.float32))
    lo, hi = value_range(heat, mode)
    return np.clip((heat - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(heat)


def bar_ticks(lo: float, hi: float, n: int = BAR_TICKS) -> list[tuple[float, str]]:
    """(value, label) of the colour bar's ticks: `n` evenly from lo to hi (one when the frame is flat)."""
    values = [lo] if hi <= lo else np.linspace(lo, hi, n).tolist()
    return [(v, f"{v:.3g}") for v in values]


@functools.cache
def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=11)


@functools.lru_cache(maxsize=64)
def colour_bar(width: int, colormap: str, lo: float, hi: float, caption: str) -> np.ndarray:
    """RGB uint8 [BAR_HEIGHT, width, 3], read-only: `caption` over the colormap's gradient from value lo (left)
    to hi (right), with `bar_ticks` marked and labelled; lo >= hi (no overlay, or a flat frame) draws the caption
    alone. Kept for the same arguments (an absolute scale's bar is the same on every frame: text costs ~4 ms)."""
    canvas = Image.new("RGB", (width, BAR_HEIGHT), "white")
    draw, font = ImageDraw.Draw(canvas), _font()
    draw.text((4, 1), caption, fill="black", font=font)
    if hi > lo:
        x0, x1 = 6, width - 6  # the gradient spans columns x0..x1-1
        gradient = colormap_lut(colormap)[np.linspace(0, 255, x1 - x0).round().astype(int)]
        canvas.paste(Image.fromarray(np.repeat(gradient[None], 10, 0)), (x0, 15))
        for v, label in bar_ticks(lo, hi):
            x = x0 + round((v - lo) / (hi - lo) * (x1 - x0 - 1))
            draw.line([(x, 25), (x, 27)], fill="black")
            half = draw.textlength(label, font=font) / 2
            draw.text((min(max(x - half, 1), width - 1 - 2 * half), 27), label, fill="black", font=font)
    bar = np.asarray(canvas)
    bar.setflags(write=False)
    return bar


def blend(rgb: np.ndarray, heat01: np.ndarray, colormap: str = "inferno", opacity: float = 0.6) -> np.ndarray:
    """RGB uint8 [H, W, 3] with a [0, 1] heat map painted over it (alpha = opacity * heat, so low attention stays
    see-through)."""
    lut = colormap_lut(colormap)
    heat01 = np.clip(heat01, 0, 1)
    colours = lut[(heat01 * 255).astype(np.uint8)].astype(np.float32)
    alpha = (opacity * heat01)[..., None]
    return (rgb.astype(np.float32) * (1 - alpha) + colours * alpha).round().astype(np.uint8)


def outline(mask: np.ndarray) -> np.ndarray:
    """bool [H, W]: mask pixels with a 4-neighbour outside the mask (the mask's inner boundary)."""
    m = np.asarray(mask) > 0
    padded = np.pad(m, 1, constant_values=False)
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return m & ~inner


def draw_outline(rgb: np.ndarray, mask: np.ndarray, colour=(0, 255, 120)) -> np.ndarray:
    out = rgb.copy()
    out[outline(mask)] = colour
    return out


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour integer upscaling (so patch edges stay crisp in the browser)."""
    if factor == 1:
        return image
    return np.repeat(np.repeat(image, factor, 0), factor, 1)
