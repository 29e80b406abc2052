"""One way to open a dataset: `open_dataset(root, cameras=None)` reads a LeRobot v3.0 or v2.1 (v2.0) folder and
presents it under the project's canonical feature names, whatever its files call them:

    observation.images.<slot>        cameras, by the model's slot names (front, wrist, ...)
    observation.state, action        state and action vectors (openpi's LIBERO layout: `state`, `actions`)
    observation.object_mask.<slot>   object masks: pixel masks [H, W] of the camera, or patch maps [g, g] (the
                                     official GuidedVLA columns `agentview_attention_object_mask`, ...), whose
                                     canonical feature carries `patch_grid` [g_h, g_w]
    observation.skill_id, observation.depth

Cameras are mapped explicitly (`cameras="front=observation.images.image,wrist=wrist_image"`: slot = the dataset's
camera key; only the named cameras are read, in that order) or inferred from well-known names (`image`,
`agentview_image`, `base_0_rgb` -> front; `wrist_image`, `eye_in_hand_image`, `left_wrist_0_rgb` -> wrist; a
suite key `observation.images.X` -> X). `Dataset.describe_cameras()` says which mapping was used; every command
prints it when a camera is renamed. Annotations are optional: a dataset without masks, skill ids or depth opens,
and what needs them says which column it lacks.

Every reader of a dataset goes through here: training (`FrameDataset`), the probes, the sweeps, `guidedvla
inspect` and the workbench (the demo build copies v3.0 episodes with the v3.0 reader and writer themselves). A
`Dataset` passed where a root is expected is reopened with the same mapping (its own caches, so threads never
share one).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from guidedvla.data.lerobot.reader import LeRobotV3Dataset, _read_json
from guidedvla.data.lerobot.reader_v21 import LeRobotV21Dataset
from guidedvla.demo import resolve
from guidedvla.errors import UserError

CAMERA_PREFIX = "observation.images."
MASK_PREFIX = "observation.object_mask."
STATE_KEY, ACTION_KEY = "observation.state", "action"
SKILL_KEY, DEPTH_KEY = "observation.skill_id", "observation.depth"
PATCH_MAP_SUFFIX = "_attention_object_mask"  # the official GuidedVLA data's patch-map columns
# the dataset names of the canonical vectors, in the order they are looked for
ALIASES = {
    STATE_KEY: (STATE_KEY, "state", "observation.states"),
    ACTION_KEY: (ACTION_KEY, "actions"),
    SKILL_KEY: (SKILL_KEY, "skill_id"),
    DEPTH_KEY: (DEPTH_KEY,),
}
# camera names used by openpi (LIBERO, ALOHA, DROID), robosuite, lerobot and the GuidedVLA data, by model slot
CAMERA_SLOTS = {
    "front": (
        "front",
        "image",
        "agentview",
        "agentview_image",
        "agentview_rgb",
        "base_0_rgb",
        "base",
        "top",
        "cam_high",
        "exterior_image_1_left",
    ),
    "wrist": (
        "wrist",
        "wrist_image",
        "eye_in_hand",
        "eye_in_hand_image",
        "eye_in_hand_rgb",
        "robot0_eye_in_hand_image",
        "left_wrist_0_rgb",
        "cam_left_wrist",
        "wrist_image_left",
        "image2",  # lerobot's LIBERO datasets: observation.images.image2 is the wrist camera
    ),
    "extra": ("extra", "right_wrist_0_rgb", "cam_right_wrist", "wrist_image_right"),
}
_SLOT_OF = {name: slot for slot, names in CAMERA_SLOTS.items() for name in names}


def slot_of(name: str) -> str:
    """The model slot a camera (or mask prefix) name stands for (`CAMERA_SLOTS`, also as NAME_image), else the
    name itself."""
    return _SLOT_OF.get(name, _SLOT_OF.get(name + "_image", name))


def camera_key(short: str) -> str:
    """`front` -> `observation.images.front` (the canonical key of a camera slot)."""
    return CAMERA_PREFIX + short


def camera_name(key: str) -> str:
    """`observation.images.front` -> `front` (a key outside `observation.images.` is kept whole)."""
    return key.removeprefix(CAMERA_PREFIX)


def mask_key(camera: str) -> str:
    """The canonical mask key of a canonical camera key or slot: `observation.images.front` ->
    `observation.object_mask.front`."""
    return MASK_PREFIX + camera_name(camera)


def parse_cameras(text: str, what: str = "--cameras") -> dict[str, str]:
    """`front=observation.images.image,wrist=wrist_image` -> {slot: dataset camera key}, in order."""
    mapping: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",")):
        slot, eq, key = (s.strip() for s in part.partition("="))
        if not eq or not slot or not key or "." in slot:
            raise UserError(
                f"{what} {text!r}: each entry must read SLOT=DATASET_CAMERA_KEY (a slot name without dots, "
                "e.g. front=observation.images.image,wrist=wrist_image)"
            )
        if slot in mapping or key in mapping.values():
            raise UserError(
                f"{what} {text!r} names {slot if slot in mapping else key!r} twice; name each once"
            )
        mapping[slot] = key
    return mapping


def _raw_reader(root: Path, cache_episodes: int):
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise UserError(
            f"{info_path} does not exist; point at the root folder of a LeRobot dataset (v3.0 or v2.1)."
        )
    info = _read_json(info_path)
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version in ("v2.0", "v2.1"):
        return LeRobotV21Dataset(root, cache_episodes=cache_episodes)
    if version == "v3.0":
        return LeRobotV3Dataset(root, cache_episodes=cache_episodes)
    raise UserError(
        f"{info_path} has codebase_version {version!r}; this reader opens LeRobot v3.0, v2.1 and v2.0 datasets "
        "(convert older ones with lerobot's conversion scripts)."
    )


class Dataset:
    """A LeRobot dataset under canonical feature names (module docstring); the reader methods of
    `LeRobotV3Dataset` (`num_episodes`, `task`, `read_episode`, `read_video`, ...) on canonical keys."""

    def __init__(
        self, root: str | Path, cameras: str | Mapping[str, str] | None = None, cache_episodes: int = 16
    ):
        self.raw = _raw_reader(Path(resolve(root)), cache_episodes)
        self.root = self.raw.root
        self.version: str = self.raw.version
        self.info, self.fps = self.raw.info, self.raw.fps
        self.episodes, self.tasks = self.raw.episodes, self.raw.tasks
        self._cameras_arg = cameras
        explicit = parse_cameras(cameras) if isinstance(cameras, str) else None
        explicit = dict(cameras) if isinstance(cameras, Mapping) else explicit
        self.camera_map = self._map_cameras(explicit)  # canonical camera key -> dataset key
        self.inferred = explicit is None
        self.source_keys: dict[str, str] = dict(self.camera_map)  # canonical key -> dataset key
        for canonical, names in ALIASES.items():
            found = next((n for n in names if n in self.raw.features), None)
            if found is not None:
                self.source_keys[canonical] = found
        self._map_masks()
        taken = set(self.source_keys.values())
        for key in self.raw.features:  # everything else keeps its own name
            if key not in taken and key not in self.source_keys and key not in self.raw.camera_keys:
                self.source_keys[key] = key
        self.features: dict[str, dict] = {}
        for canonical, key in self.source_keys.items():
            self.features[canonical] = dict(self.raw.features[key])
        for canonical, grid in self.patch_grids.items():
            self.features[canonical]["patch_grid"] = list(grid)
        self.camera_keys = list(self.camera_map)
        self.depth_keys = [k for k, v in self.source_keys.items() if v in self.raw.depth_keys]
        self.stats = {c: self.raw.stats[k] for c, k in self.source_keys.items() if k in self.raw.stats}

    def _map_cameras(self, explicit: dict[str, str] | None) -> dict[str, str]:
        raw = list(self.raw.camera_keys)
        if explicit is not None:
            absent = [k for k in explicit.values() if k not in raw]
            if absent:
                raise UserError(
                    f"--cameras names {absent[0]!r}, which is not a camera of {self.raw.root} (its cameras: "
                    f"{raw}); map slots to those keys, e.g. front={raw[0] if raw else 'KEY'}"
                )
            return {CAMERA_PREFIX + slot: key for slot, key in explicit.items()}
        # a camera named as a slot keeps it; one named by an alias takes the alias's slot when that is free, else
        # keeps its own name; two cameras left with one name are refused (the user maps them)
        shorts = {key: camera_name(key) for key in raw}
        mapping: dict[str, str] = {CAMERA_PREFIX + s: key for key, s in shorts.items() if s in CAMERA_SLOTS}
        for key, short in shorts.items():
            if short in CAMERA_SLOTS:
                continue
            for name in (slot_of(short), short):
                if CAMERA_PREFIX + name not in mapping:
                    mapping[CAMERA_PREFIX + name] = key
                    break
            else:
                raise UserError(
                    f"{self.raw.root} has cameras {raw} of which {key!r} and "
                    f"{mapping[CAMERA_PREFIX + short]!r} both read as {short!r}; map them with --cameras "
                    "SLOT=KEY,... (e.g. front=KEY,wrist=KEY)"
                )
        order = {key: i for i, key in enumerate(raw)}  # the dataset's own order, as before
        return dict(sorted(mapping.items(), key=lambda item: order[item[1]]))

    def _map_masks(self) -> None:
        """Canonical mask keys for the dataset's mask columns: `observation.object_mask.<camera>` follows its
        camera; `<name>_attention_object_mask` goes to the camera whose name means the same slot."""
        self.patch_grids: dict[str, tuple[int, int]] = {}
        by_raw = {v: k for k, v in self.camera_map.items()}  # dataset camera key -> canonical key

        for key, feature in self.raw.features.items():
            camera = None
            if key.startswith(MASK_PREFIX):
                short = key[len(MASK_PREFIX) :]
                camera = next((c for r, c in by_raw.items() if camera_name(r) == short), None)
            elif key.endswith(PATCH_MAP_SUFFIX):
                slot = slot_of(key[: -len(PATCH_MAP_SUFFIX)])
                camera = next((c for r, c in by_raw.items() if slot_of(camera_name(r)) == slot), None)
                in_slot = self.camera_map.get(CAMERA_PREFIX + slot)
                if camera is None and in_slot and slot_of(camera_name(in_slot)) == camera_name(in_slot):
                    camera = CAMERA_PREFIX + slot  # mapped there by --cameras under a name that says no slot
            if camera is None:
                continue
            canonical = mask_key(camera)
            shape = [int(s) for s in feature["shape"]]
            frame_hw = [int(s) for s in self.raw.features[self.camera_map[camera]]["shape"][:2]]
            if len(shape) != 2:
                raise UserError(
                    f"{self.root / 'meta/info.json'}: mask {key!r} has shape {shape}; a mask is [H, W] pixels of "
                    "its camera or a [g, g] patch map"
                )
            if shape != frame_hw:
                self.patch_grids[canonical] = (shape[0], shape[1])
            self.source_keys[canonical] = key

    def reopen(self, cache_episodes: int = 16) -> Dataset:
        """The same dataset and mapping with caches of its own."""
        return Dataset(self.root, self._cameras_arg, cache_episodes)

    @property
    def cameras_arg(self) -> str | Mapping[str, str] | None:  # with `root`, reopens it in another process
        return self._cameras_arg

    def describe_cameras(self) -> str:
        """E.g. "cameras: front <- image, wrist <- wrist_image (inferred; set with --cameras front=KEY,...)"."""
        pairs = ", ".join(f"{camera_name(c)} <- {k}" for c, k in self.camera_map.items())
        how = "inferred; set with --cameras SLOT=KEY,..." if self.inferred else "from --cameras"
        return f"cameras of {self.root}: {pairs or 'none'} ({how})"

    def source_key(self, key: str) -> str:
        """The dataset's own name of a canonical key."""
        return self.source_keys.get(key, key)

    @property
    def num_episodes(self) -> int:
        return self.raw.num_episodes

    @property
    def num_frames(self) -> int:
        return self.raw.num_frames

    def episode(self, episode_index: int) -> dict:
        return self.raw.episode(episode_index)

    def task(self, episode_index: int) -> str:
        return self.raw.task(episode_index)

    def require(self, key: str) -> dict:
        if key not in self.features:
            looked = ALIASES.get(key, (key,))
            raise UserError(
                f"dataset {self.root} has no {key!r} column (looked for {', '.join(looked)}; it has "
                f"{sorted(self.raw.features)}); use a dataset with that feature or leave out what needs it."
            )
        return self.features[key]

    def read_episode(self, episode_index: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Non-video features of one episode under canonical keys (masks as stored: pixel masks or patch maps)."""
        if keys is None:
            keys = [k for k, f in self.features.items() if f["dtype"] != "video"]
        keys = list(keys)
        for key in keys:
            self.require(key)
        columns = self.raw.read_episode(episode_index, [self.source_key(k) for k in keys])
        return {k: columns[self.source_key(k)] for k in keys}

    def read_video(self, episode_index: int, camera: str) -> np.ndarray:
        """Decoded frames of one camera (canonical key) of one episode, uint8 [T,H,W,3]."""
        if camera not in self.camera_map:
            raise UserError(
                f"{camera!r} is not a camera of {self.root} as opened ({self.describe_cameras()})"
            )
        return self.raw.read_video(episode_index, self.camera_map[camera])

    def mask_pixels(self, episode_index: int, camera: str) -> np.ndarray | None:
        """The object mask of one camera at the camera's resolution [T,H,W] (as stored; a patch map drawn as its
        cells, uint8, for display), or None when the dataset has none for it."""
        key = mask_key(camera)
        if key not in self.features:
            return None
        mask = self.read_episode(episode_index, [key])[key]
        if key not in self.patch_grids:
            return mask
        H, W = (int(s) for s in self.features[camera]["shape"][:2])
        gh, gw = self.patch_grids[key]
        rows, cols = np.arange(H) * gh // H, np.arange(W) * gw // W
        return (np.asarray(mask)[:, rows][:, :, cols] >= 0.5).astype(np.uint8)


def open_dataset(
    root: str | Path | Dataset, cameras: str | Mapping[str, str] | None = None, cache_episodes: int = 16
) -> Dataset:
    """A LeRobot v3.0 / v2.1 dataset under canonical names (module docstring); `root` may be an opened
    `Dataset`, reopened with its own mapping (then `cameras` must be None)."""
    if isinstance(root, Dataset):
        if cameras is not None:
            raise ValueError("open_dataset: a Dataset keeps its own camera mapping; pass cameras=None")
        return root.reopen(cache_episodes)
    return Dataset(root, cameras, cache_episodes)
