"""Training samples from a LeRobot dataset (v3.0 or v2.1, `guidedvla.data.open_dataset`): one item per frame,
collated into model inputs and targets.

Each episode is decoded and annotated once (videos resized to the model size, state/actions normalised,
patch coverage and soft skill labels computed for every step) and kept in a bounded LRU cache; `preload()`
fills it for the whole dataset (training draws its own seeded batches: `guidedvla.train`).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.data import annotate
from guidedvla.data.open import DEPTH_KEY, SKILL_KEY, Dataset, mask_key, open_dataset
from guidedvla.errors import UserError
from guidedvla.observation import GuidanceTargets, Observation
from guidedvla.processor import resize_frames, to_model_range

DEFAULT_CAMERAS = ("observation.images.front", "observation.images.wrist", "observation.images.extra")
PRIMARY_DEPTH = DEPTH_KEY


def split_episodes(
    num_episodes: int, val_fraction: float = 0.07, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Seeded train/val split by episode (93:7 by default; at least one val episode when there are two)."""
    order = np.random.default_rng(seed).permutation(num_episodes)
    num_val = min(num_episodes - 1, max(1, round(num_episodes * val_fraction))) if num_episodes > 1 else 0
    return sorted(order[num_val:].tolist()), sorted(order[:num_val].tolist())


@dataclasses.dataclass
class EpisodeArrays:
    """One episode, decoded and annotated for the model."""

    images: np.ndarray  # [T, V, 3, S, S] uint8 (a missing camera is zeros)
    state: np.ndarray  # [T, 32] normalised
    actions: np.ndarray | None  # [T, 32] normalised; None when the targets are deltas to the state (raw_*)
    coverage: np.ndarray  # [T, V, P] mean mask coverage
    labelled: np.ndarray  # [V] the view has a mask feature
    skill_soft: np.ndarray | None  # [T, K]
    depth: np.ndarray | None  # [T, H, W] metres
    task: str
    # the model's prompt at every step [T] (`Processor.prompts`): the task for pi0, pi0.5's with that step's state
    prompts: list[str]
    # the raw action [T, D] and state [T, Ds] columns, kept when a processor's targets are deltas to the state
    # (delta_action_dims): each frame's chunk is made relative to the state at that frame
    raw_actions: np.ndarray | None = None
    raw_state: np.ndarray | None = None


class FrameDataset(torch.utils.data.Dataset):
    """Per frame t of each chosen episode: what the model sees at t and its targets.

    `cameras` are the dataset camera keys filling the model's view slots in order (a key the dataset lacks, or
    None, is an empty slot); a checkpoint's `processor` (guidedvla.processor) sets them and the normalisation.
    Items are dicts: images [V,3,S,S] float in [-1,1], image_masks [V] (False for a camera the dataset lacks,
    filled with -1 as pi0 does), task (the episode's), prompt (the model's: the task, or with a pi0.5 processor
    `pi05_prompt` with the frame's normalised state) and state_in_prompt (which of the two: how `Collate`
    tokenises it), state [32], actions [horizon, 32] and
    action_is_pad [horizon] (past the episode end the last action repeats and is marked pad; a processor with
    `delta_action_dims` makes the chunk's first dims deltas to the state at t, `Processor.model_actions`),
    object_maps / object_soft [V,P] and object_valid [V], skill_soft [K] (when num_skills is given), depth
    [H,W] metres of the primary camera and depth_valid (False for every item with `depth=False`),
    episode_index, frame_index.
    """

    def __init__(
        self,
        root: str | Path | Dataset,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        image_size: int = 112,
        patch_size: int = 14,
        horizon: int = 50,
        num_skills: int | None = None,
        episodes: Sequence[int] | None = None,
        tau: float = annotate.DEFAULT_TAU,
        pad: bool = False,
        cache_episodes: int = 16,
        std_floor: float = annotate.DEFAULT_STD_FLOOR,
        object_targets: bool = True,
        depth: bool = True,
        processor=None,
    ):
        self.source = open_dataset(root, cache_episodes=1)
        # False: skip the depth column (policy training never reads it; it is 40% of a preloaded dataset)
        self.load_depth = depth
        # a checkpoint's processor fixes the camera slots and the normalisation (its training data's stats)
        self.cameras = list(processor.slot_keys if processor is not None else cameras)
        self.processor = processor
        self.image_size, self.patch_size, self.horizon = image_size, patch_size, horizon
        # a processor's resize (openpi pads to square) wins: images and patch targets share its geometry
        self.num_skills, self.tau = num_skills, tau
        self.pad = processor.pad_images if processor is not None else pad
        present = [c for c in self.cameras if c in self.source.camera_keys]
        if not present:
            raise UserError(
                f"{self.source.root} has none of the cameras {self.cameras}; pass some of its camera keys "
                f"{self.source.camera_keys} as `cameras`."
            )
        if object_targets and not any(mask_key(c) in self.source.features for c in present):
            raise UserError(
                f"{self.source.root} has no object masks for {present}; collect with masks or pass "
                "object_targets=False."
            )
        if num_skills is not None:
            self.source.require(SKILL_KEY)
        if processor is not None:
            self.state_norm, self.action_norm = processor.state_norm, processor.action_norm
        else:
            self.state_norm = annotate.Normalizer.from_stats(
                self.source.stats, "observation.state", std_floor=std_floor
            )
            self.action_norm = annotate.Normalizer.from_stats(self.source.stats, "action", std_floor=std_floor)
        self.episodes = list(range(self.source.num_episodes)) if episodes is None else list(episodes)
        for e in self.episodes:
            self.source.episode(e)
        lengths = [int(self.source.episode(e)["length"]) for e in self.episodes]
        self._slots = {e: slot for slot, e in enumerate(self.episodes)}
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self._cache: collections.OrderedDict[int, EpisodeArrays] = collections.OrderedDict()
        self.cache_episodes = cache_episodes

    @classmethod
    def for_model(cls, root: str | Path | Dataset, config, **kwargs) -> FrameDataset:
        """The dataset as a model with this `Pi0Config` sees it: its camera slots, image and patch size, and
        action horizon; other FrameDataset arguments (e.g. the checkpoint's `processor`) pass through."""
        if kwargs.get("processor") is None:
            if config.family == "pi05":  # its prompt carries the state: only its processor writes it
                raise ValueError("a pi0.5 model reads frames through its processor; pass processor=")
            kwargs.setdefault("cameras", DEFAULT_CAMERAS[: config.num_cameras])
        return cls(
            root,
            image_size=config.vision.image_size,
            patch_size=config.vision.patch_size,
            horizon=config.action_horizon,
            **kwargs,
        )

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Dataset item -> (episode_index, frame_index)."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        slot = int(np.searchsorted(self._starts, index, side="right") - 1)
        return self.episodes[slot], index - int(self._starts[slot])

    def episode_items(self, episode: int) -> range:
        """The item indices of one episode's frames."""
        if episode not in self._slots:
            raise UserError(f"episode {episode} is not among this FrameDataset's episodes; pick one of them.")
        slot = self._slots[episode]
        return range(int(self._starts[slot]), int(self._starts[slot + 1]))

    def preload(self) -> None:
        """Decode and annotate every episode now and keep them all (memory: ~T*V*S*S*3 bytes per episode)."""
        self.cache_episodes = max(self.cache_episodes, len(self.episodes))
        for e in self.episodes:
            self.episode_arrays(e)

    def episode_arrays(self, episode: int) -> EpisodeArrays:
        if episode in self._cache:
            self._cache.move_to_end(episode)
            return self._cache[episode]
        arrays = self._load(episode)
        self._cache[episode] = arrays
        while len(self._cache) > self.cache_episodes:
            self._cache.popitem(last=False)
        return arrays

    def _load(self, episode: int) -> EpisodeArrays:
        source, S = self.source, self.image_size
        T = int(source.episode(episode)["length"])
        images = np.zeros((T, len(self.cameras), 3, S, S), dtype=np.uint8)  # channels-first, as served
        for v, camera in enumerate(self.cameras):
            if camera in source.camera_keys:
                images[:, v] = resize_frames(source.read_video(episode, camera), S, self.pad).transpose(
                    0, 3, 1, 2
                )
        keys = ["observation.state", "action"]
        masks = [mask_key(c) if c is not None and mask_key(c) in source.features else None for c in self.cameras]
        keys += [m for m in masks if m is not None]
        keys += [SKILL_KEY] if self.num_skills is not None else []
        keys += [PRIMARY_DEPTH] if self.load_depth and PRIMARY_DEPTH in source.features else []
        columns = source.read_episode(episode, keys)
        # a patch map [g, g] is resampled onto the model's grid over its camera's frame (H, W)
        frames_hw = [
            tuple(source.features[c]["shape"][:2]) if m in source.patch_grids else None
            for c, m in zip(self.cameras, masks, strict=True)
        ]
        coverage, labelled = annotate.views_coverage(
            [None if m is None else columns[m] for m in masks], T, S, self.patch_size, self.pad, frames_hw
        )
        skill_soft = None
        if self.num_skills is not None:
            skill_soft = annotate.soft_skill_labels(
                columns[SKILL_KEY], self.horizon, self.num_skills
            )
        state, actions = columns["observation.state"], columns["action"]
        deltas = self.processor is not None and self.processor.delta_action_dims > 0
        normalised, task = self.state_norm.normalize(state), source.task(episode)
        # the processor's own prompt builder, fed what `Processor.observation` feeds it: the unpadded state
        prompts = self.processor.prompts([task] * T, normalised[:, : state.shape[-1]]) if self.processor else [task] * T
        return EpisodeArrays(
            images=images,
            state=normalised,
            actions=None if deltas else self.action_norm.normalize(actions),
            coverage=coverage,
            labelled=labelled,
            skill_soft=skill_soft,
            depth=columns.get(PRIMARY_DEPTH),
            task=task,
            prompts=prompts,
            raw_actions=actions if deltas else None,
            raw_state=state if deltas else None,
        )

    def __getitem__(self, index: int) -> dict:
        episode, t = self.locate(index)
        arrays = self.episode_arrays(episode)
        T = len(arrays.state)
        chunk = np.minimum(np.arange(t, t + self.horizon), T - 1)  # past the end: repeat the last action
        if arrays.raw_actions is not None:  # openpi DeltaActions on the whole chunk with the state at t
            actions = self.processor.model_actions(arrays.raw_actions[chunk], arrays.raw_state[t])
        else:
            actions = arrays.actions[chunk]
        images = to_model_range(arrays.images[t])
        present = np.array([c in self.source.camera_keys for c in self.cameras])
        images[~present] = -1.0
        object_maps, object_valid = annotate.object_targets(arrays.coverage[t], self.tau, arrays.labelled)
        item = {
            "images": torch.from_numpy(images),
            "image_masks": torch.from_numpy(present),
            "task": arrays.task,
            "prompt": arrays.prompts[t],
            "state_in_prompt": self.processor is not None and self.processor.state_in_prompt,
            "state": torch.from_numpy(arrays.state[t]),
            "actions": torch.from_numpy(actions),
            "action_is_pad": torch.from_numpy(np.arange(t, t + self.horizon) >= T),
            "object_maps": torch.from_numpy(object_maps.astype(np.float32)),
            "object_soft": torch.from_numpy(arrays.coverage[t]),
            "object_valid": torch.from_numpy(object_valid),
            "depth_valid": arrays.depth is not None,
            "depth": torch.from_numpy(arrays.depth[t]) if arrays.depth is not None else torch.zeros(0, 0),
            "episode_index": episode,
            "frame_index": t,
        }
        if arrays.skill_soft is not None:
            item["skill_soft"] = torch.from_numpy(arrays.skill_soft[t])
        return item


@dataclasses.dataclass
class TrainingBatch:
    """A collated batch: model inputs, flow-matching targets and guidance targets."""

    observation: Observation
    actions: torch.Tensor  # [B, horizon, 32] normalised
    action_is_pad: torch.Tensor  # [B, horizon] bool
    targets: GuidanceTargets
    object_soft: torch.Tensor  # [B, V, P] coverage before thresholding
    depth: torch.Tensor | None  # [B, H, W] metres, primary camera
    prompts: list[str]
    episode_index: torch.Tensor  # [B]
    frame_index: torch.Tensor  # [B]

    def to(self, device: torch.device | str) -> TrainingBatch:
        moved = {
            f.name: getattr(self, f.name).to(device)
            for f in dataclasses.fields(self)
            if hasattr(getattr(self, f.name), "to")
        }
        return dataclasses.replace(self, **moved)


class Collate:
    """Stacks FrameDataset items and tokenises their prompts (e.g. with `guidedvla.tokenizer.WordTokenizer`) as
    the items say: pi0.5 prompts (`state_in_prompt`) as written, tasks as pi0 reads them; the same tokens
    `Processor.observation` gives for the frame."""

    def __init__(self, tokenizer, max_token_len: int):
        self.tokenizer, self.max_token_len = tokenizer, max_token_len

    def __call__(self, items: list[dict]) -> TrainingBatch:
        prompts = [item["prompt"] for item in items]
        full_prompts = {item.get("state_in_prompt", False) for item in items}
        if len(full_prompts) > 1:
            raise ValueError("a batch mixes pi0 tasks and pi0.5 prompts; collate items of one FrameDataset")
        tokens, token_masks = self.tokenizer(prompts, self.max_token_len, full_prompts=full_prompts.pop())

        def stack(key: str) -> torch.Tensor:  # numpy copies, unlike torch's, never wait on intra-op threads
            return torch.from_numpy(np.stack([item[key].numpy() for item in items]))

        return TrainingBatch(
            observation=Observation(
                images=stack("images"),
                image_masks=stack("image_masks"),
                tokens=tokens,
                token_masks=token_masks,
                state=stack("state"),
            ),
            actions=stack("actions"),
            action_is_pad=stack("action_is_pad"),
            targets=GuidanceTargets(
                object_maps=stack("object_maps"),
                object_valid=stack("object_valid"),
                skill_soft=stack("skill_soft") if "skill_soft" in items[0] else None,
            ),
            object_soft=stack("object_soft"),
            depth=stack("depth") if all(item["depth_valid"] for item in items) else None,
            prompts=prompts,
            episode_index=torch.tensor([item["episode_index"] for item in items]),
            frame_index=torch.tensor([item["frame_index"] for item in items]),
        )
