"""Where episodes come from: a LeRobot v3.0 or v2.1 dataset folder (`guidedvla.data.open_dataset`: what `guidedvla
collect` writes, or a hub dataset under canonical names), read lazily.

An `Episode` holds what one replay needs, at the dataset's own resolution: RGB per camera, front depth in
metres, the stage-aware object mask per camera, raw state / action vectors, skill ids and the episode's
metadata (task, instruction, expert success, perturbation). Axes: T time, H/W pixels, D raw dims.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import numpy as np

from guidedvla.data.batches import PRIMARY_DEPTH
from guidedvla.data.open import SKILL_KEY, Dataset, camera_name, mask_key, open_dataset
from guidedvla.errors import UserError


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """One row of the episode list."""

    index: int
    length: int
    task: str
    instruction: str
    expert_success: bool | None
    perturbation: str
    policy_success: bool | None = None  # when the episode was rolled out by a policy (meta "policy_success")

    def label(self) -> str:
        ok = {True: "ok", False: "fail", None: "?"}
        policy = "" if self.policy_success is None else f", policy {ok[self.policy_success]}"
        expert = ok[self.expert_success]
        return f"{self.index}: {self.task} [{self.perturbation}] expert {expert}{policy} ({self.length} f)"


@dataclasses.dataclass
class Episode:
    info: EpisodeInfo
    cameras: dict[str, np.ndarray]  # short name ("front") -> uint8 [T, H, W, 3]
    depth: np.ndarray | None  # float32 [T, H, W] metres, primary camera
    masks: dict[str, np.ndarray]  # short name -> uint8 [T, H, W]
    state: np.ndarray  # [T, D]
    actions: np.ndarray  # [T, D]
    skill_ids: np.ndarray | None  # int [T]

    @property
    def length(self) -> int:
        return len(self.state)


class DatasetSource:
    """Episodes of one LeRobot dataset; decoded episodes are kept in a small LRU (thread-safe)."""

    def __init__(self, root: str | Path | Dataset, cameras: str | None = None):
        if not isinstance(root, Dataset):
            root = Path(root).expanduser().resolve()
            if not (root / "meta" / "info.json").is_file():
                raise UserError(
                    f"{root} is not a LeRobot dataset (no meta/info.json); pass a LeRobot v3.0 or v2.1 dataset "
                    "folder (e.g. what `guidedvla collect` wrote), or use --demo"
                )
        self.dataset = open_dataset(root, cameras, cache_episodes=4)
        self.root = self.dataset.root
        if self.dataset.num_episodes == 0:
            raise UserError(f"{self.root} holds no episodes yet; collect some first")
        self.camera_keys = list(self.dataset.camera_keys)
        self.cameras = [camera_name(k) for k in self.camera_keys]
        self.fps = self.dataset.fps
        suite = self.root / "meta" / "suite.json"
        self.skill_names: list[str] = json.loads(suite.read_text())["skills"] if suite.is_file() else []
        self._lock = threading.Lock()

    @property
    def stats(self) -> dict:
        return self.dataset.stats

    @property
    def tasks(self) -> list[str]:
        return list(self.dataset.tasks)

    def episodes(self) -> list[EpisodeInfo]:
        return [self.info(e) for e in range(self.dataset.num_episodes)]

    def info(self, e: int) -> EpisodeInfo:
        row = self.dataset.episode(e)
        success, policy = row.get("success"), row.get("policy_success")
        return EpisodeInfo(
            index=e,
            length=int(row["length"]),
            task=str(row.get("task_name") or row["tasks"][0]),
            instruction=str(row.get("instruction") or row["tasks"][0]),
            expert_success=None if success is None else bool(success),
            perturbation=str(row.get("perturbation") or "none"),
            policy_success=None if policy is None else bool(policy),
        )

    def load(self, e: int) -> Episode:
        """Decode episode `e` (UserError naming the valid range when out of range)."""
        with self._lock:
            ds = self.dataset
            info = self.info(e)
            cameras = {
                name: ds.read_video(e, key) for name, key in zip(self.cameras, self.camera_keys, strict=True)
            }
            keys = ["observation.state", "action"]
            keys += [k for k in (PRIMARY_DEPTH, SKILL_KEY) if k in ds.features]
            cols = ds.read_episode(e, keys)
            masks = {  # pixel masks at the camera's resolution (a patch map drawn as its cells)
                name: ds.mask_pixels(e, key)
                for name, key in zip(self.cameras, self.camera_keys, strict=True)
                if mask_key(key) in ds.features
            }
            skill = cols.get(SKILL_KEY)
            return Episode(
                info=info,
                cameras=cameras,
                depth=cols.get(PRIMARY_DEPTH),
                masks=masks,
                state=np.asarray(cols["observation.state"], np.float32),
                actions=np.asarray(cols["action"], np.float32),
                skill_ids=None if skill is None else np.asarray(skill).reshape(-1).astype(np.int64),
            )
