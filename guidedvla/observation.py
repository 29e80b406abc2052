"""What the policy sees: the model-facing observation and the guidance targets of one batch.

Axis alphabet used throughout the package: B batch, V cameras, C channels, H/W pixels, L language tokens,
P image patches per camera, K skill classes. Images are channels-first floats in [-1, 1] (the pi0 convention);
state is padded to the model's action dim (32) and normalised outside the model.
"""

from __future__ import annotations

import dataclasses

import torch

from guidedvla.errors import UserError


def require_finite(value: torch.Tensor, what: str, fix: str) -> None:
    """UserError naming `what` (and saying `fix`) when the float tensor `value` holds a NaN or an infinity."""
    if not value.is_floating_point():
        return
    # a NaN or an infinity makes the sum non-finite, so a finite sum clears the tensor at a fraction of an
    # element-wise check's cost (26x on 50M floats here); a sum that overflowed is checked element by element
    total = value.sum(dtype=torch.float32 if value.element_size() < 4 else None)
    if not bool(torch.isfinite(total)) and not bool(torch.isfinite(value).all()):
        raise UserError(f"{what} holds NaN or infinite values; {fix}")


@dataclasses.dataclass
class Observation:
    """A batch of model inputs. A camera with `image_masks[b, v] == False` is ignored by the model (pi0 pads
    missing cameras this way); language is right-padded and `token_masks` is False on padding."""

    images: torch.Tensor  # [B, V, C, H, W] float in [-1, 1]
    image_masks: torch.Tensor  # [B, V] bool
    tokens: torch.Tensor  # [B, L] int64
    token_masks: torch.Tensor  # [B, L] bool
    state: torch.Tensor  # [B, 32] float

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    def check_finite(self) -> None:
        """UserError naming the first field (images, state) that holds a NaN or an infinity: the model would
        turn it into an all-NaN action chunk."""
        for f in dataclasses.fields(self):
            require_finite(
                getattr(self, f.name),
                f"observation.{f.name}",
                "check the camera frames and robot state fed in",
            )

    def to(self, device: torch.device | str) -> Observation:
        return Observation(**{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)})

    def index(self, rows: slice | torch.Tensor) -> Observation:
        return Observation(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})


@dataclasses.dataclass
class GuidanceTargets:
    """Per-sample supervision for the guided heads.

    object_maps: [B, V, P] patch-level object target in [0, 1] (mean mask coverage >= tau, already thresholded
      or soft), camera-major, patch raster order. object_valid: [B, V] True where that view has a labelled,
      non-empty mask; an unlabelled view is excluded from the loss, never treated as a zero target.
    skill_soft: [B, K] soft skill label (histogram of skill ids over the action chunk, sums to 1).
    """

    object_maps: torch.Tensor | None = None
    object_valid: torch.Tensor | None = None
    skill_soft: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> GuidanceTargets:
        return GuidanceTargets(
            **{
                f.name: (None if getattr(self, f.name) is None else getattr(self, f.name).to(device))
                for f in dataclasses.fields(self)
            }
        )
