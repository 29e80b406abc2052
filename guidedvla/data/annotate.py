"""Factor annotation: patch-level object targets, soft skill labels, and state/action normalisation.

Pure functions on numpy arrays. Axis alphabet: T time, V cameras, P patches per camera (row-major raster of
the G x G patch grid, G = image_size // patch_size), K skill classes, D raw state/action dims.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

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
    if image_size % patch_size:
        raise UserError(
            f"image_size={image_size} is not a multiple of patch_size={patch_size}; fix the config."
        )
    height, width = mask.shape[-2:]
    geometry = resize_geometry(height, width, image_size, pad)
    grid = image_size // patch_size
    rows = _patch_weights(height, geometry.scale_y, geometry.offset_y, grid, patch_size)  # [G, H]
    cols = _patch_weights(width, geometry.scale_x, geometry.offset_x, grid, patch_size)  # [G, W]
    on = (np.asarray(mask) > 0).astype(np.float32)
    coverage = rows.astype(np.float32) @ on @ cols.T.astype(np.float32)  # [..., G, G]
    return coverage.reshape(*mask.shape[:-2], grid * grid)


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


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """Mean/std normalisation with a std floor and zero padding to the model's 32 dims, and its inverse.
    `eps` is added to std (openpi's z-score: `(x - mean) / (std + 1e-6)`, no floor); the arithmetic runs in the
    stats' precision (float64 for openpi's JSON stats, as openpi computes in numpy)."""

    mean: np.ndarray  # [D]
    std: np.ndarray  # [D], already floored (from_stats); openpi stats are not, they carry eps
    dim: int = MODEL_DIM
    eps: float = 0.0

    @classmethod
    def from_stats(
        cls,
        stats: Mapping[str, Mapping[str, np.ndarray]],
        key: str,
        dim: int = MODEL_DIM,
        std_floor: float = DEFAULT_STD_FLOOR,
    ) -> Normalizer:
        if key not in stats or not {"mean", "std"} <= set(stats[key]):
            raise UserError(f"meta/stats.json has no mean/std for {key!r}; rewrite the dataset's stats.")
        mean = np.asarray(stats[key]["mean"], dtype=np.float32).reshape(-1)
        std = np.maximum(np.asarray(stats[key]["std"], dtype=np.float32).reshape(-1), std_floor)
        if mean.size > dim:
            raise UserError(f"{key!r} has {mean.size} dims, more than the model's {dim}; use a larger model.")
        return cls(mean, std, dim)

    @property
    def scale(self) -> np.ndarray:
        """The divisor of the z-score: std + eps."""
        return self.std + self.std.dtype.type(self.eps) if self.eps else self.std

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """[..., d] raw -> [..., dim] float32 normalised, zero-padded; data with fewer dims than the stats uses
        their first d (openpi cuts the stats to the data); UserError for data with more dims than the stats
        (openpi's Normalize cannot broadcast them either)."""
        x = np.asarray(x, dtype=np.result_type(self.mean.dtype, np.float32))
        d = x.shape[-1]
        if d > self.mean.size:
            raise UserError(
                f"the data has {d} dims but the normalisation stats only {self.mean.size}; read the data the "
                "checkpoint was trained on (the same state and action vectors)"
            )
        out = np.zeros((*x.shape[:-1], self.dim), dtype=np.float32)
        out[..., :d] = (x - self.mean[:d]) / self.scale[:d]
        return out

    def unnormalize(self, y):
        """[..., dim] normalised (numpy or torch) -> [..., D] raw; the padding dims are dropped."""
        head = y[..., : self.mean.size]
        if isinstance(head, np.ndarray):
            return head * self.scale + self.mean
        return head * torch.as_tensor(self.scale).to(head) + torch.as_tensor(self.mean).to(head)


def views_coverage(
    masks: Sequence[np.ndarray | None], length: int, image_size: int, patch_size: int, pad: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Coverage [T, V, P] and labelled [V] from per-camera mask stacks [T, H, W] (None: the view has none)."""
    coverage = np.zeros((length, len(masks), (image_size // patch_size) ** 2), dtype=np.float32)
    for v, mask in enumerate(masks):
        if mask is not None:
            coverage[:, v] = patch_coverage(mask, image_size, patch_size, pad)
    return coverage, np.array([m is not None for m in masks])
