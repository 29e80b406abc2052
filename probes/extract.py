"""Extraction: the one forward pass of a model over a dataset's frames, recorded once per (checkpoint, dataset,
episode, spec) in a `sessions.Session`. The probe report, the sweeps and every workbench panel (overlays, compare,
3D paths, skill, t-SNE) read the same `EpisodeRecord`, so a number means the same thing wherever it is shown and a
session the report filled opens in the workbench without a new forward pass.

Nothing here re-implements the model: every number comes from a `Capture` record of `Pi0Model.sample_actions`
(or, with `steps="first"`, of its first `denoise_step`). The full attention tensors [layer, batch, head, query,
key] are reduced on the fly, so memory grows with frames x steps x layers x heads x patches, never with queries x
keys:

```python
session = Session.open("runs/a", create=True)
model = load_model(session, "demo:guidedvla")          # one model object per checkpoint per process
frames = open_frames("demo:data", model)                # the dataset through the checkpoint's processor
record = extract_episode(model, frames, 3, session)     # cached: a second call reads it back
record.attn[10, 0, :, 0]          # frame 10, step 0 (t=1), every layer, head 0: [L, V, P] over image patches
step = record.at("first")         # the StepRecord every probe reads: attn [T, L, N, V, P]
```

Axes (said once, here): T frames of the episode, K captured denoising steps (k=0 is t=1, pure noise), L expert
layers (all of them, in order), N heads, V camera slots, P patches per camera (raster order), A action queries,
D raw action dims, H head dim, Td depth tokens, C skill classes. At a guided layer each head is recorded where its
factor lives (`GuidanceConfig.head_reads`: this project's variants put every factor in the branch
`expert.{l}.branch`; the official config reads object and skill heads in the origin `expert.{l}.attn` and depth
heads in the branch), elsewhere the pretrained attention (`expert.{l}.attn`): `EpisodeRecord.places` names the
place of every head. The noise of frame t of episode e is a pure function of (seed, e, t).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from guidedvla.capture import (
    LAYER_KINDS,
    SKILL,
    Capture,
    ClampObjectMass,
    Intervention,
    KeyLayout,
    MixDepth,
    Record,
    place,
)
from guidedvla.checkpoint import load_checkpoint, save_checkpoint
from guidedvla.data.batches import PRIMARY_DEPTH, Collate, FrameDataset, TrainingBatch
from guidedvla.data.open import SKILL_KEY, Dataset, mask_key, open_dataset
from guidedvla.demo import resolve
from guidedvla.devices import place_model, resolve_device, resolve_dtype
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.depth import channel_stats
from guidedvla.noise import frame_noise
from guidedvla.processor import Processor, processor_for
from sessions import Session, check_no_nan

NAMESPACE = "episode-record"
SCHEMA = 4  # bump when EpisodeRecord's arrays change (2: num_layers, layer subsets; 3: a place per head;
#             4: key_mass and entropy over the joint keys)
STATE_KEY = "observation.state"


@dataclasses.dataclass(frozen=True)
class ExtractSpec:
    """How frames are run through the model; part of the cache key.

    steps: "all" records every Euler step of `sample_actions` and the sampled action chunk (what the workbench
      shows and the report reads by default); "first" runs only the first velocity evaluation v(x_1 = noise,
      t = 1) against the cached prefix (K = 1, no actions: num_steps times cheaper, for large scans).
    layers: the expert layers recorded (None: every layer, what the report's per-layer ranking needs; the
      workbench records the guided layers only, and reads a record of every layer where the session has one).
    num_steps: Euler steps of `sample_actions` (None: the model's).
    seed: noise of frame (episode e, frame t) is drawn from a generator seeded by (seed, e, t), so a record
      does not depend on batching or on which frames were extracted before.
    depth_delta: run with `MixDepth(depth_delta)` (the depth factor-quality ablation), None for clean depth.
    depth_stats: (mean, std) per channel of the clean depth features (`depth_feature_stats` over a dataset),
      the statistics of depth_delta's noise. None measures them on each batch, which lets delta = 0 carry the
      batch's own feature statistics, i.e. some of its depth.
    clamp_alpha: run with `ClampObjectMass(clamp_alpha)` on the object heads, using each frame's object mask.
    """

    steps: str = "all"
    layers: tuple[int, ...] | None = None
    num_steps: int | None = None
    seed: int = 0
    batch_size: int = 8
    depth_delta: float | None = None
    depth_stats: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    clamp_alpha: float | None = None

    def __post_init__(self):
        if self.steps not in ("all", "first"):
            raise UserError(f"extraction steps {self.steps!r} must be 'all' or 'first'")
        if self.batch_size < 1:
            raise UserError(f"batch size {self.batch_size} must be at least 1")
        if self.num_steps is not None and self.num_steps < 1:
            raise UserError(f"num_steps {self.num_steps} must be at least 1")
        if self.layers is not None:
            object.__setattr__(self, "layers", tuple(sorted({int(layer) for layer in self.layers})))
            if not self.layers:
                raise UserError("an extraction records at least one expert layer; pass layers=None for all")

    def key(self) -> dict[str, Any]:
        """The part of the cache key (batch size is left out: records do not depend on it)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "batch_size"}


@dataclasses.dataclass
class StepRecord:
    """An episode's record at one denoising step (or averaged over the steps): what every probe reads."""

    episode: int
    task: str
    step: str | int  # "first", "mean" or a step index
    num_layers: int  # the model's expert layers (the record may hold a subset of them: `layers`)
    layers: list[int]  # [L] expert layer indices
    places: list[list[str]]  # [L][N] the place each head's record was read from (where its factor lives)
    attn: np.ndarray  # [T, L, N, V, P] float16: attention over image patches, mean over action queries
    attn_heads: np.ndarray  # [L, N] bool: the head attends the joint keys at that layer (depth heads do not)
    argmax: np.ndarray  # [T, S, L, N, A] int16: per step s read and action query, the image key v*P + p it
    #                     attends most (S = 1 for one step, K for "mean": hits are averaged over the steps)
    head_out: np.ndarray  # [T, L, N, H] float32: per-head outputs before o_proj, mean over action queries
    depth_attn: np.ndarray | None  # [T, L, N, Td] float16: over the depth tokens, mean over action queries
    depth_heads: np.ndarray | None  # [L, N] bool: the head attends the depth tokens at that layer
    skill_logits: np.ndarray | None  # [T, C] the skill head's logits (GuidedVLA with a skill head)
    object_maps: np.ndarray  # [T, V, P] bool: patch targets of the frame (stage-aware mask >= tau)
    object_valid: np.ndarray  # [T, V] bool: the view has a labelled, non-empty mask (loss validity rule)
    image_masks: np.ndarray  # [T, V] bool: the camera is present (a missing camera's keys are never attended)
    skill_soft: np.ndarray | None  # [T, C] soft skill labels (histogram over the action chunk)
    skill_id: np.ndarray | None  # [T] int64 the skill id at the frame
    depth_target: np.ndarray | None  # [T, Td] mean depth (m) of camera 0 in each depth-token cell
    # [T, L, N, Y] attention mass on each token type of the joint keys (`token_types`), mean over action queries
    key_mass: np.ndarray | None = None
    entropy: np.ndarray | None = None  # [T, L, N] entropy (nats) of that attention over the joint keys

    @property
    def num_frames(self) -> int:
        return int(self.attn.shape[0])

    def rows(self, layers: Sequence[int]) -> list[int]:
        """The positions of expert `layers` on this record's layer axis (UserError for one it lacks)."""
        return layer_rows(self.layers, layers)


def token_types(layout: KeyLayout) -> tuple[str, ...]:
    """The token types of a model's joint key axis, in `key_mass` order (pi0.5 has no state token)."""
    return ("image", "language", "state", "action") if layout.state_token else ("image", "language", "action")


def layer_rows(recorded: Sequence[int], layers: Sequence[int]) -> list[int]:
    """Positions of `layers` in `recorded` (a record's `layers`); UserError for a layer not recorded."""
    missing = [layer for layer in layers if layer not in recorded]
    if missing:
        raise UserError(f"expert layers {missing} are not in this record (it holds layers {list(recorded)})")
    return [list(recorded).index(layer) for layer in layers]


# the arrays of an EpisodeRecord with a step axis K (StepRecord reads one step of them, or their mean)
_STEP_FIELDS = ("attn", "argmax", "head_out", "depth_attn", "skill_logits", "key_mass", "entropy")


@dataclasses.dataclass
class EpisodeRecord:
    """Everything the probes and the workbench know about one episode under one model (module docstring)."""

    episode: int
    task: str
    num_layers: int  # the model's expert layers
    layers: list[int]  # [L] the recorded ones
    places: list[list[str]]  # [L][N]
    attn: np.ndarray  # [T, K, L, N, V, P] float16
    attn_heads: np.ndarray  # [L, N] bool
    argmax: np.ndarray  # [T, K, L, N, A] int16
    head_out: np.ndarray  # [T, K, L, N, H] float32
    depth_attn: np.ndarray | None  # [T, K, L, N, Td] float16
    depth_heads: np.ndarray | None  # [L, N] bool
    skill_logits: np.ndarray | None  # [T, K, C] float32
    actions: np.ndarray | None  # [T, A, D] the sampled action chunk in the dataset's units (steps="all")
    object_maps: np.ndarray  # [T, V, P] bool
    object_valid: np.ndarray  # [T, V] bool
    image_masks: np.ndarray  # [T, V] bool
    skill_soft: np.ndarray | None  # [T, C]
    skill_id: np.ndarray | None  # [T] int64
    depth_target: np.ndarray | None  # [T, Td]
    key_mass: np.ndarray | None = None  # [T, K, L, N, Y] float32
    entropy: np.ndarray | None = None  # [T, K, L, N] float32

    @property
    def num_frames(self) -> int:
        return int(self.attn.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.attn.shape[1])

    def rows(self, layers: Sequence[int]) -> list[int]:
        """The positions of expert `layers` on this record's layer axis (UserError for one it lacks)."""
        return layer_rows(self.layers, layers)

    def select_layers(self, layers: Sequence[int]) -> EpisodeRecord:
        """The record of some of its layers only (every per-layer array cut on its layer axis)."""
        rows = self.rows(layers)
        names = ("attn", "argmax", "head_out", "depth_attn", "key_mass", "entropy")
        per_layer = {name: getattr(self, name) for name in names}
        return dataclasses.replace(
            self,
            layers=[self.layers[i] for i in rows],
            places=[self.places[i] for i in rows],
            attn_heads=self.attn_heads[rows],
            depth_heads=None if self.depth_heads is None else self.depth_heads[rows],
            **{name: None if value is None else value[:, :, rows] for name, value in per_layer.items()},
        )

    def at(self, step: str | int = "first") -> StepRecord:
        """The record at one denoising step: "first" (k = 0, t = 1), "mean" (over the K captured steps) or an
        index k."""
        if step == "first":
            k: slice | int = 0
        elif step == "mean":
            k = slice(None)
        elif isinstance(step, int) and 0 <= step < self.num_steps:
            k = step
        else:
            raise UserError(
                f"step {step!r} is not 'first', 'mean' or a captured step index 0..{self.num_steps - 1}"
                + (" (this record holds the first step only)" if self.num_steps == 1 else "")
            )

        def read(name: str) -> np.ndarray | None:
            value = getattr(self, name)
            if value is None:
                return None
            if name == "argmax":  # keeps a step axis: hits are averaged over the steps read
                return value[:, k] if isinstance(k, slice) else value[:, k : k + 1]
            if isinstance(k, int):
                return value[:, k]
            return value.astype(np.float32).mean(1).astype(value.dtype)

        shared = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(StepRecord)
            if f.name not in _STEP_FIELDS and f.name != "step"
        }
        return StepRecord(step=step, **shared, **{name: read(name) for name in _STEP_FIELDS})

    @classmethod
    def from_tensors(cls, tensors: dict[str, Any], meta: dict[str, Any]) -> EpisodeRecord:
        arrays = {k: np.asarray(v) for k, v in tensors.items()}
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(
            episode=int(meta["episode"]),
            task=meta["task"],
            num_layers=int(meta["num_layers"]),
            layers=list(meta["layers"]),
            places=[list(p) for p in meta["places"]],
            **{k: arrays.get(k) for k in names - {"episode", "task", "num_layers", "layers", "places"}},
        )


# --- one model object per checkpoint per process ----------------------------------------------------------------

# held weakly: a model stays the one object for its file while anything uses it, and is freed after (a sweep's
# fine-tuned cells would otherwise pile up for the workbench's lifetime)
_MODELS: weakref.WeakValueDictionary[tuple[Path | int, ...], Pi0Model] = weakref.WeakValueDictionary()
_MODELS_LOCK = threading.Lock()
_MODEL_IDS: weakref.WeakKeyDictionary[Pi0Model, dict[Path, str]] = weakref.WeakKeyDictionary()
_EXTRAS: weakref.WeakKeyDictionary[Pi0Model, dict[str, str]] = weakref.WeakKeyDictionary()
_PATHS: weakref.WeakKeyDictionary[Pi0Model, Path] = weakref.WeakKeyDictionary()


def _stamp(path: Path) -> tuple[Path | int, ...]:
    """What a loaded model is cached by: (path, size, mtime) of a file (-1s when it is gone); of a folder, those
    of every file a load reads there (weights, config.json, assets/**/norm_stats.json, a tokenizer beside the
    weights), since rewriting one in place leaves the folder's own mtime as it was."""
    if not path.is_dir():
        stat = path.stat() if path.exists() else None
        return path, stat.st_size if stat else -1, stat.st_mtime_ns if stat else -1
    from guidedvla.official import TOKENIZER_NAMES
    from guidedvla.openpi_assets import NORM_STATS_FILE

    names = ("model.safetensors", "config.json", *TOKENIZER_NAMES)
    files = [path / n for n in names] + sorted((path / "assets").rglob(NORM_STATS_FILE))
    return tuple(part for f in files for part in _stamp(f))


def load_model(
    session: Session | None, path: str | Path, tokenizer: str | Path | None = None, device=None, dtype=None
) -> Pi0Model:
    """The checkpoint at `path` (`demo:NAME` resolves to a shipped asset) in eval mode on `device` in `dtype`
    (`guidedvla.devices.place_model`; default cpu, float32), loaded once per process (a second call for the
    same unchanged file, `tokenizer` and placement returns the same object); bound to `session` (if given) by
    content id. `tokenizer`: the SentencePiece model of an official checkpoint folder (`load_checkpoint`). Do
    not change its weights in place: fine-tune a copy."""
    path = resolve(path).expanduser().resolve()
    if path.is_file() and path.suffix != ".safetensors":
        raise UserError(
            f"checkpoint {path} is not a .safetensors file; checkpoints load through safetensors only"
        )
    # the tokenizer makes the processor: the same weights with another tokenizer are another model object
    tok = Path(tokenizer).expanduser().resolve() if tokenizer is not None else None
    placement = (resolve_device(device or "cpu"), resolve_dtype(dtype))
    key = (*_stamp(path), *(_stamp(tok) if tok is not None else ()), *map(str, placement))
    with _MODELS_LOCK:
        model = _MODELS.get(key)
        if model is None:
            model, extras = load_checkpoint(path, tokenizer)
            place_model(model.eval(), *placement)
            _MODELS[key] = model
            _EXTRAS[model], _PATHS[model] = extras, path
    if session is not None:
        model_id(session, model)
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
        path = _PATHS.get(model)
        if path is None:
            path = session.root / "models" / f"{state_digest(model)[:20]}.safetensors"
            if not path.exists():
                save_checkpoint(path, model, model_extras(model))
        ids[session.root] = session.bind_checkpoint(path)
    return ids[session.root]


# --- datasets --------------------------------------------------------------------------------------------------


def skill_names(root: str | Path) -> list[str] | None:
    """The dataset's skill vocabulary (ids index it) from `meta/suite.json`, if it has one."""
    suite = resolve(root) / "meta" / "suite.json"
    return list(json.loads(suite.read_text())["skills"]) if suite.is_file() else None


def missing_labels(dataset, cameras: Sequence[str | None] | None = None) -> dict[str, str]:
    """The annotations a dataset (`open_dataset`, or a FrameDataset's `source`) lacks, each with the sentence
    that says so: "object" (no mask column for any of `cameras`, default the dataset's), "skill" (no skill ids),
    "depth" (no depth); {} when it has them all."""
    features = dataset.features
    slots = [c for c in (dataset.camera_keys if cameras is None else cameras) if c is not None]
    missing = {}
    if not any(mask_key(c) in features for c in slots):
        columns = ", ".join(mask_key(c) for c in slots)
        missing["object"] = f"no object masks in this dataset ({columns})"
    if SKILL_KEY not in features:
        missing["skill"] = f"no skill ids in this dataset ({SKILL_KEY})"
    if PRIMARY_DEPTH not in features:
        missing["depth"] = f"no depth in this dataset ({PRIMARY_DEPTH})"
    return missing


def open_frames(root: str | Path | Dataset, model: Pi0Model) -> FrameDataset:
    """The dataset at `root` (`demo:data` resolves; an opened `guidedvla.data.open_dataset` keeps its camera
    mapping) as the model sees it, through the checkpoint's processor (`guidedvla.processor.processor_for`: its
    camera slots, tokenizer and training stats), with object targets and soft skill labels where the dataset has
    masks and skill ids (the probes that need them say so)."""
    cfg = model.config
    source = open_dataset(root, cache_episodes=1)
    processor = processor_for(cfg, model_extras(model), source)
    num_skills = None
    if SKILL_KEY in source.features:
        num_skills = model.guidance.skill_num_classes if model.guidance.uses_skill else None
        num_skills = num_skills or len(skill_names(source.root) or ()) or model.guidance.skill_num_classes
    has_masks = any(k is not None and mask_key(k) in source.features for k in processor.slot_keys)
    return FrameDataset.for_model(
        source, cfg, processor=processor, num_skills=num_skills, object_targets=has_masks
    )


def frames_processor(frames: FrameDataset) -> Processor:
    """The processor `open_frames` read the dataset through."""
    if frames.processor is None:
        raise UserError("this FrameDataset was not opened through a checkpoint's processor; use open_frames")
    return frames.processor


def collate(frames: FrameDataset, items: Sequence[int]) -> TrainingBatch:
    """The model inputs and targets of some FrameDataset items, tokenised with the processor's tokenizer."""
    processor = frames_processor(frames)
    return Collate(processor.tokenizer, processor.max_token_len)([frames[int(i)] for i in items])


# --- the batched pass ------------------------------------------------------------------------------------------


def batch_noise(model: Pi0Model, seed: int, episode: int, frames: Sequence[int]) -> torch.Tensor:
    """[B, A, action_dim]: `frame_noise` of each frame."""
    cfg = model.config
    return torch.stack(
        [frame_noise(seed, episode, int(t), cfg.action_horizon, cfg.action_dim) for t in frames]
    )


def _reduce(model: Pi0Model, rec: Record, layers: list[int]) -> dict[str, torch.Tensor]:
    """One step's record -> per-frame reductions: [B, L, N, ...] arrays plus per-layer head masks."""
    layout = model.key_layout()
    N = model.config.expert.num_heads
    V, P = layout.num_cameras, layout.tokens_per_view
    q0 = layout.action_rows.start  # first action query row
    A = layout.action_horizon
    B = next(iter(next(iter(rec.places.values())).values())).shape[0]
    attn = torch.zeros(B, len(layers), N, V * P)
    argmax = torch.zeros(B, len(layers), N, A, dtype=torch.int16)
    heads_out = None
    attn_heads = torch.zeros(len(layers), N, dtype=torch.bool)
    depth, depth_heads = None, torch.zeros(len(layers), N, dtype=torch.bool)
    state = [layout.state] if layout.state_token else []
    types = [layout.images, layout.language, *state, layout.actions]  # `token_types` order
    key_mass = torch.zeros(B, len(layers), N, len(types))
    entropy = torch.zeros(B, len(layers), N)
    for i, layer in enumerate(layers):
        # each head from the place its factor lives in (official: object and skill heads in the origin)
        for where in (place(layer, kind) for kind in LAYER_KINDS):
            fields = rec.places.get(where, {})
            if "head_out" in fields:
                out_heads = list(rec.heads[f"{where}.head_out"])
                ho = fields["head_out"][:, :, q0:].float().mean(2)  # [B, n, H]
                if heads_out is None:
                    heads_out = torch.zeros(B, len(layers), N, ho.shape[-1])
                heads_out[:, i, out_heads] = ho
            if "pattern" in fields:
                hs = list(rec.heads[f"{where}.pattern"])
                image = fields["pattern"][:, :, q0:, layout.images].float()  # [B, n, A, V*P]
                attn[:, i, hs] = image.mean(2)
                argmax[:, i, hs] = image.argmax(-1).to(torch.int16)
                attn_heads[i, hs] = True
                joint = fields["pattern"][:, :, q0:].float()  # [B, n, A, S] over the joint keys
                for y, keys in enumerate(types):
                    key_mass[:, i, hs, y] = joint[..., keys].reshape(*joint.shape[:3], -1).sum(-1).mean(2)
                entropy[:, i, hs] = -torch.special.xlogy(joint, joint).sum(-1).mean(2)
            if "depth_pattern" in fields:
                hs = list(rec.heads[f"{where}.depth_pattern"])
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
        "key_mass": key_mass,
        "entropy": entropy,
    }
    if depth is not None:
        out |= {"depth_attn": depth, "depth_heads": depth_heads}
    if SKILL in rec.places:
        out["skill_logits"] = rec.get(SKILL, "logits").float()
    return out


def head_places(model: Pi0Model, layers: Sequence[int]) -> list[list[str]]:
    """[L][N] the place each head of each layer is read from: in a guided layer where its factor lives
    (`GuidanceConfig.head_reads`), elsewhere the main attention."""
    reads = model.guidance.head_reads(model.config.expert.num_heads)
    return [[place(i, r if i in model.guided_layers else "attn") for r in reads] for i in layers]


def recorded_layers(model: Pi0Model, spec: ExtractSpec) -> list[int]:
    """The expert layers `spec` records on `model` (UserError for a layer the model does not have)."""
    depth = model.config.expert.depth
    layers = list(range(depth)) if spec.layers is None else list(spec.layers)
    if not all(0 <= layer < depth for layer in layers):
        raise UserError(
            f"extraction layers {layers} are not all among the model's expert layers 0..{depth - 1}"
        )
    return layers


def interventions(spec: ExtractSpec, object_maps: torch.Tensor | None = None) -> list[Intervention]:
    """The edits `spec` runs the model under (depth mix, clamped object mass; `object_maps` [B, V, P])."""
    intervene: list[Intervention] = []
    if spec.depth_delta is not None:
        intervene.append(depth_mix(spec.depth_delta, spec.seed, spec.depth_stats))
    if spec.clamp_alpha is not None:
        if object_maps is None:
            raise ValueError("clamp_alpha needs the batch's object maps")
        intervene.append(ClampObjectMass(float(spec.clamp_alpha), object_maps.float()))
    return intervene


@torch.no_grad()
def run_batch(
    model: Pi0Model,
    obs,
    noise: torch.Tensor,
    spec: ExtractSpec,
    object_maps: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Reductions of one batch of observations with a step axis: attn [B, K, L, N, V, P], argmax
    [B, K, L, N, A], head_out [B, K, L, N, H], where the model has them depth_attn [B, K, L, N, Td] and
    skill_logits [B, K, C]; the per-layer head masks attn_heads / depth_heads [L, N]; and with steps="all" the
    sampled chunk `actions` [B, A, 32] (normalised)."""
    layers = recorded_layers(model, spec)
    intervene = interventions(spec, object_maps)
    capture = Capture(layers=layers, heads="all", path="auto", head_outputs=True, steps=spec.steps)
    out: dict[str, torch.Tensor] = {}
    if spec.steps == "first":
        # the first Euler step alone: v(x_1 = noise, t = 1) against the cached prefix
        cache = model.encode_prefix(obs, intervene)
        _, rec = model.denoise_step(obs.state, cache, noise, torch.ones(obs.batch_size), capture, intervene)
        records = [rec.to(obs.images.device)]  # recorded on the model's device
    else:
        actions, trace = model.sample_actions(
            obs, noise, spec.num_steps or model.config.num_steps, capture=capture, intervene=intervene
        )
        records = trace.steps
        out["actions"] = actions.float()
    reduced = [_reduce(model, r, layers) for r in records]
    for key in reduced[0]:
        if key in ("attn_heads", "depth_heads"):
            out[key] = reduced[0][key]
        else:
            out[key] = torch.stack([r[key] for r in reduced], 1)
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
    items = items[np.unique(np.linspace(0, len(items) - 1, min(max_frames, len(items))).astype(int))]
    feats = torch.cat(
        [
            model.depth_features(collate(frames, items[b : b + 64]).observation)
            for b in range(0, len(items), 64)
        ]
    )
    mean, std = channel_stats(feats)
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


def depth_mix(delta: float, seed: int, stats: tuple[tuple[float, ...], tuple[float, ...]] | None) -> MixDepth:
    """MixDepth at `delta` whose noise has `stats` (from depth_feature_stats; None: each batch's own)."""
    mean, std = (torch.tensor(v) for v in stats) if stats else (None, None)
    return MixDepth(float(delta), seed=seed, mean=mean, std=std)


@torch.no_grad()
def sample(
    model: Pi0Model,
    frames: FrameDataset,
    episode: int,
    frame_indices: Sequence[int],
    intervene: Sequence[Intervention] = (),
    seed: int = 0,
) -> np.ndarray:
    """The action chunks [B, A, D] (dataset units) of some frames of an episode, sampled with the frames' own
    noise (the extraction's, so a "what if" differs from the record only by `intervene`)."""
    items = frames.episode_items(episode)
    batch = collate(frames, [items.start + int(t) for t in frame_indices])
    noise = batch_noise(model, seed, episode, frame_indices)
    actions = model.sample_actions(batch.observation, noise=noise, intervene=list(intervene))
    return frames_processor(frames).env_action(actions, raw_states(frames, episode)[list(frame_indices)])


def raw_states(frames: FrameDataset, episode: int) -> np.ndarray:
    """[T, D] the episode's raw robot states (what a processor with delta actions adds back to a chunk)."""
    items = frames.episode_items(episode)
    column = frames.source.read_episode(episode, [STATE_KEY])[STATE_KEY]
    return np.asarray(column, dtype=np.float32).reshape(items.stop - items.start, -1)


def _targets(batch: TrainingBatch, model: Pi0Model) -> dict[str, torch.Tensor]:
    targets = {
        "object_maps": batch.targets.object_maps > 0,
        "object_valid": batch.targets.object_valid,
        "image_masks": batch.observation.image_masks,
    }
    if batch.targets.skill_soft is not None:
        targets["skill_soft"] = batch.targets.skill_soft
    if batch.depth is not None and model.guidance.uses_depth:
        targets["depth_target"] = _depth_target(batch.depth, model.guidance.depth_grid)
    return targets


# on_batch(done, total, partial) after each batch (done: frames computed; partial: every frame, zeros where not
# computed yet); returning False stops the extraction (nothing is saved)
OnBatch = Callable[[int, int, EpisodeRecord], bool | None]


class EpisodeBuffer:
    """An episode's record filled block by block, in any order (the workbench analyses the frames on screen
    first): the per-frame reductions of the frames computed so far, never their activations. The blocks are
    fixed by the spec (`first_batch` frames, then `spec.batch_size` each), so a buffer filled in any order holds
    exactly, bit for bit, what one filled in order holds (a batch's composition changes float32 sums)."""

    def __init__(
        self,
        model: Pi0Model,
        frames: FrameDataset,
        episode: int,
        spec: ExtractSpec,
        first_batch: int | None = None,
    ):
        items = frames.episode_items(episode)
        self.model, self.frames, self.episode, self.spec = model, frames, episode, spec
        self.start, self.num_frames = items.start, items.stop - items.start
        layers = recorded_layers(model, spec)
        self.meta = {
            "episode": episode,
            "task": frames.source.task(episode),
            "num_layers": model.config.expert.depth,
            "layers": layers,
            "places": head_places(model, layers),
        }
        T = self.num_frames
        # `first_batch` frames first (a first overlay in a fraction of a batch's time), then batch_size each
        head = min(first_batch, T) if 0 < (first_batch or 0) < spec.batch_size and T else 0
        self.blocks = ([(0, head)] if head else []) + [
            (b, min(b + spec.batch_size, T)) for b in range(head, T, spec.batch_size)
        ]
        self.done = np.zeros(T, dtype=bool)  # the frames whose reductions are in the buffer
        self._per_frame: dict[str, np.ndarray] = {}  # [T, ...] each, allocated at the first block
        self._fixed: dict[str, np.ndarray] = {}
        self._states: np.ndarray | None = None  # the raw states, read once where the chunks need them
        if SKILL_KEY in frames.source.features:
            ids = frames.source.read_episode(episode, [SKILL_KEY])[SKILL_KEY]
            self._per_frame["skill_id"] = np.asarray(ids, dtype=np.int64).reshape(-1)

    @property
    def complete(self) -> bool:
        return bool(self.done.all())

    def compute(self, i: int) -> None:
        """Run block i through the model and keep its reductions (its prefix K/V and captures are freed)."""
        lo, hi = self.blocks[i]
        frames, model, spec = self.frames, self.model, self.spec
        batch = collate(frames, range(self.start + lo, self.start + hi))
        noise = batch_noise(model, spec.seed, self.episode, batch.frame_index.tolist())
        maps = batch.targets.object_maps * batch.targets.object_valid[..., None]
        out = run_batch(model, batch.observation, noise, spec, maps)
        if "actions" in out:
            if self._states is None:
                self._states = raw_states(frames, self.episode)
            chunk = frames_processor(frames).env_action(out["actions"], self._states[lo:hi])
            out["actions"] = torch.from_numpy(chunk)
        for key, value in (out | _targets(batch, model)).items():
            if key in ("attn_heads", "depth_heads"):
                self._fixed[key] = value.numpy()
                continue
            # attention maps are probabilities: float16 keeps them (~1 MB per frame for a full pi0 otherwise)
            dtype = np.float16 if key.endswith("attn") else value.numpy().dtype
            if key not in self._per_frame:
                self._per_frame[key] = np.zeros((self.num_frames, *value.shape[1:]), dtype)
            self._per_frame[key][lo:hi] = value.numpy()
        self.done[lo:hi] = True

    def tensors(self, frames: int | None = None) -> dict[str, np.ndarray]:
        """Views (no copy) of the arrays over the first `frames` frames (all); only `done` frames hold values."""
        return {k: v[:frames] for k, v in self._per_frame.items()} | self._fixed

    def record(self, frames: int | None = None) -> EpisodeRecord:
        """The record so far over the first `frames` frames (all): a frame not `done` holds zeros."""
        return EpisodeRecord.from_tensors(self.tensors(frames), self.meta)

    def result(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """(tensors, meta) of the complete record, as the session stores it (ValueError while frames are
        missing: a partial record is never stored as the episode's)."""
        if not self.complete:
            raise ValueError(f"episode {self.episode}: {int((~self.done).sum())} frames are not computed yet")
        tensors = self.tensors()
        check_no_nan(tensors, f"the extraction of episode {self.episode}")
        return tensors, self.meta


def in_order(buffer: EpisodeBuffer) -> int:
    """The first block of `buffer` not computed yet."""
    return next(i for i, (lo, _) in enumerate(buffer.blocks) if not buffer.done[lo])


def _compute_episode(
    model: Pi0Model,
    frames: FrameDataset,
    episode: int,
    spec: ExtractSpec,
    progress: bool,
    on_batch: OnBatch | None,
    first_batch: int | None = None,
    buffer: EpisodeBuffer | None = None,
    next_block: Callable[[EpisodeBuffer], int] = in_order,
) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    buffer = buffer or EpisodeBuffer(model, frames, episode, spec, first_batch)
    T = buffer.num_frames
    with tqdm(total=len(buffer.blocks), desc=f"episode {episode}", disable=not progress, leave=False) as bar:
        while not buffer.complete:
            buffer.compute(next_block(buffer))
            bar.update()
            if on_batch is not None and on_batch(int(buffer.done.sum()), T, buffer.record()) is False:
                return None
    return buffer.result()


def _check_episode(frames: FrameDataset, episode: int) -> None:
    if episode not in frames.episodes:
        raise UserError(
            f"episode {episode} is out of range: {frames.source.root} has episodes 0..{frames.source.num_episodes - 1}"
        )


def _cache(model: Pi0Model, frames: FrameDataset, episode: int, session: Session, spec: ExtractSpec):
    key = {
        "checkpoint": model_id(session, model),
        "dataset": session.bind_dataset(frames.source.root),
        "episode": int(episode),
        "cameras": [frames.source.source_key(c) if c else "" for c in frames.cameras],  # the dataset's keys
        # what the model sees of the data: stats, tokenizer (an official checkpoint's may come from --tokenizer,
        # outside the checkpoint's files), camera slots, resize
        "processor": hashlib.sha256(frames_processor(frames).to_json().encode()).hexdigest()[:16],
        "capture": spec.key(),
        # a bfloat16 model's records are another extraction (float32 ones keep their key)
        **({"dtype": "bfloat16"} if model.compute_dtype == torch.bfloat16 else {}),
    }
    return session.cache(NAMESPACE, key, schema=SCHEMA)


def cached_episode(
    model: Pi0Model, frames: FrameDataset, episode: int, session: Session, spec: ExtractSpec | None = None
) -> EpisodeRecord | None:
    """The episode's record if `session` holds it already (no forward pass), else None. For a spec of some
    layers, a record of every layer under the same spec serves too (cut down to the spec's layers)."""
    spec = spec or ExtractSpec()
    _check_episode(frames, episode)
    for candidate in dict.fromkeys([spec, dataclasses.replace(spec, layers=None)]):
        record = _cache(model, frames, episode, session, candidate).load()
        if record is not None:
            found = EpisodeRecord.from_tensors(record.tensors, record.meta)
            # every record under one spec holds the same layers, whichever entry it was read from
            return found if spec.layers is None else found.select_layers(spec.layers)
    return None


def extract_episode(
    model: Pi0Model,
    frames: FrameDataset,
    episode: int,
    session: Session,
    spec: ExtractSpec | None = None,
    *,
    progress: bool = False,
    on_batch: OnBatch | None = None,
    first_batch: int | None = None,
    buffer: EpisodeBuffer | None = None,
    next_block: Callable[[EpisodeBuffer], int] = in_order,
) -> EpisodeRecord | None:
    """The `EpisodeRecord` of one episode under `model`, computed once and cached in `session` (or read back:
    `cached_episode`). `on_batch` sees the partial record after each batch; when it returns False the
    extraction stops, nothing is saved and None is returned. `first_batch` frames go first in a batch of their
    own (the workbench's first overlay); the record differs from one batched by `spec.batch_size` alone by
    float32 rounding only (batches change the order of sums). `buffer` (an `EpisodeBuffer` of this episode,
    made with the same `first_batch`) resumes an extraction stopped before: the frames it holds are not computed
    again; `next_block(buffer)` picks each next block (the workbench: the frame on screen first). The record is
    the same, bit for bit, in any order.

    Raises UserError for an episode out of range or a computation that produced NaNs."""
    spec = spec or ExtractSpec()
    cached = cached_episode(model, frames, episode, session, spec)
    if cached is not None:
        return cached
    computed = _compute_episode(
        model, frames, episode, spec, progress, on_batch, first_batch, buffer, next_block
    )
    if computed is None:
        return None
    record = _cache(model, frames, episode, session, spec).save(*computed)
    return EpisodeRecord.from_tensors(record.tensors, record.meta)


def extract(
    model: Pi0Model,
    frames: FrameDataset,
    session: Session,
    spec: ExtractSpec | None = None,
    *,
    episodes: Sequence[int] | None = None,
    step: str | int = "first",
    progress: bool = True,
) -> list[StepRecord]:
    """`extract_episode` over `episodes` (default: all of the dataset's), read at denoising `step` ("first",
    "mean" or an index: `EpisodeRecord.at`), with a progress bar over episodes."""
    episodes = list(frames.episodes if episodes is None else episodes)
    for e in episodes:
        _check_episode(frames, e)
    return [
        extract_episode(model, frames, e, session, spec).at(step)
        for e in tqdm(episodes, desc="extract", disable=not progress, unit="episode")
    ]
