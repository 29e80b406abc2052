"""Factor annotation: patch-level object targets, soft skill labels, and state/action normalisation.

Pure functions on numpy arrays. Axis alphabet: T time, V cameras, P patches per camera (row-major raster of
the G x G patch grid, G = image_size // patch_size), K skill classes, D raw state/action dims.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import torch

from guidedvla.errors import UserError

# A patch is "on the object" when the object fills at least half of it: the majority rule, symmetric between
# object and background, so a target patch shows mostly the object (the paper leaves tau open).
DEFAULT_TAU = 0.5
# Below 1e-2 (1 cm, or 1% of a unit action range) a dimension carries no signal worth amplifying; a constant
# dimension normalises to 0 instead of dividing by zero.
DEFAULT_STD_FLOOR = 1e-2
# Coverage is a float32 sum of fractional pixel weights: exactly half a patch can come out as 0.49999997.
COVERAGE_EPS = 1e-6
MODEL_DIM = 32  # pi0 pads state and actions to 32 dims


@dataclasses.dataclass(frozen=True)
class ResizeGeometry:
    """How a source image of (height, width) sits in the square model image: model pixel y equals
    offset_y + y_src * scale_y (likewise x). Stretching gives offsets 0; resize-with-pad (openpi
    `resize_with_pad`) keeps the aspect ratio and centres the resized image between padding."""

    height: int
    width: int
    image_size: int
    scale_y: float
    scale_x: float
    offset_y: int
    offset_x: int

    @property
    def resized_hw(self) -> tuple[int, int]:
        return round(self.height * self.scale_y), round(self.width * self.scale_x)


def resize_geometry(height: int, width: int, image_size: int, pad: bool = False) -> ResizeGeometry:
    if not pad:
        return ResizeGeometry(height, width, image_size, image_size / height, image_size / width, 0, 0)
    ratio = max(width / image_size, height / image_size)  # see openpi image_tools.resize_with_pad
    resized_h, resized_w = int(height / ratio), int(width / ratio)
    offset_y, offset_x = (image_size - resized_h) // 2, (image_size - resized_w) // 2
    return ResizeGeometry(
        height, width, image_size, resized_h / height, resized_w / width, offset_y, offset_x
    )


def _patch_weights(src_len: int, scale: float, offset: int, grid: int, patch_size: int) -> np.ndarray:
    """[grid, src_len]: the fraction of each patch's extent (in source pixels) that each source pixel covers.
    A patch row reaching into padding gets weights summing to less than 1, so padding counts as background."""
    start = (np.arange(grid) * patch_size - offset) / scale  # patch edges in source pixel coordinates
    stop = (np.arange(1, grid + 1) * patch_size - offset) / scale
    pixel = np.arange(src_len)
    overlap = np.minimum(stop[:, None], pixel[None] + 1) - np.maximum(start[:, None], pixel[None])
    return np.clip(overlap, 0, None) / (stop - start)[:, None]


def patch_coverage(mask: np.ndarray, image_size: int, patch_size: int, pad: bool = False) -> np.ndarray:
    """Mean mask coverage of each model patch, [..., P] in [0, 1], from source-resolution masks [..., H, W].

    The model image was resized from the mask's resolution to image_size (stretched, or with padding when
    `pad`); each patch's coverage is the area-weighted mean of the source pixels under it, exact for
    non-integer scales.
    """
    height, width = mask.shape[-2:]
    on = (np.asarray(mask) > 0).astype(np.float32)
    return _area_resample(on, height, width, image_size, patch_size, pad)


def _area_resample(
    cells: np.ndarray, height: int, width: int, image_size: int, patch_size: int, pad: bool
) -> np.ndarray:
    """Mean of `cells` [..., c_h, c_w] (a constant value over each cell's share of a (height, width) frame) under
    each model patch, [..., P], the frame resized to image_size (stretched, or padded when `pad`)."""
    if image_size % patch_size:
        raise UserError(
            f"image_size={image_size} is not a multiple of patch_size={patch_size}; fix the config."
        )
    ch, cw = cells.shape[-2:]
    geometry = resize_geometry(height, width, image_size, pad)
    grid = image_size // patch_size
    # model pixels per cell: the frame's scale times the frame pixels per cell
    rows = _patch_weights(ch, geometry.scale_y * (height / ch), geometry.offset_y, grid, patch_size)  # [G, c_h]
    cols = _patch_weights(cw, geometry.scale_x * (width / cw), geometry.offset_x, grid, patch_size)  # [G, c_w]
    coverage = rows.astype(np.float32) @ cells @ cols.T.astype(np.float32)  # [..., G, G]
    return coverage.reshape(*cells.shape[:-2], grid * grid)


def object_targets(
    coverage: np.ndarray, tau: float = DEFAULT_TAU, labelled: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Binary patch targets m_p = [s_p >= tau] and per-view validity, from coverage [..., V, P].

    A view is unlabelled (valid False, target all zero and to be excluded from the loss) when it has no mask
    (`labelled` False) or when no patch reaches tau: paper appendix, "if the propagated mask is empty for a
    given view/frame (equivalently sum_p m_p = 0) ... we also mark that view/frame as unlabeled".
    """
    target = coverage >= tau - COVERAGE_EPS
    valid = target.any(-1)
    if labelled is not None:
        valid &= labelled
    return target & valid[..., None], valid


def soft_skill_labels(skill_ids: np.ndarray, horizon: int, num_classes: int) -> np.ndarray:
    """Soft skill label of every step t of one episode, [T, K]: the histogram of skill ids over the action
    chunk t .. t+horizon-1, normalised (paper eq. soft_skill_target). Near the episode end the chunk holds
    only the steps that exist, so the histogram is normalised by their number and still sums to 1."""
    ids = np.asarray(skill_ids).reshape(-1).astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= num_classes):
        raise UserError(
            f"skill ids span {ids.min()}..{ids.max()} but num_classes={num_classes}; set num_classes to the "
            "dataset's skill vocabulary size."
        )
    one_hot = np.eye(num_classes, dtype=np.float64)[ids]  # [T, K]
    cumulative = np.concatenate([np.zeros((1, num_classes)), np.cumsum(one_hot, 0)])
    t = np.arange(len(ids))
    end = np.minimum(t + horizon, len(ids))
    counts = cumulative[end] - cumulative[t]
    return (counts / counts.sum(-1, keepdims=True)).astype(np.float32)


NormMode = Literal["mean_std", "quantile"]
# lerobot's NormalizerProcessorStep eps: in QUANTILES mode it replaces the range of a dim whose q99 == q01
QUANTILE_EPS = 1e-8


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """State/action normalisation with zero padding to the model's 32 dims, and its inverse; `mode` says which:

    - "mean_std": `(x - mean) / (std + eps)`, std floored by `from_stats` (openpi's z-score: eps 1e-6, no
      floor), computed in the stats' precision (float64 for openpi's JSON stats, as openpi computes in numpy);
    - "quantile": lerobot's QUANTILES (pi0.5): `2 * (x - q01) / (q99 - q01) - 1`, not clipped; a dim with
      q99 == q01 divides by `eps` (lerobot's 1e-8) instead; float32 stats and arithmetic, as lerobot's.
    """

    mean: np.ndarray | None  # [D] mean_std; None in quantile mode
    std: np.ndarray | None  # [D] mean_std, already floored (from_stats); openpi stats are not, they carry eps
    dim: int = MODEL_DIM
    eps: float = 0.0
    mode: NormMode = "mean_std"
    q01: np.ndarray | None = None  # [D] quantile mode
    q99: np.ndarray | None = None  # [D] quantile mode

    def __post_init__(self):
        needs = {"mean_std": ("mean", "std"), "quantile": ("q01", "q99")}.get(self.mode)
        if needs is None or any(getattr(self, name) is None for name in needs):
            raise ValueError(f"Normalizer mode {self.mode!r} needs its stats {needs or ('mean_std', 'quantile')}")

    @classmethod
    def quantiles(cls, q01: np.ndarray, q99: np.ndarray, dim: int = MODEL_DIM) -> Normalizer:
        """lerobot's QUANTILES normalisation from the 1st and 99th percentiles (float32, eps 1e-8)."""
        q01 = np.asarray(q01, dtype=np.float32).reshape(-1)
        q99 = np.asarray(q99, dtype=np.float32).reshape(-1)
        return cls(None, None, dim, eps=QUANTILE_EPS, mode="quantile", q01=q01, q99=q99)

    @classmethod
    def from_stats(
        cls,
        stats: Mapping[str, Mapping[str, np.ndarray]],
        key: str,
        dim: int = MODEL_DIM,
        std_floor: float = DEFAULT_STD_FLOOR,
        mode: NormMode = "mean_std",
    ) -> Normalizer:
        """From a dataset's stats (`meta/stats.json` as arrays): mean/std (floored) or q01/q99 by `mode`."""
        names = ("mean", "std") if mode == "mean_std" else ("q01", "q99")
        if key not in stats or not set(names) <= set(stats[key]):
            raise UserError(f"meta/stats.json has no {'/'.join(names)} for {key!r}; rewrite the dataset's stats.")
        first = np.asarray(stats[key][names[0]]).reshape(-1)
        if first.size > dim:
            raise UserError(f"{key!r} has {first.size} dims, more than the model's {dim}; use a larger model.")
        if mode == "quantile":
            return cls.quantiles(stats[key]["q01"], stats[key]["q99"], dim)
        mean = np.asarray(stats[key]["mean"], dtype=np.float32).reshape(-1)
        std = np.maximum(np.asarray(stats[key]["std"], dtype=np.float32).reshape(-1), std_floor)
        return cls(mean, std, dim)

    @property
    def size(self) -> int:
        """The raw dims the stats cover."""
        return (self.mean if self.mode == "mean_std" else self.q01).size

    @property
    def dtype(self) -> np.dtype:
        """The stats' precision, in which the arithmetic runs."""
        return np.result_type((self.mean if self.mode == "mean_std" else self.q01).dtype, np.float32)

    def _affine(self, d: int) -> tuple[np.ndarray, np.ndarray]:
        """(offset, divisor) of the first d dims: mean_std's mean and std + eps, quantile's q01 and range."""
        if self.mode == "mean_std":
            scale = self.std + self.std.dtype.type(self.eps) if self.eps else self.std
            return self.mean[:d], scale[:d]
        span = self.q99[:d] - self.q01[:d]
        return self.q01[:d], np.where(span == 0, span.dtype.type(self.eps), span)

    def _forward(self, x: np.ndarray) -> np.ndarray:
        offset, divisor = self._affine(x.shape[-1])
        if self.mode == "mean_std":
            return (x - offset) / divisor
        two, one = x.dtype.type(2), x.dtype.type(1)
        return two * (x - offset) / divisor - one  # lerobot's order of operations, bit for bit

    def _inverse(self, y, offset, divisor):
        if self.mode == "mean_std":
            return y * divisor + offset
        return (y + 1) * divisor / 2 + offset

    def _checked(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=self.dtype)
        if x.shape[-1] > self.size:
            raise UserError(
                f"the data has {x.shape[-1]} dims but the normalisation stats only {self.size}; read the data "
                "the checkpoint was trained on (the same state and action vectors)"
            )
        return x

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """[..., d] raw -> [..., dim] float32 normalised, zero-padded; data with fewer dims than the stats uses
        their first d (openpi cuts the stats to the data); UserError for data with more dims than the stats
        (openpi's Normalize cannot broadcast them either)."""
        x = self._checked(x)
        out = np.zeros((*x.shape[:-1], self.dim), dtype=np.float32)
        out[..., : x.shape[-1]] = self._forward(x)
        return out

    def round_trip(self, x: np.ndarray) -> np.ndarray:
        """[..., d] raw -> normalised and back in the stats' precision (what a pipeline that unnormalises its
        own normalised input returns: openpi's AbsoluteActions adds such a state)."""
        x = self._checked(x)
        return self._inverse(self._forward(x), *self._affine(x.shape[-1]))

    def unnormalize(self, y):
        """[..., dim] normalised (numpy or torch) -> [..., D] raw; the padding dims are dropped."""
        head = y[..., : self.size]
        offset, divisor = self._affine(self.size)
        if not isinstance(head, np.ndarray):
            offset, divisor = torch.as_tensor(offset).to(head), torch.as_tensor(divisor).to(head)
        return self._inverse(head, offset, divisor)


def patch_map_coverage(
    maps: np.ndarray, height: int, width: int, image_size: int, patch_size: int, pad: bool = False
) -> np.ndarray:
    """Coverage [..., P] of each model patch from patch maps [..., g_h, g_w] over a camera frame of (height,
    width): each map cell is a constant value over its share of the frame (the official GuidedVLA columns: 1.0 on
    a 16 x 16 grid's object patches), resampled by area exactly as `patch_coverage` resamples pixels; a map on
    the model's own grid over a square frame comes back unchanged (a padded non-square frame shifts it by the
    padding, as it shifts the pixels)."""
    values = np.clip(np.nan_to_num(np.asarray(maps, np.float32)), 0.0, 1.0)
    return _area_resample(values, height, width, image_size, patch_size, pad)


def views_coverage(
    masks: Sequence[np.ndarray | None],
    length: int,
    image_size: int,
    patch_size: int,
    pad: bool = False,
    patch_map_frames: Sequence[tuple[int, int] | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Coverage [T, V, P] and labelled [V] from per-camera mask stacks [T, H, W] (None: the view has none); a view
    whose `patch_map_frames` entry is its camera's (H, W) holds patch maps [T, g_h, g_w] instead
    (`patch_map_coverage`)."""
    coverage = np.zeros((length, len(masks), (image_size // patch_size) ** 2), dtype=np.float32)
    frames = patch_map_frames or [None] * len(masks)
    for v, (mask, frame) in enumerate(zip(masks, frames, strict=True)):
        if mask is None:
            continue
        if frame is None:
            coverage[:, v] = patch_coverage(mask, image_size, patch_size, pad)
        else:
            coverage[:, v] = patch_map_coverage(mask, *frame, image_size, patch_size, pad)
    return coverage, np.array([m is not None for m in masks])
