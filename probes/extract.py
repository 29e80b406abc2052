"""Extraction: one batched pass of a model over a dataset's frames with a capture, reduced to what the probes need
and cached per (checkpoint, dataset, episode, spec) in a `sessions.Session`.

Nothing here re-implements the model: every number comes from a `Capture` record of `Pi0Model.denoise_step` /
`sample_actions`. The full attention tensors [layer, batch, head, query, key] are reduced on the fly, so memory
grows with frames x layers x heads x patches, never with queries x keys:

```python
session = Session.open("runs/a", create=True)
model = load_model(session, "ckpt/guidedvla.safetensors")
frames = open_frames("data/suite", model)
record = extract_episode(model, frames, 3, session, ExtractSpec())   # cached: a second call reads it back
record.attn[10, :, 0]            # frame 10, every layer, head 0: [L, V, P] attention over the image patches
```

Axes of an `EpisodeRecord` (said once, here): T frames of the episode, L expert layers (all of them, in order),
N heads, V cameras, P patches per camera (raster order), A action queries, H head dim, Td depth tokens, K skills.
At a guided layer the record is the factor branch (`expert.{l}.branch`, where GuidedVLA's heads live), elsewhere
the pretrained attention (`expert.{l}.attn`): `EpisodeRecord.places` names them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from guidedvla.capture import Capture, ClampObjectMass, MixDepth, Record
from guidedvla.checkpoint import load_checkpoint, save_checkpoint
from guidedvla.data.batches import DEFAULT_CAMERAS, Collate, FrameDataset
from guidedvla.data.lerobot_v3 import read_tasks
from guidedvla.demo import resolve
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.depth import channel_stats
from guidedvla.tokenizer import WordTokenizer
from sessions import Session, check_no_nan

NAMESPACE = "probe-episode"
SCHEMA = 1  # bump when EpisodeRecord's arrays change


@dataclasses.dataclass(frozen=True)
class ExtractSpec:
    """How frames are run through the model; part of the cache key.

    step: which denoising step's record to keep: "first" (t=1, pure noise: the default, one velocity evaluation
      per frame), "mean" (the mean over all `num_steps` Euler steps of `sample_actions`) or a step index k.
    seed: noise of frame (episode e, frame t) is drawn from a generator seeded by (seed, e, t), so a record
      does not depend on batching or on which frames were extracted before.
    depth_delta: run with `MixDepth(depth_delta)` (the depth factor-quality ablation), None for clean depth.
    depth_stats: (mean, std) per channel of the clean depth features (`depth_feature_stats` over a dataset),
      the statistics of depth_delta's noise. None measures them on each batch, which lets delta = 0 carry the
      batch's own feature statistics, i.e. some of its depth.
    clamp_alpha: run with `ClampObjectMass(clamp_alpha)` on the object heads, using each frame's object mask.
    """

    step: str | int = "first"
    num_steps: int | None = None
    seed: int = 0
    batch_size: int = 16
    depth_delta: float | None = None
    depth_stats: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    clamp_alpha: float | None = None

    def __post_init__(self):
        if not (self.step in ("first", "mean") or (isinstance(self.step, int) and self.step >= 0)):
            raise UserError(f"extraction step {self.step!r} must be 'first', 'mean' or a step index >= 0")
        if self.batch_size < 1:
            raise UserError(f"batch size {self.batch_size} must be at least 1")

    def key(self) -> dict[str, Any]:
        """The part of the cache key (batch size is left out: records do not depend on it)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "batch_size"}


@dataclasses.dataclass
class EpisodeRecord:
    """What the probes know about one episode under one model (axes in the module docstring)."""

    episode: int
    task: str
    layers: list[int]  # [L] expert layer indices
    places: list[str]  # [L] canonical place of each layer's record
    attn: np.ndarray  # [T, L, N, V, P] float16: attention over image patches, mean over action queries
    attn_heads: np.ndarray  # [L, N] bool: the head attends the joint keys at that layer (depth heads do not)
    argmax: np.ndarray  # [T, L, N, A] int16: per action query, the image key v*P + p it attends most
    head_out: np.ndarray  # [T, L, N, H] float32: per-head outputs before o_proj, mean over action queries
    depth_attn: np.ndarray | None  # [T, L, N, Td] float16: over the depth tokens, mean over action queries
    depth_heads: np.ndarray | None  # [L, N] bool: the head attends the depth tokens at that layer
    skill_logits: np.ndarray | None  # [T, K] the skill head's logits (GuidedVLA with a skill head)
    object_maps: np.ndarray  # [T, V, P] bool: patch targets of the frame (stage-aware mask >= tau)
    object_valid: np.ndarray  # [T, V] bool: the view has a labelled, non-empty mask (loss validity rule)
    image_masks: np.ndarray  # [T, V] bool: the camera is present (a missing camera's keys are never attended)
    skill_soft: np.ndarray | None  # [T, K] soft skill labels (histogram over the action chunk)
    skill_id: np.ndarray | None  # [T] int64 the skill id at the frame
    depth_target: np.ndarray | None  # [T, Td] mean depth (m) of camera 0 in each depth-token cell

    @property
    def num_frames(self) -> int:
        return int(self.attn.shape[0])

    def tensors(self) -> dict[str, np.ndarray]:
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        }

    @classmethod
    def from_tensors(cls, tensors: dict[str, Any], meta: dict[str, Any]) -> EpisodeRecord:
        arrays = {k: np.asarray(v) for k, v in tensors.items()}
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(
            episode=int(meta["episode"]),
            task=meta["task"],
            layers=list(meta["layers"]),
            places=list(meta["places"]),
            **{k: arrays.get(k) for k in names - {"episode", "task", "layers", "places"}},
        )


# --- binding models and datasets to a session ------------------------------------------------------------------

_MODEL_IDS: weakref.WeakKeyDictionary[Pi0Model, dict[Path, str]] = weakref.WeakKeyDictionary()
_EXTRAS: weakref.WeakKeyDictionary[Pi0Model, dict[str, str]] = weakref.WeakKeyDictionary()


def load_model(session: Session | None, path: str | Path) -> Pi0Model:
    """`guidedvla.checkpoint.load_checkpoint(path)` in eval mode (`demo:NAME` resolves to a shipped asset);
    bound to `session` (if given) by content id."""
    path = resolve(path)
    model, extras = load_checkpoint(path)
    model.eval()
    _EXTRAS[model] = extras
    if session is not None:
        _MODEL_IDS.setdefault(model, {})[session.root] = session.bind_checkpoint(path)
    return model


def model_extras(model: Pi0Model) -> dict[str, str]:
    """The string extras of the checkpoint `model` was loaded from by `load_model` ({} otherwise)."""
    return _EXTRAS.get(model, {})


def state_digest(model: Pi0Model) -> str:
    """sha256 over the model's config and parameter bytes (an id for a model that has no file)."""
    h = hashlib.sha256(json.dumps([model.config.to_dict(), model.guidance.to_dict()]).encode())
    for name, value in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(value.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def model_id(session: Session, model: Pi0Model) -> str:
    """The checkpoint id of `model` in `session`. A model loaded by `load_model` has its file's id; any other
    (a fine-tuned copy, a test model) is saved once into `SESSION/models/` and bound from there. Do not change a
    model's weights in place after its first extraction: its id is remembered per model object."""
    ids = _MODEL_IDS.setdefault(model, {})
    if session.root not in ids:
        path = session.root / "models" / f"{state_digest(model)[:20]}.safetensors"
        if not path.exists():
            save_checkpoint(path, model, model_extras(model))
        ids[session.root] = session.bind_checkpoint(path)
    return ids[session.root]


# --- datasets --------------------------------------------------------------------------------------------------


def skill_names(root: str | Path) -> list[str] | None:
    """The dataset's skill vocabulary (ids index it) from `meta/suite.json`, if it has one."""
    suite = Path(root) / "meta" / "suite.json"
    return list(json.loads(suite.read_text())["skills"]) if suite.is_file() else None


def open_frames(root: str | Path, model: Pi0Model, cameras: Sequence[str] | None = None) -> FrameDataset:
    """The dataset at `root` as the model sees it (its image size, patch size, horizon and camera count), with
    object targets and soft skill labels. Raises UserError for a dataset without object masks or skill labels."""
    cfg = model.config
    cameras = list(cameras or DEFAULT_CAMERAS[: cfg.num_cameras])
    num_skills = model.guidance.skill_num_classes if model.guidance.uses_skill else None
    if num_skills is None:
        num_skills = len(skill_names(root) or ()) or model.guidance.skill_num_classes
    try:
        return FrameDataset.for_model(root, cfg, cameras=cameras, num_skills=num_skills)
    except KeyError as err:
        raise UserError(
            f"dataset {root} lacks the feature {err}; collect it with masks and skill labels"
        ) from None


def tokenizer_for(model: Pi0Model, frames: FrameDataset):
    """The checkpoint's tokenizer (inside its `processor` extra, as `guidedvla train` writes it), else the word
    tokenizer training would build over the dataset's task strings."""
    text = model_extras(model).get("processor")
    if text:
        from guidedvla.rollout import SuiteProcessor  # imports the simulator: only when a checkpoint has one

        return SuiteProcessor.from_json(text).tokenizer
    tokenizer = WordTokenizer.from_texts(read_tasks(frames.source.root))
    if tokenizer.vocab_size > model.config.vocab_size:
        raise UserError(
            f"the checkpoint has no tokenizer and the dataset's words ({tokenizer.vocab_size}) exceed its "
            f"vocabulary ({model.config.vocab_size}); use a checkpoint saved with its tokenizer"
        )
    return tokenizer


# --- the batched pass ------------------------------------------------------------------------------------------


def frame_noise(seed: int, episode: int, frame: int, horizon: int, action_dim: int) -> torch.Tensor:
    """Deterministic noise [A, action_dim] of one frame."""
    state = np.random.SeedSequence([int(seed), int(episode), int(frame)]).generate_state(2, np.uint32)
    gen = torch.Generator().manual_seed(int(state[0]) << 31 | int(state[1]) >> 1)
    return torch.randn(horizon, action_dim, generator=gen)


def _reduce(model: Pi0Model, rec: Record, layers: list[int]) -> dict[str, torch.Tensor]:
    """One step's record -> per-frame reductions: [B, L, N, ...] arrays plus per-layer head masks."""
    layout = model.key_layout()
    N = model.config.expert.num_heads
    V, P = layout.num_cameras, layout.tokens_per_view
    q0 = layout.actions.start - layout.prefix_len  # first action query row
    A = layout.action_horizon
    B = next(iter(next(iter(rec.places.values())).values())).shape[0]
    attn = torch.zeros(B, len(layers), N, V * P)
    argmax = torch.zeros(B, len(layers), N, A, dtype=torch.int16)
    heads_out = None
    attn_heads = torch.zeros(len(layers), N, dtype=torch.bool)
    depth, depth_heads = None, torch.zeros(len(layers), N, dtype=torch.bool)
    for i, layer in enumerate(layers):
        place = rec.place_for(layer, "head_out")
        fields = rec.places[place]
        out_heads = list(rec.heads[f"{place}.head_out"])
        ho = fields["head_out"][:, :, q0:].float().mean(2)  # [B, n, H]
        if heads_out is None:
            heads_out = torch.zeros(B, len(layers), N, ho.shape[-1])
        heads_out[:, i, out_heads] = ho
        if "pattern" in fields:
            hs = list(rec.heads[f"{place}.pattern"])
            image = fields["pattern"][:, :, q0:, layout.images].float()  # [B, n, A, V*P]
            attn[:, i, hs] = image.mean(2)
            argmax[:, i, hs] = image.argmax(-1).to(torch.int16)
            attn_heads[i, hs] = True
        if "depth_pattern" in fields:
            hs = list(rec.heads[f"{place}.depth_pattern"])
            dp = fields["depth_pattern"][:, :, q0:].float().mean(2)  # [B, n, Td]
            if depth is None:
                depth = torch.zeros(B, len(layers), N, dp.shape[-1])
            depth[:, i, hs] = dp
            depth_heads[i, hs] = True
    out = {
        "attn": attn.reshape(B, len(layers), N, V, P),
        "argmax": argmax,
        "head_out": heads_out,
        "attn_heads": attn_heads,
    }
    if depth is not None:
        out |= {"depth_attn": depth, "depth_heads": depth_heads}
    if "skill" in rec.places:
        out["skill_logits"] = rec.get("skill", "logits").float()
    return out


@torch.no_grad()
def run_batch(
    model: Pi0Model,
    obs,
    noise: torch.Tensor,
    spec: ExtractSpec,
    object_maps: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Reductions of one batch of observations: attn [B, L, N, V, P], argmax [B, L, N, A], head_out
    [B, L, N, H], and where the model has them depth_attn [B, L, N, Td] and skill_logits [B, K]; plus the
    per-layer head masks attn_heads / depth_heads [L, N]. `object_maps` [B, V, P] are needed for clamp_alpha."""
    layers = list(range(model.config.expert.depth))
    intervene = []
    if spec.depth_delta is not None:
        intervene.append(depth_mix(spec.depth_delta, spec.seed, spec.depth_stats))
    if spec.clamp_alpha is not None:
        if object_maps is None:
            raise ValueError("clamp_alpha needs the batch's object maps")
        intervene.append(ClampObjectMass(float(spec.clamp_alpha), object_maps.float()))
    num_steps = spec.num_steps or model.config.num_steps
    steps: str | list[int]
    if spec.step == "first":
        steps = "first"
    elif spec.step == "mean":
        steps = "all"
    else:
        if spec.step >= num_steps:
            raise UserError(f"extraction step {spec.step} is past the last of {num_steps} denoising steps")
        steps = [int(spec.step)]
    capture = Capture(layers=layers, heads="all", path="auto", head_outputs=True, steps=steps)
    if spec.step == "first":
        # the first Euler step alone: v(x_1 = noise, t = 1) against the cached prefix
        cache = model.encode_prefix(obs, intervene)
        time = torch.ones(obs.batch_size)
        _, rec = model.denoise_step(obs.state, cache, noise, time, capture, intervene)
        records = [rec]
    else:
        _, trace = model.sample_actions(obs, noise, num_steps, capture=capture, intervene=intervene)
        records = trace.steps
    reduced = [_reduce(model, r, layers) for r in records]
    if len(reduced) == 1:
        return reduced[0]
    out = {}
    for key in reduced[0]:
        if key in ("attn_heads", "depth_heads"):
            out[key] = reduced[0][key]
        elif key == "argmax":
            out[key] = _mean_step_argmax(records, model, layers, torch.zeros_like(reduced[0][key]))
        else:
            out[key] = torch.stack([r[key] for r in reduced]).mean(0)
    return out


def _mean_step_argmax(
    records: list[Record], model: Pi0Model, layers: list[int], out: torch.Tensor
) -> torch.Tensor:
    """Argmax over image keys of the step-averaged attention of each action query, into `out` [B, L, N, A]."""
    layout = model.key_layout()
    q0 = layout.actions.start - layout.prefix_len
    for i, layer in enumerate(layers):
        place = records[0].place_for(layer, "head_out")
        if "pattern" not in records[0].places[place]:
            continue
        hs = list(records[0].heads[f"{place}.pattern"])
        mean = torch.stack([r.places[place]["pattern"][:, :, q0:, layout.images].float() for r in records])
        out[:, i, hs] = mean.mean(0).argmax(-1).to(torch.int16)
    return out


def _depth_target(depth: torch.Tensor, grid: int) -> torch.Tensor:
    """[B, H, W] metres -> [B, grid*grid] mean depth per depth-token cell (raster order, like the tokens)."""
    pooled = torch.nn.functional.adaptive_avg_pool2d(depth[:, None].float(), (grid, grid))
    return pooled.reshape(depth.shape[0], grid * grid)


@torch.no_grad()
def depth_feature_stats(
    model: Pi0Model, frames: FrameDataset, episodes: Sequence[int] | None = None, max_frames: int = 512
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and std (over frames and positions) of the frozen depth encoder's features on up to
    `max_frames` frames spread evenly over `episodes` (default: all): the statistics of matched noise that
    carries no trace of any one frame."""
    if not model.guidance.uses_depth:
        raise UserError("the model has no depth heads, so its depth features have no statistics")
    items = np.concatenate(
        [np.arange(r.start, r.stop) for r in map(frames.episode_items, episodes or frames.episodes)]
    )
    items = items[np.linspace(0, len(items) - 1, min(max_frames, len(items))).astype(int)]
    collate = Collate(tokenizer_for(model, frames), model.config.max_token_len)
    feats = torch.cat(
        [
            model.depth_features(collate([frames[int(i)] for i in items[b : b + 64]]).observation)
            for b in range(0, len(items), 64)
        ]
    )
    mean, std = channel_stats(feats)
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


def depth_mix(delta: float, seed: int, stats: tuple[tuple[float, ...], tuple[float, ...]] | None) -> MixDepth:
    """MixDepth at `delta` whose noise has `stats` (from depth_feature_stats; None: each batch's own)."""
    mean, std = (torch.tensor(v) for v in stats) if stats else (None, None)
    return MixDepth(float(delta), seed=seed, mean=mean, std=std)


def _compute_episode(
    model: Pi0Model, frames: FrameDataset, episode: int, spec: ExtractSpec, progress: bool
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    items = frames.episode_items(episode)
    start, stop = items.start, items.stop
    collate = Collate(tokenizer_for(model, frames), model.config.max_token_len)
    cfg = model.config
    parts: dict[str, list[torch.Tensor]] = {}
    fixed: dict[str, torch.Tensor] = {}
    batches = range(start, stop, spec.batch_size)
    for b0 in tqdm(batches, desc=f"episode {episode}", disable=not progress, leave=False, unit="batch"):
        batch = collate([frames[i] for i in range(b0, min(b0 + spec.batch_size, stop))])
        noise = torch.stack(
            [
                frame_noise(spec.seed, episode, int(t), cfg.action_horizon, cfg.action_dim)
                for t in batch.frame_index
            ]
        )
        maps = batch.targets.object_maps * batch.targets.object_valid[..., None]
        out = run_batch(model, batch.observation, noise, spec, maps)
        for key, value in out.items():
            if key in ("attn_heads", "depth_heads"):
                fixed[key] = value
            else:
                parts.setdefault(key, []).append(value)
        targets = {
            "object_maps": batch.targets.object_maps > 0,
            "object_valid": batch.targets.object_valid,
            "image_masks": batch.observation.image_masks,
        }
        if batch.targets.skill_soft is not None:
            targets["skill_soft"] = batch.targets.skill_soft
        if batch.depth is not None and model.guidance.uses_depth:
            targets["depth_target"] = _depth_target(batch.depth, model.guidance.depth_grid)
        for key, value in targets.items():
            parts.setdefault(key, []).append(value)
    tensors = {k: torch.cat(v).numpy() for k, v in parts.items()}
    tensors |= {k: v.numpy() for k, v in fixed.items()}
    for key in ("attn", "depth_attn"):
        if key in tensors:
            tensors[key] = tensors[key].astype(np.float16)
    if "observation.skill_id" in frames.source.features:
        ids = frames.source.read_episode(episode, ["observation.skill_id"])["observation.skill_id"]
        tensors["skill_id"] = np.asarray(ids, dtype=np.int64).reshape(-1)
    layers = list(range(cfg.expert.depth))
    places = [f"expert.{i}.branch" if i in model.guided_layers else f"expert.{i}.attn" for i in layers]
    meta = {"episode": episode, "task": frames.source.task(episode), "layers": layers, "places": places}
    check_no_nan(tensors, f"the extraction of episode {episode}")
    return tensors, meta


def _check_episode(frames: FrameDataset, episode: int) -> None:
    if episode not in frames.episodes:
        raise UserError(
            f"episode {episode} is out of range: {frames.source.root} has episodes 0..{frames.source.num_episodes - 1}"
        )


def extract_episode(
    model: Pi0Model,
    frames: FrameDataset,
    episode: int,
    session: Session,
    spec: ExtractSpec | None = None,
    *,
    progress: bool = False,
) -> EpisodeRecord:
    """The `EpisodeRecord` of one episode under `model`, computed once and cached in `session`.

    Raises UserError for an episode out of range or a computation that produced NaNs."""
    spec = spec or ExtractSpec()
    _check_episode(frames, episode)
    key = {
        "checkpoint": model_id(session, model),
        "dataset": session.bind_dataset(frames.source.root),
        "episode": int(episode),
        "cameras": list(frames.cameras),
        "capture": spec.key(),
    }
    record = session.get_or_compute(
        NAMESPACE,
        key,
        lambda: _compute_episode(model, frames, episode, spec, progress),
        schema=SCHEMA,
    )
    return EpisodeRecord.from_tensors(record.tensors, record.meta)


def extract(
    model: Pi0Model,
    frames: FrameDataset,
    session: Session,
    spec: ExtractSpec | None = None,
    *,
    episodes: Sequence[int] | None = None,
    progress: bool = True,
) -> list[EpisodeRecord]:
    """`extract_episode` over `episodes` (default: all of the dataset's), with a progress bar over episodes."""
    episodes = list(frames.episodes if episodes is None else episodes)
    for e in episodes:
        _check_episode(frames, e)
    return [
        extract_episode(model, frames, e, session, spec)
        for e in tqdm(episodes, desc="extract", disable=not progress, unit="episode")
    ]
