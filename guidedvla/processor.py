"""The one processor: how raw frames (a dataset's or the simulator's) become the model's `Observation`, and how the
model's normalised action chunks become raw actions again. Training writes it into the checkpoint (extra
`processor`); evaluation, the probes and the workbench read it back from there, so every consumer feeds the model
exactly what it was trained on (lerobot's configuration / modeling / processor split).

    processor = processor_for(model.config, extras, dataset)   # the checkpoint's, else the dataset's stats
    obs = processor.observation({"front": rgb[B, H, W, 3], ...}, state[B, D], prompts)
    raw = processor.env_action(chunk, state)                    # [B, horizon, 32] normalised -> [B, horizon, D]

Images: uint8 RGB per camera short name, resized to the model's image size with `resize_frames` (the patch
targets share its geometry), to [-1, 1] channels-first, camera-major in `cameras` order; slots past them are
filled with -1 and masked out, as pi0 pads missing cameras. State and actions: mean/std normalised with the
training data's stats and zero-padded to 32.

pi0.5 (`state_in_prompt`, lerobot 0.6.1's pi05 pipeline): state and actions are quantile-normalised
(`Normalizer` mode "quantile"), and the state reaches the model only as text: each task becomes
`pi05_prompt(task, normalised state)` = "Task: <task>, State: <256-bin ids>;\nAction: ", tokenised as written
(`<bos>` + its tokens, no newline appended); `Observation.state` still holds the normalised, padded state, which
the pi0.5 model does not read. The training and probe path (`FrameDataset` with this processor, `Collate`) builds
the same prompts through `Processor.prompts`.

Official (openpi) checkpoints: `Processor.openpi` reproduces openpi's pi0 LIBERO pipeline: PaliGemma SentencePiece
prompts, images resized with padding (`resize_with_pad`), z-score stats with eps 1e-6, and on the way out
Unnormalize + AbsoluteActions (the first `delta_action_dims` action dims are deltas to the state's, LIBERO's
`extra_delta_transform`) + LiberoOutputs (the first `action_out_dims` dims). Such a processor knows no camera
names (the checkpoint does not say); `processor_for` takes them from the dataset it reads.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from guidedvla.data import annotate
from guidedvla.data.annotate import Normalizer
from guidedvla.data.open import camera_key, camera_name
from guidedvla.errors import UserError
from guidedvla.observation import Observation
from guidedvla.tokenizer import Tokenizer, WordTokenizer, check_vocab, clean_prompt, tokenizer_from_json

SOURCE_KEY = "guidedvla.source"  # checkpoint extra: "official" for an imported official GuidedVLA checkpoint
MISSING_KEY = "guidedvla.missing"  # checkpoint extra: what an imported checkpoint's serving pipeline lacks
PALIGEMMA_VOCAB = 257152  # pi0 / pi0.5 at full size read prompts with PaliGemma's SentencePiece tokenizer
PROCESSOR_KEY = "processor"  # checkpoint extra holding `Processor.to_json()`
TOKENIZER_KEY = "tokenizer"  # checkpoint extra holding a bare tokenizer (checkpoints without a processor)
SLOT_ORDER = ("front", "wrist", "extra")  # the suite's cameras, in the model's view slots
# the left edges of lerobot / openpi's 256 state bins over [-1, 1): bin = digitize(x, edges) - 1, so x < -1 gives -1
STATE_BIN_EDGES = np.linspace(-1, 1, 256 + 1)[:-1]
# every word a pi0.5 prompt holds besides its task: the template's and each bin's ("-1" .. "255")
PI05_PROMPT_WORDS = "Task: , State: ;\nAction: " + " ".join(str(b) for b in range(-1, 256))


def state_bins(state: np.ndarray) -> np.ndarray:
    """A normalised state [..., d] -> its 256-bin ids as lerobot's / openpi's pi0.5 prompt prints them: int64
    floor((x + 1) * 128) clipped to -1..255 (x < -1 gives -1, x >= 1 gives 255), computed as their digitize."""
    return np.digitize(np.asarray(state), STATE_BIN_EDGES).astype(np.int64) - 1


def pi05_prompt(task: str, state: np.ndarray) -> str:
    """The pi0.5 prompt of one frame: its task (cleaned as lerobot does: strip, '_' and newlines -> spaces) and
    its normalised state [d] at its own dims, e.g. "Task: open the drawer, State: 102 3 138;\nAction: "."""
    state = np.asarray(state)
    if state.ndim != 1:
        raise ValueError(f"pi05_prompt takes one frame's state [d], got shape {state.shape}")
    bins = " ".join(str(int(b)) for b in state_bins(state))
    return f"Task: {clean_prompt(task)}, State: {bins};\nAction: "


def build_tokenizer(
    texts: Sequence[str], vocab_size: int, what: str, state_in_prompt: bool = False
) -> WordTokenizer:
    """The word tokenizer training builds over a dataset's task strings, with `state_in_prompt` also every word
    of the pi0.5 prompt template and state bins (`PI05_PROMPT_WORDS`: no bin is ever unknown); UserError when
    the words do not fit the model's vocabulary or there are none (every instruction word would be unknown)."""
    if not texts:
        raise UserError(f"{what} lists no task instructions (meta/tasks.parquet); collect it again")
    tokenizer = WordTokenizer.from_texts(list(texts) + ([PI05_PROMPT_WORDS] if state_in_prompt else []))
    check_vocab(
        tokenizer, vocab_size, f"the word tokenizer over {what}'s tasks", "use a model with a larger vocab_size"
    )
    return tokenizer


def resize_frames(frames: np.ndarray, image_size: int, pad: bool = False) -> np.ndarray:
    """uint8 [T,H,W,3] -> uint8 [T,S,S,3]: antialiased bilinear resize (PIL), stretched or padded with black
    (openpi `resize_with_pad`); the geometry is `annotate.resize_geometry`, shared with the patch targets."""
    T, H, W, _ = frames.shape
    if H == W == image_size:
        return frames
    geometry = annotate.resize_geometry(H, W, image_size, pad)
    h, w = geometry.resized_hw
    out = np.zeros((T, image_size, image_size, 3), dtype=np.uint8)
    for t, frame in enumerate(frames):
        resized = Image.fromarray(frame).resize((w, h), Image.Resampling.BILINEAR)
        out[t, geometry.offset_y : geometry.offset_y + h, geometry.offset_x : geometry.offset_x + w] = resized
    return out


def to_model_range(pixels: np.ndarray) -> np.ndarray:
    """uint8 pixels -> float32 in [-1, 1] (pi0's image range); numpy, not torch: on a busy 2-core machine a
    per-item torch op costs milliseconds in thread handoffs."""
    return pixels.astype(np.float32) * np.float32(1 / 127.5) - np.float32(1.0)


@dataclasses.dataclass
class Processor:
    """Raw frames <-> model inputs and outputs for one checkpoint (module docstring)."""

    tokenizer: Tokenizer
    state_norm: Normalizer
    action_norm: Normalizer
    # camera short names filling the first view slots; () for an imported checkpoint: `processor_for` fills them
    cameras: tuple[str, ...] = ("front", "wrist")
    num_views: int = 3
    max_token_len: int = 16
    image_size: int | None = None  # None: images are fed at their own size (the suite renders at model size)
    pad_images: bool = False  # resize keeping the aspect ratio, padded with black (openpi `resize_with_pad`)
    # the first n action dims are deltas to the state's first n (openpi DeltaActions / AbsoluteActions)
    delta_action_dims: int = 0
    action_out_dims: int | None = None  # raw action dims `env_action` returns; None: every dim of the stats
    # the most dataset cameras `processor_for` fills in (None: every view slot); openpi's LiberoInputs feeds pi0
    # base + left wrist only, the right-wrist slot is zeros with mask False
    max_cameras: int | None = None
    # pi0.5: the prompt is `pi05_prompt(task, normalised state)`, tokenised as written (module docstring)
    state_in_prompt: bool = False

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        if len(self.cameras) > self.num_views:
            raise UserError(f"{len(self.cameras)} cameras do not fit the model's {self.num_views} view slots")
        action_dims, state_dims = self.action_norm.size, self.state_norm.size
        if not 0 <= self.delta_action_dims <= min(action_dims, state_dims):
            raise UserError(
                f"delta_action_dims={self.delta_action_dims} must lie in 0..{min(action_dims, state_dims)} (the "
                "action and state dims of the stats)"
            )
        if self.max_cameras is not None and self.max_cameras < 1:
            raise UserError(f"max_cameras={self.max_cameras} must be at least 1 (or None: every view slot)")
        if self.action_out_dims is not None and not 0 < self.action_out_dims <= action_dims:
            raise UserError(
                f"action_out_dims={self.action_out_dims} must lie in 1..{action_dims} (the stats' dims)"
            )

    @classmethod
    def from_stats(
        cls, stats: Mapping, tokenizer: Tokenizer, norm_mode: annotate.NormMode = "mean_std", **kwargs
    ) -> Processor:
        """From a dataset's `meta/stats.json` contents (the keys `observation.state` and `action`), normalising
        both by `norm_mode` (pi0.5: "quantile")."""
        return cls(
            tokenizer=tokenizer,
            state_norm=Normalizer.from_stats(stats, "observation.state", mode=norm_mode),
            action_norm=Normalizer.from_stats(stats, "action", mode=norm_mode),
            **kwargs,
        )

    @classmethod
    def pi05(cls, stats: Mapping, tokenizer: Tokenizer, *, max_token_len: int = 200, **kwargs) -> Processor:
        """lerobot 0.6.1's pi0.5 pipeline over a dataset's stats: quantile-normalised state and actions, the
        state discretised into the prompt, 200 prompt tokens by default (PI05Config.tokenizer_max_length)."""
        return cls.from_stats(
            stats, tokenizer, "quantile", state_in_prompt=True, max_token_len=max_token_len, **kwargs
        )

    @classmethod
    def openpi(
        cls,
        tokenizer: Tokenizer,
        state_norm: Normalizer,
        action_norm: Normalizer,
        *,
        delta_action_dims: int = 6,
        action_out_dims: int = 7,
        max_cameras: int = 2,
        num_views: int = 3,
        max_token_len: int = 48,
        image_size: int = 224,
        cameras: Sequence[str] = (),
    ) -> Processor:
        """openpi's pi0 serving pipeline (the official LIBERO defaults: `make_bool_mask(6, -1)` deltas, 7 output
        dims, 48 prompt tokens, 224 px padded resize, two cameras: LiberoInputs' base and left wrist); cameras ()
        until `processor_for` names them."""
        return cls(
            tokenizer=tokenizer,
            state_norm=state_norm,
            action_norm=action_norm,
            cameras=tuple(cameras),
            num_views=num_views,
            max_token_len=max_token_len,
            image_size=image_size,
            pad_images=True,
            delta_action_dims=delta_action_dims,
            action_out_dims=action_out_dims,
            max_cameras=max_cameras,
        )

    @property
    def slot_keys(self) -> list[str | None]:
        """The dataset camera key of each of the model's view slots (None: an empty, masked slot)."""
        return [camera_key(c) for c in self.cameras] + [None] * (self.num_views - len(self.cameras))

    def images(self, rgb: Mapping[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 [B, H, W, 3] per camera short name -> images [B, V, 3, S, S] in [-1, 1] and masks [B, V]."""
        if not self.cameras:
            raise UserError(
                "this processor names no cameras (an imported checkpoint); read frames through "
                "processor_for(config, extras, dataset), which takes the dataset's cameras"
            )
        missing = [c for c in self.cameras if c not in rgb]
        if missing:
            raise UserError(f"the frames lack the camera(s) {missing} this checkpoint reads ({list(self.cameras)})")
        first = np.asarray(rgb[self.cameras[0]])
        B = first.shape[0]
        size = self.image_size or first.shape[1]
        pixels = np.zeros((B, self.num_views, size, size, 3), dtype=np.uint8)
        for v, cam in enumerate(self.cameras):
            pixels[:, v] = resize_frames(np.asarray(rgb[cam]), size, self.pad_images)
        images = torch.from_numpy(to_model_range(pixels.transpose(0, 1, 4, 2, 3)))
        masks = torch.zeros(B, self.num_views, dtype=torch.bool)
        masks[:, : len(self.cameras)] = True
        images[:, len(self.cameras) :] = -1.0
        return images, masks

    def prompts(self, tasks: Sequence[str], state: np.ndarray) -> list[str]:
        """The model's prompt strings for B frames from their tasks and normalised states [B, d] (at the data's
        own dims, not padded): the tasks themselves (pi0), or `pi05_prompt` of each (`state_in_prompt`). The one
        prompt builder: `observation` and `FrameDataset` both call it."""
        if not self.state_in_prompt:
            return list(tasks)
        return [pi05_prompt(task, s) for task, s in zip(tasks, np.asarray(state), strict=True)]

    def tokenize(self, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids and masks [B, max_token_len] of the strings `prompts` returned."""
        return self.tokenizer(list(prompts), self.max_token_len, full_prompts=self.state_in_prompt)

    def observation(
        self, rgb: Mapping[str, np.ndarray], state: np.ndarray, prompts: Sequence[str]
    ) -> Observation:
        """The model's input for B frames: RGB per camera short name [B, H, W, 3], raw state [B, D], and their
        tasks `prompts` (pi0.5: each written into `pi05_prompt` with its frame's normalised state)."""
        images, image_masks = self.images(rgb)
        raw = np.asarray(state, np.float32)
        normalised = self.state_norm.normalize(raw)
        tokens, token_masks = self.tokenize(self.prompts(prompts, normalised[:, : raw.shape[-1]]))
        return Observation(images, image_masks, tokens, token_masks, torch.from_numpy(normalised))

    def env_observation(self, frames: Sequence, instructions: Sequence[str]) -> Observation:
        """The input for simulator frames (`guidedvla.sim.env.Frame`: `.rgb` per camera, `.state`)."""
        rgb = {c: np.stack([f.rgb[c] for f in frames]) for c in self.cameras}
        return self.observation(rgb, np.stack([f.state for f in frames]), instructions)

    def env_action(self, chunk: torch.Tensor, state: np.ndarray | None = None) -> np.ndarray:
        """[B, horizon, 32] normalised -> [B, horizon, D] raw actions (D: `action_out_dims`, else the dataset's
        action dims). `state` [B, Ds], the raw state the chunk was predicted from, is needed when the first
        `delta_action_dims` dims are deltas: openpi's AbsoluteActions adds the state as its Unnormalize returns
        it (normalised and back, in float64)."""
        actions = self.action_norm.unnormalize(chunk.detach().float().cpu().numpy())
        if self.delta_action_dims:
            if state is None:
                raise UserError(
                    f"this checkpoint predicts its first {self.delta_action_dims} action dims as deltas to the "
                    "state; pass the state the chunk was predicted from to env_action"
                )
            n, state = self.delta_action_dims, np.asarray(state)
            if state.shape[-1] < n:
                raise UserError(
                    f"the state has {state.shape[-1]} dims; this checkpoint adds the first {n} to its actions"
                )
            actions[..., :n] += self.state_norm.round_trip(state[..., :n])[..., None, :]
        return np.asarray(actions[..., : self.action_out_dims], dtype=np.float32)

    def model_actions(self, actions: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Raw action chunks [..., horizon, D] and the raw state [..., Ds] they start from -> the model's
        normalised targets [..., horizon, 32]: the first `delta_action_dims` dims made deltas to the state (openpi
        DeltaActions, in the actions' own precision), then normalised; the inverse of `env_action`."""
        deltas = np.array(actions, copy=True)
        n = self.delta_action_dims
        deltas[..., :n] -= np.asarray(state)[..., None, :n]
        return self.action_norm.normalize(deltas)

    def to_json(self) -> str:
        return json.dumps(
            {
                "tokenizer": json.loads(self.tokenizer.to_json()),
                "state": _norm_json(self.state_norm),
                "action": _norm_json(self.action_norm),
                "cameras": list(self.cameras),
                "num_views": self.num_views,
                "max_token_len": self.max_token_len,
                "image_size": self.image_size,
                "pad_images": self.pad_images,
                "delta_action_dims": self.delta_action_dims,
                "action_out_dims": self.action_out_dims,
                "max_cameras": self.max_cameras,
                "state_in_prompt": self.state_in_prompt,
            }
        )

    @classmethod
    def from_json(cls, text: str) -> Processor:
        d = json.loads(text)
        # processors saved before the openpi and pi0.5 fields load with their defaults (mean/std, float32 stats,
        # no eps, no deltas, the task as the prompt)
        norm = {k: _norm_from_json(d[k]) for k in ("state", "action")}
        return cls(
            tokenizer=tokenizer_from_json(json.dumps(d["tokenizer"])),
            state_norm=norm["state"],
            action_norm=norm["action"],
            cameras=tuple(d["cameras"]),
            num_views=int(d["num_views"]),
            max_token_len=int(d["max_token_len"]),
            image_size=d.get("image_size"),
            pad_images=bool(d.get("pad_images", False)),
            delta_action_dims=int(d.get("delta_action_dims", 0)),
            action_out_dims=d.get("action_out_dims"),
            max_cameras=d.get("max_cameras"),
            state_in_prompt=bool(d.get("state_in_prompt", False)),
        )


def _norm_json(norm: Normalizer) -> dict:
    arrays = ("mean", "std") if norm.mode == "mean_std" else ("q01", "q99")
    return {
        "mode": norm.mode,
        **{name: getattr(norm, name).tolist() for name in arrays},
        "eps": norm.eps,
        "dtype": str(getattr(norm, arrays[0]).dtype),
    }


def _norm_from_json(d: Mapping) -> Normalizer:
    mode, dtype = d.get("mode", "mean_std"), d.get("dtype", "float32")
    arrays = ("mean", "std") if mode == "mean_std" else ("q01", "q99")
    values = {name: np.array(d[name], dtype) for name in arrays}
    if mode == "mean_std":
        return Normalizer(values["mean"], values["std"], eps=float(d.get("eps", 0.0)))
    return Normalizer(None, None, eps=float(d["eps"]), mode=mode, **values)


def saved_processor(config, extras: Mapping[str, str], what: str) -> Processor:
    """The processor training wrote into a checkpoint (extra `processor`), fitted to the model `config`: its
    camera slots, prompt length and image size (frames are resized to it). UserError when there is none, or
    when it feeds more cameras than the model has slots. `what` names the checkpoint in the message."""
    if PROCESSOR_KEY not in extras:
        raise UserError(
            f"{what} carries no '{PROCESSOR_KEY}' entry (tokenizer and training stats); use a checkpoint "
            "written by `guidedvla train`, or save one with extras={'processor': processor.to_json()}"
        )
    processor = Processor.from_json(extras[PROCESSOR_KEY])
    check_vocab(processor.tokenizer, config.vocab_size, f"{what}: its tokenizer")
    if processor.state_in_prompt != (config.family == "pi05"):
        raise UserError(
            f"{what}: its processor {'writes' if processor.state_in_prompt else 'does not write'} the state into "
            f"the prompt, but the model is a {config.family} (pi0.5 reads the state only from the prompt, pi0 only "
            "from its state token); the checkpoint is inconsistent, retrain or re-save it"
        )
    if len(processor.cameras) > config.num_cameras:
        raise UserError(
            f"{what}: its processor feeds {len(processor.cameras)} cameras to a model with "
            f"{config.num_cameras} camera slots; the checkpoint is inconsistent, retrain or re-save it"
        )
    processor.num_views, processor.max_token_len = config.num_cameras, config.max_token_len
    processor.image_size = config.vision.image_size
    return processor


def dataset_cameras(dataset) -> list[str]:
    """The short names of a dataset's cameras in slot order: the suite's (`front`, `wrist`, `extra`) first, as
    training fills the slots, then any others in the dataset's own order."""
    names = [camera_name(k) for k in dataset.camera_keys]
    known = [c for c in SLOT_ORDER if c in names]
    return known + [c for c in names if c not in known]


def _describe(dataset) -> str:
    describe = getattr(dataset, "describe_cameras", None)
    return describe() if describe else f"its cameras: {dataset_cameras(dataset)}"


def processor_for(config, extras: Mapping[str, str], dataset) -> Processor:
    """The processor of a checkpoint (model `config`, its string `extras`) reading `dataset` (a
    `guidedvla.data.open_dataset`, cameras by slot name): the one training wrote into the checkpoint
    (`saved_processor`), else the dataset's own
    stats, the checkpoint's bare tokenizer or the word tokenizer training would build over the dataset's tasks,
    and the dataset's cameras (`dataset_cameras`), as lerobot's pi05 pipeline (`Processor.pi05`) for a pi0.5
    model; a saved processor naming no cameras (an imported checkpoint) takes the dataset's first ones, at most
    its `max_cameras`. UserError when the checkpoint reads a camera the dataset lacks."""
    cameras = dataset_cameras(dataset)
    if not cameras:
        raise UserError(
            f"dataset {dataset.root} has no cameras (observation.images.*); collect it with cameras"
        )
    if PROCESSOR_KEY in extras:
        processor = saved_processor(config, extras, "the checkpoint")
        if not processor.cameras:
            limit = min(config.num_cameras, processor.max_cameras or config.num_cameras)
            processor.cameras = tuple(cameras[:limit])
        missing = [c for c in processor.cameras if c not in cameras]
        if missing:
            raise UserError(
                f"the checkpoint reads cameras {list(processor.cameras)}; dataset {dataset.root} as opened lacks "
                f"{missing} ({_describe(dataset)}); map them with --cameras "
                + ",".join(f"{c}=KEY" for c in processor.cameras)
            )
        return processor
    if extras.get(SOURCE_KEY) == "official":
        # its tokenizer is PaliGemma's and its stats are the training data's: a dataset's own would be wrong
        raise UserError(
            extras.get(MISSING_KEY)
            or "this official GuidedVLA checkpoint was opened without its serving pipeline; put the PaliGemma "
            "tokenizer.model beside model.safetensors or pass --tokenizer PATH, and keep its "
            "assets/<repo>/norm_stats.json"
        )
    pi05 = config.family == "pi05"
    if TOKENIZER_KEY not in extras and config.vocab_size == PALIGEMMA_VOCAB:
        # a word tokenizer over the dataset's tasks would feed PaliGemma's embedding arbitrary ids
        raise UserError(
            "this checkpoint has PaliGemma's vocabulary and no tokenizer; put PaliGemma's tokenizer.model beside "
            "its weights or pass --tokenizer PATH"
        )
    if TOKENIZER_KEY in extras:
        tokenizer = tokenizer_from_json(extras[TOKENIZER_KEY])
    else:
        tokenizer = build_tokenizer(dataset.tasks, config.vocab_size, f"dataset {Path(dataset.root)}", pi05)
    return (Processor.pi05 if pi05 else Processor.from_stats)(
        dataset.stats,
        tokenizer,
        cameras=tuple(cameras[: config.num_cameras]),
        num_views=config.num_cameras,
        max_token_len=config.max_token_len,
        image_size=config.vision.image_size,
        pad_images=True,  # openpi / lerobot resize_with_pad: non-square cameras keep their aspect
    )
