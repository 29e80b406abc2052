"""The model side of the workbench: a loaded checkpoint bound to the dataset it reads. Everything the panels draw
comes from the probes' one extraction (`probes.extract.EpisodeRecord`, cached in the session): the overlays,
compare, the 3D action paths, the skill timeline, the linear skill probe and t-SNE, so a number on the page is the
number the probe report gives for the same checkpoint, episode, frame and denoising step.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.capture import Intervention
from guidedvla.config import HEAD_GROUPS
from guidedvla.data.batches import FrameDataset
from guidedvla.demo import resolve
from guidedvla.model import Pi0Model
from guidedvla.model.depth import stack_layer_features
from guidedvla.processor import Processor
from probes import extract
from probes.grounding import head_groups, object_mass_by_view, probe_layers
from workbench.source import DatasetSource

ONE_FRAME_PARAMS = 500_000_000  # a model this big is analysed one frame per batch (`ModelHandle.spec`)


@dataclasses.dataclass
class ModelHandle:
    """A loaded checkpoint (one model object per checkpoint per process) and the dataset as it reads it."""

    name: str
    path: Path
    model: Pi0Model
    frames: FrameDataset  # the dataset through the checkpoint's processor (probes.extract.open_frames)

    @property
    def processor(self) -> Processor:
        return extract.frames_processor(self.frames)

    @property
    def cameras(self) -> list[str]:
        """Dataset camera short names filling the model's camera slots, in order."""
        return list(self.processor.cameras)

    @property
    def layers(self) -> tuple[int, ...]:
        """The layers a group summary is taken over: the guided layers (for a plain pi0 the same third quartile,
        so two models compare on the same layers)."""
        return probe_layers(self.model.guidance, self.model.config.expert.depth)

    @functools.cached_property
    def spec(self) -> extract.ExtractSpec:
        """What the workbench records: every denoising step of the guided layers (the report's default spec but
        for the layers; a session the report filled with every layer serves it, `extract.cached_episode`). A big
        model runs one frame per batch: a frame on screen then waits for itself alone (about 80 s for a pi0 on a
        2-core CPU, not 8 frames' 10 minutes), and batching gains a model of that size little."""
        big = sum(p.numel() for p in self.model.parameters()) >= ONE_FRAME_PARAMS
        return extract.ExtractSpec(layers=self.layers, batch_size=1 if big else 8)

    @functools.cached_property
    def depth_feature_shape(self) -> tuple[int, int] | None:
        """(h, w) of the depth encoder's feature map for a model image (None without depth heads); once per
        checkpoint, not per drawn frame."""
        if not self.model.guidance.uses_depth:
            return None
        images = torch.zeros(1, 3, self.image_size, self.image_size)
        with torch.no_grad():
            if self.model.uses_da3:  # per feature layer [B, P, C] on DA3's square patch grid
                feats = stack_layer_features(self.model.depth_module.features(images))
            else:
                feats = self.model.depth_encoder.features(images)
        return int(feats.shape[-2]), int(feats.shape[-1])

    @functools.cached_property
    def missing(self) -> dict[str, str]:
        """The annotations the dataset lacks for this checkpoint's cameras ("object", "skill", "depth"), each
        with the sentence the panels that need it show (`probes.extract.missing_labels`)."""
        return extract.missing_labels(self.frames.source, self.frames.cameras)

    @property
    def image_size(self) -> int:
        return self.model.config.vision.image_size

    @property
    def patch_size(self) -> int:
        return self.model.config.vision.patch_size

    def heads(self, group: str) -> tuple[int, ...]:
        """Head indices of a group ("all" or one of object / skill / depth / free): the report's partition
        (`probes.grounding.head_groups`), so the overlay of a group and its numbers cover the same heads."""
        N = self.model.config.expert.num_heads
        if group == "all":
            return tuple(range(N))
        return tuple(h for h, g in enumerate(head_groups(self.model.guidance, N)) if g == group)

    @property
    def groups(self) -> list[str]:
        g = self.model.guidance
        have = {"object": g.uses_object, "skill": g.uses_skill, "depth": g.uses_depth, "free": True}
        return [name for name in HEAD_GROUPS if have[name] or not g.enabled] + ["all"]

    @property
    def describe(self) -> str:
        g = self.model.guidance
        return f"{self.name}: {g.variant}, expert layers {list(self.layers)}"


def load_model(
    path: str | Path,
    source: DatasetSource,
    name: str | None = None,
    tokenizer: str | Path | None = None,
    device=None,
    dtype=None,
) -> ModelHandle:
    """Load a safetensors checkpoint (`demo:NAME` resolves; an official GuidedVLA folder with its SentencePiece
    `tokenizer`, `load_checkpoint`) on `device` in `dtype` (`guidedvla.devices`; default cpu, float32) and fit
    it to `source` through its processor (UserError when it cannot read the dataset)."""
    model = extract.load_model(None, path, tokenizer, device, dtype)
    path = resolve(path).expanduser().resolve()
    return ModelHandle(
        name=name or path.stem, path=path, model=model, frames=extract.open_frames(source.dataset, model)
    )


def depth_stats(handle: ModelHandle, episode: int, max_frames: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std of the depth encoder's features over up to `max_frames` frames of the episode:
    the noise statistics of a depth mix that carries no trace of the one frame it is applied to."""
    mean, std = extract.depth_feature_stats(handle.model, handle.frames, [episode], max_frames)
    return torch.tensor(mean), torch.tensor(std)


def sample(
    handle: ModelHandle, episode: int, frames: Sequence[int], intervene: Sequence[Intervention] = ()
) -> np.ndarray:
    """The action chunks [B, A, D] (dataset units) sampled with the record's noise, under `intervene`."""
    return extract.sample(handle.model, handle.frames, episode, frames, intervene, seed=handle.spec.seed)


def frame_object_mass(
    rec: extract.EpisodeRecord, handle: ModelHandle, t: int, step: int
) -> np.ndarray | None:
    """[V] the object heads' mass inside the mask on each camera at frame t (sums to the paper's m), mean over
    the guided layers; None for a frame without a valid mask (the loss's rule) or a model without object
    heads in those layers."""
    record = rec.at(min(step, rec.num_steps - 1))
    if not record.object_valid[t].any():
        return None
    rows = record.rows(handle.layers)
    heads = [h for h in handle.heads("object") if record.attn_heads[rows, h].all()]
    if not heads:
        return None
    return object_mass_by_view(record, slice(t, t + 1))[0, rows][:, heads].mean((0, 1))


def skill_probs(rec: extract.EpisodeRecord, step: int) -> np.ndarray | None:
    """[T, C] the skill head's distribution per frame at denoising `step` (the last recorded one if the record
    holds fewer), or None without a skill head."""
    if rec.skill_logits is None:
        return None
    logits = rec.skill_logits[:, min(step, rec.num_steps - 1)]
    return torch.softmax(torch.from_numpy(logits).float(), -1).numpy()
