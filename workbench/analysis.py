"""The model side of the workbench: a loaded checkpoint, the observation of a frame, and the per-episode record
the panels draw from (computed once per (checkpoint, dataset, episode) and cached in the session).

Per frame t the record holds, over the captured denoising steps k and the analysed expert layers l
(the guided layers; for a plain pi0 the same third quartile, so two models compare on the same layers):

    image_attn   [T, K, L, N, V, P]  mean over the action queries of each head's attention on camera v patch p
                                     (float16; heads that attend only depth tokens are 0 here)
    depth_attn   [T, K, L, Nd, Td]   depth heads' mean attention over the depth tokens (depth variants, float16)
    skill_probs  [T, K, C]           softmax of the skill head's logits (skill variants)
    head_out     [T, L, N, H]        per-head outputs at the last step, mean over the action queries
    actions      [T, A, D]           the sampled action chunk, un-normalised to the dataset's units
Noise is fixed per frame (seed = frame index), so reruns and "what if" edits compare like with like.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.capture import Capture, Intervention
from guidedvla.checkpoint import load_checkpoint
from guidedvla.config import HEAD_GROUPS, third_quartile_layers
from guidedvla.data.annotate import Normalizer
from guidedvla.data.batches import resize_frames
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.depth import channel_stats
from guidedvla.observation import Observation
from guidedvla.tokenizer import WordTokenizer
from workbench.source import DatasetSource, Episode

RECORD_SCHEMA = 2  # bump when the record's arrays change (2: attention in float16)
NAMESPACE = "workbench.episode"
BATCH = 8


@dataclasses.dataclass
class ModelHandle:
    """A loaded checkpoint plus what it needs to read a dataset: tokenizer, normalisers, camera slots."""

    name: str
    path: Path
    model: Pi0Model
    extras: dict[str, str]
    tokenizer: WordTokenizer
    state_norm: Normalizer
    action_norm: Normalizer
    cameras: list[str]  # dataset camera short names filling the model's camera slots, in order

    @property
    def layers(self) -> tuple[int, ...]:
        return self.model.guided_layers or third_quartile_layers(self.model.config.expert.depth)

    @property
    def image_size(self) -> int:
        return self.model.config.vision.image_size

    @property
    def patch_size(self) -> int:
        return self.model.config.vision.patch_size

    def heads(self, group: str) -> tuple[int, ...]:
        """Head indices of a group ("all" or one of object / skill / depth / free)."""
        N = self.model.config.expert.num_heads
        if group == "all":
            return tuple(range(N))
        return self.model.guidance.heads(group, N)

    @property
    def groups(self) -> list[str]:
        g = self.model.guidance
        have = {"object": g.uses_object, "skill": g.uses_skill, "depth": g.uses_depth, "free": True}
        return [name for name in HEAD_GROUPS if have[name] or not g.enabled] + ["all"]

    @property
    def describe(self) -> str:
        g = self.model.guidance
        return f"{self.name}: {g.variant}, expert layers {list(self.layers)}"


def load_model(path: str | Path, source: DatasetSource, name: str | None = None) -> ModelHandle:
    """Load a safetensors checkpoint and fit it to `source` (UserError when it cannot read the dataset)."""
    path = Path(path).expanduser()
    if path.is_file() and path.suffix != ".safetensors":
        raise UserError(f"checkpoint {path} is not a .safetensors file; the workbench loads safetensors only")
    model, extras = load_checkpoint(path)
    model.eval()
    cfg = model.config
    cameras = source.cameras[: cfg.num_cameras]
    from guidedvla import rollout  # (imports the simulator: only when a checkpoint is opened)

    if rollout.PROCESSOR_KEY in extras:  # what the model was trained with: tokenizer, normalisation, cameras
        processor = rollout.SuiteProcessor.from_json(extras[rollout.PROCESSOR_KEY])
        tokenizer, state_norm, action_norm = processor.tokenizer, processor.state_norm, processor.action_norm
        missing = [c for c in processor.cameras if c not in source.cameras]
        if missing:
            raise UserError(
                f"checkpoint {path} reads cameras {list(processor.cameras)}; dataset {source.root} lacks {missing}"
            )
        cameras = list(processor.cameras)
    else:  # a checkpoint without a processor: the dataset's own stats, and its tokenizer if it has one
        if "tokenizer" in extras:
            tokenizer = WordTokenizer.from_json(extras["tokenizer"])
        else:
            tokenizer = WordTokenizer.from_texts(source.tasks + [i.instruction for i in source.episodes()])
        state_norm = Normalizer.from_stats(source.stats, "observation.state", dim=cfg.action_dim)
        action_norm = Normalizer.from_stats(source.stats, "action", dim=cfg.action_dim)
    return ModelHandle(
        name=name or path.stem,
        path=path.resolve(),
        model=model,
        extras=extras,
        tokenizer=tokenizer,
        state_norm=state_norm,
        action_norm=action_norm,
        cameras=cameras,
    )


def observation(handle: ModelHandle, episode: Episode, frames: Sequence[int]) -> Observation:
    """The model's input for some frames of an episode (images resized to the model, cameras in slot order,
    missing slots masked, state normalised, instruction tokenised)."""
    cfg = handle.model.config
    frames = list(frames)
    S, B = handle.image_size, len(frames)
    images = torch.full((B, cfg.num_cameras, 3, S, S), -1.0)
    present = torch.zeros(B, cfg.num_cameras, dtype=torch.bool)
    for v, cam in enumerate(handle.cameras):
        pixels = resize_frames(episode.cameras[cam][frames], S)
        images[:, v] = torch.from_numpy(pixels).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        present[:, v] = True
    tokens, token_masks = handle.tokenizer([episode.info.instruction] * B, cfg.max_token_len)
    tokens = tokens.clamp(max=cfg.vocab_size - 1)
    state = torch.from_numpy(handle.state_norm.normalize(episode.state[frames]))
    return Observation(
        images=images, image_masks=present, tokens=tokens, token_masks=token_masks, state=state
    )


def frame_noise(handle: ModelHandle, frames: Sequence[int]) -> torch.Tensor:
    cfg = handle.model.config
    return torch.stack(
        [
            torch.randn(cfg.action_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(int(t)))
            for t in frames
        ]
    )


def capture_spec(handle: ModelHandle) -> Capture:
    return Capture(layers=handle.layers, heads="all", head_outputs=True, steps="all")


@torch.no_grad()
def depth_stats(
    handle: ModelHandle, episode: Episode, max_frames: int = 64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std (over frames and positions) of the depth encoder's features on up to
    `max_frames` frames spread over the episode: the noise statistics of a depth mix that carries no trace of
    the one frame it is applied to (statistics of that frame alone would carry its depth)."""
    n = episode.length
    frames = np.unique(np.linspace(0, n - 1, min(max_frames, n)).astype(int)).tolist()
    return channel_stats(handle.model.depth_features(observation(handle, episode, frames)))


def sample(
    handle: ModelHandle, episode: Episode, frames: Sequence[int], intervene: Sequence[Intervention] = ()
) -> np.ndarray:
    """The action chunks [B, A, D] (dataset units) sampled with the frames' fixed noise, under `intervene`."""
    obs = observation(handle, episode, frames)
    actions = handle.model.sample_actions(obs, noise=frame_noise(handle, frames), intervene=intervene)
    return handle.action_norm.unnormalize(actions.numpy())


def _analyse_batch(handle: ModelHandle, episode: Episode, frames: list[int]) -> dict[str, np.ndarray]:
    obs = observation(handle, episode, frames)
    layout = handle.model.key_layout()
    actions, trace = handle.model.sample_actions(
        obs, noise=frame_noise(handle, frames), capture=capture_spec(handle)
    )
    N = handle.model.config.expert.num_heads
    image_steps, depth_steps, skill_steps = [], [], []
    for record in trace.steps:
        pattern, _, heads = record.stack("pattern")  # [L, B, n, Q, S]
        L, B = pattern.shape[:2]
        # depth heads of a depth variant attend only the depth tokens: their joint-key rows stay zero here
        images = torch.zeros(L, B, N, layout.num_cameras * layout.tokens_per_view)
        images[:, :, list(heads)] = pattern[..., 1:, layout.images].mean(-2)  # mean over action queries
        image_steps.append(images.reshape(L, B, N, layout.num_cameras, layout.tokens_per_view))
        if any("depth_pattern" in fields for fields in record.places.values()):
            depth, _, _ = record.stack("depth_pattern")  # [L, B, Nd, Q, Td]
            depth_steps.append(depth[..., 1:, :].mean(-2))
        if "skill" in record.places:
            skill_steps.append(torch.softmax(record.get("skill", "logits").float(), -1))  # [B, C]
    head_out, _, _ = trace.steps[-1].stack("head_out")  # [L, B, N, Q, H]
    out = {
        "image_attn": torch.stack(image_steps).permute(2, 0, 1, 3, 4, 5),  # [B, K, L, N, V, P]
        "head_out": head_out[..., 1:, :].mean(-2).permute(1, 0, 2, 3),  # [B, L, N, H]
        "actions": torch.from_numpy(handle.action_norm.unnormalize(actions.numpy())),
    }
    if depth_steps:
        out["depth_attn"] = torch.stack(depth_steps).permute(2, 0, 1, 3, 4)  # [B, K, L, Nd, Td]
    if skill_steps:
        out["skill_probs"] = torch.stack(skill_steps).permute(1, 0, 2)  # [B, K, C]
    # attention maps are kept in float16 (they are probabilities; ~1 MB per frame for full-size pi0 in float32)
    return {k: v.half().numpy() if k.endswith("_attn") else v.float().numpy() for k, v in out.items()}


def analyse_episode(
    handle: ModelHandle,
    episode: Episode,
    progress: Callable[[int, int, dict[str, np.ndarray]], bool] | None = None,
) -> dict[str, np.ndarray]:
    """The episode's record (module docstring). `progress(done, total, partial)` is called after each batch;
    returning False stops early (the partial record is returned, marked by fewer rows than frames)."""
    T = episode.length
    parts: list[dict[str, np.ndarray]] = []
    for start in range(0, T, BATCH):
        parts.append(_analyse_batch(handle, episode, list(range(start, min(T, start + BATCH)))))
        done = min(T, start + BATCH)
        merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        if progress is not None and progress(done, T, merged) is False:
            return merged
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def depth_feature_shape(handle: ModelHandle) -> tuple[int, int] | None:
    """(h, w) of the depth encoder's feature map for a model image, or None without depth heads."""
    model = handle.model
    if not model.guidance.uses_depth:
        return None
    S = handle.image_size
    with torch.no_grad():
        feats = model.depth_encoder.features(torch.zeros(1, 3, S, S))
    return int(feats.shape[-2]), int(feats.shape[-1])
