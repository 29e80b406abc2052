"""Small real inputs for the workbench tests: a LeRobot v3 dataset written with the project's writer (synthetic
frames: a red block sliding over a grey table, its mask, a depth plane, skill ids; in the suite's layout or in
LIBERO's), two safetensors checkpoints (a plain pi0 and a GuidedVLA "all" variant) of a model small enough to
analyse a frame in milliseconds, an official GuidedVLA checkpoint folder made from the reference fixture, and
tiny pi0.5 checkpoints `guidedvla train` makes in seconds on expert episodes of the built-in suite."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.checkpoint import save_checkpoint
from guidedvla.config import GuidanceConfig
from guidedvla.data.lerobot import LeRobotV3Writer
from guidedvla.model import Pi0Model
from guidedvla.sim.collect import dataset_features, write_suite_meta
from guidedvla.sim.env import CAMERAS
from guidedvla.sim.tasks import SKILLS
from guidedvla.tokenizer import WordTokenizer
from tests.helpers import MINI, SP_SENTENCES, perturb_weights, sentencepiece_model, write_openpi_norm_stats

SIZE = 56  # the MINI model's image size: 4 x 4 patches of 14 px, no resize
FPS = 20
INSTRUCTIONS = ("push the red block to the goal", "slide the red block right")
# LIBERO's robot: state = eef position (3), axis-angle (3), gripper qpos (2); actions = 6 deltas + gripper
LIBERO_STATE_DIM, LIBERO_ACTION_DIM, LIBERO_SKILLS = 8, 7, 4
LIBERO_INSTRUCTIONS = SP_SENTENCES[:2]  # words the test SentencePiece model was trained on
OFFICIAL_REPO = "physical-intelligence/libero"  # the assets/<repo> folder of the official checkpoint


def synthetic_episode(
    seed: int, length: int, size: int = SIZE, libero: bool = False
) -> dict[str, np.ndarray]:
    """One episode's frames; `libero`: state, actions and skill ids in LIBERO's layout (`libero_features`)."""
    rng = np.random.default_rng(seed)
    T = length
    front = np.full((T, size, size, 3), 120, np.uint8)
    front[:, size // 2 :] = (90, 80, 70)  # table
    wrist = np.full((T, size, size, 3), 60, np.uint8)
    mask = np.zeros((T, size, size), np.uint8)
    wrist_mask = np.zeros((T, size, size), np.uint8)
    depth = np.tile(np.linspace(1.2, 0.8, size, dtype=np.float32)[:, None], (T, 1, size))
    x0 = int(rng.integers(4, 12))
    for t in range(T):
        x = x0 + t * (size - 24) // max(1, T - 1)
        front[t, 26:38, x : x + 12] = (220, 30, 30)
        mask[t, 26:38, x : x + 12] = 1
        depth[t, 26:38, x : x + 12] -= 0.1
        wrist[t, 10:40, 20 + t % 8 : 36 + t % 8] = (200, 40, 40)
        wrist_mask[t, 10:40, 20 + t % 8 : 36 + t % 8] = 1
    hand = np.stack([np.linspace(-0.1, 0.1, T), np.full(T, 0.6), np.linspace(0.2, 0.1, T)], 1)
    state = np.concatenate([hand, np.ones((T, 1))], 1).astype(np.float32)
    actions = np.concatenate([np.diff(hand, axis=0, append=hand[-1:]) * 100, np.ones((T, 1))], 1)
    skill = np.where(np.arange(T) < T // 2, SKILLS.index("reach"), SKILLS.index("push"))
    if libero:  # a slow wrist rotation and two gripper fingers; skill ids within the official head's classes
        rot = np.stack([np.linspace(0, 0.2, T), np.zeros(T), np.full(T, 3.1)], 1)
        state = np.concatenate([hand, rot, np.full((T, 2), 0.04)], 1).astype(np.float32)
        deltas = np.diff(state[:, :6], axis=0, append=state[-1:, :6]) * 50
        actions = np.concatenate([deltas, -np.ones((T, 1))], 1)
        skill = np.minimum(np.arange(T) * LIBERO_SKILLS // T, LIBERO_SKILLS - 1)
    return {
        "observation.images.front": front,
        "observation.images.wrist": wrist,
        "observation.depth": depth,
        "observation.object_mask.front": mask,
        "observation.object_mask.wrist": wrist_mask,
        "observation.state": state,
        "action": actions.astype(np.float32),
        "observation.skill_id": skill.astype(np.int64),
    }


def libero_features(size: int = SIZE) -> dict[str, dict]:
    """The suite's feature table with LIBERO's state and action vectors (what an official checkpoint reads)."""
    features = dataset_features(size)
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [LIBERO_STATE_DIM],
        "names": ["x", "y", "z", "ax", "ay", "az", "finger_left", "finger_right"],
    }
    features["action"] = {
        "dtype": "float32",
        "shape": [LIBERO_ACTION_DIM],
        "names": ["dx", "dy", "dz", "dax", "day", "daz", "grip"],
    }
    return features


ANNOTATIONS = ("mask", "skill", "depth")  # the annotation columns a dataset may lack


def annotation_keys(kinds: Sequence[str]) -> set[str]:
    """The feature keys of some annotation kinds ("mask": every camera's object mask, "skill", "depth")."""
    unknown = set(kinds) - set(ANNOTATIONS)
    if unknown:
        raise ValueError(f"unknown annotation kinds {sorted(unknown)}; choose among {ANNOTATIONS}")
    keys = {"mask": [f"observation.object_mask.{cam}" for cam in CAMERAS]}
    keys |= {"skill": ["observation.skill_id"], "depth": ["observation.depth"]}
    return {key for kind in kinds for key in keys[kind]}


def synthetic_dataset(
    root: Path,
    episodes: int = 2,
    length: int = 12,
    libero: bool = False,
    annotations: bool | Sequence[str] = True,
) -> Path:
    """A dataset with the suite's feature table (`libero`: LIBERO's state, actions and instructions, skill ids
    0..3 and no suite vocabulary); features the synthetic scene does not make (e.g. a per-frame success flag)
    are zeros, set on the last frame. `annotations`: True keeps the mask, skill and depth columns, False drops
    them all and meta/suite.json (a plain LeRobot v3 dataset: cameras, state, action, task), a subset of
    `ANNOTATIONS` keeps those kinds only."""
    kept = ANNOTATIONS if annotations is True else () if annotations is False else tuple(annotations)
    dropped = annotation_keys(ANNOTATIONS) - annotation_keys(kept)
    features = libero_features(SIZE) if libero else dataset_features(SIZE)
    features = {k: v for k, v in features.items() if k not in dropped}
    instructions = LIBERO_INSTRUCTIONS if libero else INSTRUCTIONS
    with LeRobotV3Writer.open_or_create(root, fps=FPS, features=features) as writer:
        if not libero and annotations is not False:
            write_suite_meta(root)
        for e in range(episodes):
            frames = synthetic_episode(e, length, libero=libero)
            frames = {k: v for k, v in frames.items() if k not in dropped}
            for key, feature in features.items():
                if key not in frames:
                    shape = [] if list(feature["shape"]) == [1] else list(feature["shape"])
                    frames[key] = np.zeros([length, *shape], dtype=feature["dtype"])
                    frames[key][-1] = 1
            writer.add_episode(
                frames,
                task=instructions[e % len(instructions)],
                meta={
                    "task_name": "push",
                    "seed": e,
                    "perturbation": "none",
                    "instruction": instructions[e % len(instructions)],
                    "success": True,
                },
            )
    return root


def checkpoints(folder: Path) -> tuple[Path, Path]:
    """(guided, pi0) checkpoint files of a MINI-sized model at the synthetic image size, 10 skill classes."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(MINI, num_cameras=2)
    base = Pi0Model(cfg).eval()
    perturb_weights(base, scale=0.2)
    guided = Pi0Model.from_pi0(base, GuidanceConfig(variant="all", skill_num_classes=len(SKILLS))).eval()
    perturb_weights(guided, scale=0.2, seed=5)
    extras = {"tokenizer": WordTokenizer.from_texts(list(INSTRUCTIONS)).to_json()}
    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / "guided.safetensors", guided, extras)
    save_checkpoint(folder / "pi0.safetensors", base, extras)
    return folder / "guided.safetensors", folder / "pi0.safetensors"


def official_folder(folder: Path, fixture: Path, data: Path, tokenizer: bool = True) -> Path:
    """An official GuidedVLA checkpoint folder as the public code writes it: the reference fixture's
    `model.safetensors` and `config.json`, openpi norm stats in `assets/<repo>/norm_stats.json` from the stats
    of the LIBERO-layout dataset `data`, and (with `tokenizer`) a SentencePiece `tokenizer.model` that fits the
    fixture's 512-token vocabulary beside the weights."""
    from guidedvla.data.lerobot import LeRobotV3Dataset

    folder.mkdir(parents=True, exist_ok=True)
    for name in ("model.safetensors", "config.json"):
        shutil.copy(fixture / name, folder / name)
    if tokenizer:
        (folder / "tokenizer.model").write_bytes(sentencepiece_model(512))
    stats = LeRobotV3Dataset(data).stats

    def pair(key: str) -> tuple[list[float], list[float]]:
        return stats[key]["mean"].tolist(), np.maximum(stats[key]["std"], 0.01).tolist()

    write_openpi_norm_stats(folder, OFFICIAL_REPO, pair("observation.state"), pair("action"))
    return folder


def suite_dataset(root: Path, task: str = "push", episodes: int = 2) -> Path:
    """`episodes` successful expert episodes of the built-in suite's `task` (real MuJoCo renders, 112 px, about 67
    frames each), collected into a LeRobot v3 dataset at `root` as `guidedvla collect` writes it."""
    from guidedvla.sim.collect import collect
    from guidedvla.sim.tasks import resolve_tasks

    collect(resolve_tasks(tasks=task), episodes, root, workers=1, progress=False)
    return root


def pi05_checkpoints(folder: Path, data: Path) -> tuple[Path, Path]:
    """(guided, plain) tiny pi0.5 checkpoints (`tiny05`) trained by `guidedvla train` with the smoke steps on the
    suite dataset `data`: variant "all" reading a depth encoder `guidedvla train-depth` trains in 2 steps, and the
    plain variant, copied to folder/guided05.safetensors and folder/pi05.safetensors."""
    from guidedvla.train import load_train_config, train, train_depth_encoder

    depth = folder / "depth.safetensors"
    train_depth_encoder(data, depth, steps=2, batch_size=4, progress=False)
    out = {}
    for name, variant in (("guided05", "all"), ("pi05", "pi0")):
        cfg = load_train_config(
            "smoke",
            model="tiny05",
            variant=variant,
            threads=1,
            depth_encoder=str(depth) if variant == "all" else None,
        )
        out[name] = folder / f"{name}.safetensors"
        shutil.copy(train(cfg, data, folder / "runs" / name, progress=False), out[name])
    return out["guided05"], out["pi05"]


def open_workbench(data: Path, checkpoints: list[Path], session: Path):
    """A `workbench.state.Workbench` on a real viser server (a free port) over the dataset `data` with
    `checkpoints` loaded in order (the first is the primary); no page yet: `.attach(wb.server)` gives one on the
    server's own handles, a websocket client gets its own."""
    from sessions import Session
    from tests.e2e import browser
    from workbench import analysis, app
    from workbench.source import DatasetSource
    from workbench.state import Workbench

    source = DatasetSource(data)
    models = [analysis.load_model(path, source) for path in checkpoints]
    server = app.start_server("127.0.0.1", browser.free_port(), verbose=False)
    return Workbench(server, source, models, Session.open(session, create=True))
