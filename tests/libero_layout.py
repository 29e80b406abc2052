"""Test-side writers of datasets in openpi's LIBERO layout (feature names `image`, `wrist_image`, `state`,
`actions`, plus the GuidedVLA columns), as LeRobot v2.1 and v3.0, and synthetic LIBERO-like episodes.

`write_libero_v21` writes what lerobot 0.3.3 writes (shared/fixtures/lerobot_v21_libero/README.md: one parquet per
episode, jsonl metadata, per-episode stats, PNG cells or per-episode mp4); `write_libero_v3` writes through
`LeRobotV3Writer`. An episode is a dict of per-frame arrays keyed by feature name plus `task` (`libero_episode`).
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from guidedvla.data.lerobot import LeRobotV3Writer, aggregate_stats, feature_stats
from guidedvla.data.lerobot.layout import DATA_PATH, DEFAULT_FEATURES, chunk_file, template_path
from guidedvla.data.lerobot.stats import stats_to_json
from guidedvla.data.lerobot.writer import _encode_video

CAMERAS = ("image", "wrist_image")
MASK_OF_CAMERA = {"image": "agentview_attention_object_mask", "wrist_image": "wrist_attention_object_mask"}
SKILL_TEXT = ("other", "approach target", "interact at target", "transport with object")
ANNOTATIONS = ("observation.skill_id", "observation.skill_text", *MASK_OF_CAMERA.values())
# the fixture's column order (info.json and parquet)
FEATURE_ORDER = (*CAMERAS, "state", "joint_state", "actions", *ANNOTATIONS)
LIBERO_TASKS = ("put the black bowl on the plate", "pick up the red block and place it in the basket")
DATA_PATH_V21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH_V21 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
PATCH_GRID = 16


def libero_episode(seed: int, length: int, size: int = 64) -> dict:
    """Synthetic LIBERO-like frames: per camera a coloured square moving linearly over a gradient, its 16x16
    patch map (1.0 on the patches the square covers), 8-dim state (eef xyz + axis-angle, two fingers), 7-dim
    actions (eef velocity / fps, gripper -1/+1), joint_state, skill ids 0..3 and their text, and a task."""
    if size % PATCH_GRID or length < 2:
        raise ValueError(f"size={size} must be a multiple of {PATCH_GRID} and length={length} at least 2")
    rng = np.random.default_rng(seed)
    patch = size // PATCH_GRID
    t = np.arange(length)
    frac = t / (length - 1)
    skill = np.where(frac < 0.4, 1, np.where(frac < 0.6, 2, 3))
    skill[-1] = 0
    out: dict = {"task": LIBERO_TASKS[seed % len(LIBERO_TASKS)]}
    ramp = np.linspace(0, 60, size)
    for cam, side in zip(CAMERAS, (3 * size // 16, 5 * size // 16), strict=True):
        start, end = rng.integers(0, size - side + 1, size=(2, 2))
        yx = np.round(start + (end - start) * frac[:, None]).astype(int)
        grad = ramp[:, None] if cam == "image" else ramp[None, :]
        background = rng.integers(20, 90, size=3) + np.broadcast_to(grad, (size, size))[..., None]
        frames = np.repeat(background.astype(np.uint8)[None], length, axis=0)
        masks = np.zeros((length, PATCH_GRID, PATCH_GRID), dtype=np.float32)
        colour = rng.integers(120, 256, size=3).astype(np.uint8)
        for i, (y, x) in enumerate(yx):
            frames[i, y : y + side, x : x + side] = colour
            masks[i, y // patch : (y + side - 1) // patch + 1, x // patch : (x + side - 1) // patch + 1] = 1.0
        out[cam], out[MASK_OF_CAMERA[cam]] = frames, masks
    amp, freq = rng.uniform(0.05, 0.2, 6), rng.uniform(0.1, 0.5, 6)
    phase, offset = rng.uniform(0, 2 * np.pi, 6), rng.uniform(-0.5, 0.5, 6)
    arg = 2 * np.pi * freq * (t[:, None] / 10.0) + phase
    opening = 0.02 * (1 + np.cos(np.pi * frac))[:, None]
    out["state"] = np.concatenate([amp * np.sin(arg) + offset, opening, -opening], 1).astype(np.float32)
    gripper = np.where(np.isin(skill, (2, 3)), 1.0, -1.0)[:, None]
    velocity = amp * 2 * np.pi * freq * np.cos(arg) / 10.0
    out["actions"] = np.concatenate([velocity, gripper], 1).astype(np.float32)
    joints = rng.uniform(-1, 1, 7) + 0.3 * np.sin(0.05 * t[:, None] + np.arange(7))
    out["joint_state"] = joints.astype(np.float32)
    out["observation.skill_id"] = skill.astype(np.int64)
    out["observation.skill_text"] = np.array([SKILL_TEXT[s] for s in skill], dtype=object)
    return out


def _keys(episodes: Sequence[dict], annotations: bool) -> list[str]:
    """The known LIBERO features the episodes carry, in the fixture's order (annotations dropped if asked)."""
    given = set(episodes[0]) - {"task"}
    unknown = given - set(FEATURE_ORDER)
    if unknown or any(set(e) - {"task"} != given for e in episodes):
        raise ValueError(f"episodes must all carry the same LIBERO features ({FEATURE_ORDER}), got {given}")
    return [k for k in FEATURE_ORDER if k in given and (annotations or k not in ANNOTATIONS)]


def _feature(key: str, values: np.ndarray, camera_dtype: str) -> dict:
    if key in CAMERAS:
        return {
            "dtype": camera_dtype,
            "shape": list(values.shape[1:]),
            "names": ["height", "width", "channel"],
        }
    if key == "observation.skill_text":
        return {"dtype": "string", "shape": [1], "names": None}
    shape = list(values.shape[1:]) or [1]
    names = [key] if key in ("state", "joint_state", "actions") else None
    return {"dtype": str(values.dtype), "shape": shape, "names": names}


def _tasks_of(episodes: Sequence[dict], tasks: Sequence[str] | None) -> list[str]:
    tasks = [e["task"] for e in episodes] if tasks is None else list(tasks)
    if len(tasks) != len(episodes):
        raise ValueError(f"tasks gives {len(tasks)} task strings for {len(episodes)} episodes")
    return tasks


def _png_cells(frames: np.ndarray) -> pa.Array:
    cells = []
    for i, rgb in enumerate(frames):
        buffer = io.BytesIO()
        Image.fromarray(rgb).save(buffer, format="PNG")
        cells.append({"bytes": buffer.getvalue(), "path": f"frame_{i:06d}.png"})
    return pa.array(cells, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))


def _v21_column(key: str, values: np.ndarray, feature: dict) -> tuple[pa.Field, pa.Array, dict]:
    """One data-parquet column as `datasets` 3.6 writes it, with its `huggingface` feature entry."""
    dtype = feature["dtype"]
    if dtype == "image":
        cells = _png_cells(values)
        return pa.field(key, cells.type), cells, {"_type": "Image"}
    if dtype == "string":
        return (
            pa.field(key, pa.string()),
            pa.array(list(values), pa.string()),
            {"dtype": dtype, "_type": "Value"},
        )
    arrow = pa.from_numpy_dtype(np.dtype(dtype))
    flat = pa.array(np.asarray(values, dtype=dtype).reshape(-1), arrow)
    shape = feature["shape"]
    if shape == [1]:
        return pa.field(key, arrow), flat, {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        array = pa.FixedSizeListArray.from_arrays(flat, type=pa.list_(pa.field("element", arrow), shape[0]))
        entry = {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
        return pa.field(key, array.type), array, entry
    T, (H, W) = len(values), shape
    inner = pa.list_(pa.field("element", arrow))
    rows = pa.ListArray.from_arrays(pa.array(np.arange(T * H + 1, dtype=np.int32) * W), flat, type=inner)
    array = pa.ListArray.from_arrays(
        pa.array(np.arange(T + 1, dtype=np.int32) * H), rows, type=pa.list_(pa.field("element", inner))
    )
    metadata = {
        "ARROW:extension:name": "datasets.features.features.Array2DExtensionType",
        "ARROW:extension:metadata": json.dumps([[H, W], dtype]),
    }
    return (
        pa.field(key, array.type, metadata=metadata),
        array,
        {"shape": shape, "dtype": dtype, "_type": "Array2D"},
    )


def _v21_episode_stats(columns: dict, features: dict) -> dict:
    """lerobot 0.3.3's compute_episode_stats: cameras per channel [3][1][1] in [0,1], scalars [1], others over
    frames ([8], [16][16]); strings have none."""
    out = {}
    for key, feature in features.items():
        if feature["dtype"] == "string":
            continue
        x, count = np.asarray(columns[key]), len(columns[key])
        if feature["dtype"] in ("image", "video"):
            x = x.reshape(-1, 3).astype(np.float64) / 255.0
            reduce = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
            stats = {k: v.reshape(3, 1, 1) for k, v in reduce.items()}
        else:
            x = x.astype(np.float64) if feature["dtype"].startswith("float") else x
            stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
            stats = {k: np.asarray(v).reshape(feature["shape"]) for k, v in stats.items()}
        out[key] = {k: v.tolist() for k, v in stats.items()} | {"count": [count]}
    return out


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def write_libero_v21(
    root: str | Path,
    episodes: Sequence[dict],
    *,
    fps: int = 10,
    video: bool = False,
    annotations: bool = True,
    chunks_size: int = 1000,
    tasks: Sequence[str] | None = None,
) -> Path:
    """A LeRobot v2.1 dataset of `episodes` as lerobot 0.3.3 writes it (codebase_version "v2.1"); `tasks`: one
    string per episode (default: each episode's `task`). video=True stores the cameras as dtype "video", one
    libx264 yuv420p mp4 per camera and episode, else as PNG cells in the parquet. Returns `root`."""
    root = Path(root)
    tasks = _tasks_of(episodes, tasks)
    keys = _keys(episodes, annotations)
    features = {k: _feature(k, np.asarray(episodes[0][k]), "video" if video else "image") for k in keys}
    features |= json.loads(json.dumps(DEFAULT_FEATURES))
    task_index = {t: i for i, t in enumerate(dict.fromkeys(tasks))}
    (root / "meta").mkdir(parents=True, exist_ok=True)
    start, rows, stats = 0, [], []
    for e, (episode, task) in enumerate(zip(episodes, tasks, strict=True)):
        length, chunk = len(episode[keys[0]]), e // chunks_size
        frame_index = np.arange(length, dtype=np.int64)
        columns = {k: np.asarray(episode[k]) for k in keys}
        columns |= {
            "timestamp": (frame_index / fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(length, e, dtype=np.int64),
            "index": start + frame_index,
            "task_index": np.full(length, task_index[task], dtype=np.int64),
        }
        stored = {k: f for k, f in features.items() if f["dtype"] != "video"}
        fields, arrays, hf = zip(*(_v21_column(k, columns[k], f) for k, f in stored.items()), strict=True)
        hf_json = json.dumps({"info": {"features": dict(zip(stored, hf, strict=True))}})
        schema = pa.schema(fields, metadata={"huggingface": hf_json})
        path = root / DATA_PATH_V21.format(episode_chunk=chunk, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(list(arrays), schema=schema), path)
        for cam in (k for k, f in features.items() if f["dtype"] == "video"):
            path = root / VIDEO_PATH_V21.format(episode_chunk=chunk, video_key=cam, episode_index=e)
            path.parent.mkdir(parents=True, exist_ok=True)
            _encode_video(path, columns[cam], fps)
        rows.append({"episode_index": e, "tasks": [task], "length": length})
        stats.append({"episode_index": e, "stats": _v21_episode_stats(columns, features)})
        start += length
    for cam in (k for k, f in features.items() if f["dtype"] == "video"):
        height, width = features[cam]["shape"][:2]
        features[cam]["info"] = {
            "video.height": height,
            "video.width": width,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        }
    videos = sum(f["dtype"] == "video" for f in features.values())
    info = {
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": start,
        "total_tasks": len(task_index),
        "total_videos": videos * len(episodes),
        "total_chunks": (len(episodes) - 1) // chunks_size + 1 if episodes else 0,
        "chunks_size": chunks_size,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH_V21,
        "video_path": VIDEO_PATH_V21,
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    _write_jsonl(root / "meta" / "episodes.jsonl", rows)
    _write_jsonl(root / "meta" / "tasks.jsonl", [{"task_index": i, "task": t} for t, i in task_index.items()])
    _write_jsonl(root / "meta" / "episodes_stats.jsonl", stats)
    return root


def write_libero_v3(
    root: str | Path,
    episodes: Sequence[dict],
    *,
    fps: int = 10,
    video: bool = True,
    annotations: bool = True,
    tasks: Sequence[str] | None = None,
) -> Path:
    """The same episodes as a LeRobot v3.0 dataset under the same feature names, through `LeRobotV3Writer`.
    video=False keeps the cameras as PNG cells in the data parquet (dtype "image", the form of the released
    GuidedVLA LIBERO data); the writer itself only writes cameras as video, so those columns are added after it.
    `observation.skill_text` is left out: the writer has no string columns. Returns `root`."""
    root = Path(root)
    tasks = _tasks_of(episodes, tasks)
    keys = [k for k in _keys(episodes, annotations) if k != "observation.skill_text"]
    features = {k: _feature(k, np.asarray(episodes[0][k]), "video") for k in keys}
    written = [k for k in keys if video or k not in CAMERAS]
    with LeRobotV3Writer.open_or_create(
        root, fps=fps, features={k: features[k] for k in written}, robot_type="panda"
    ) as writer:
        for episode, task in zip(episodes, tasks, strict=True):
            writer.add_episode({k: np.asarray(episode[k]) for k in written}, task=task)
    if not video:
        _embed_cameras_v3(root, episodes, [k for k in keys if k in CAMERAS], features)
    return root


def _embed_cameras_v3(root: Path, episodes: Sequence[dict], cameras: list[str], features: dict) -> None:
    """Put the cameras into each data parquet as PNG cells, first, with their info.json entries (dtype "image")
    and stats.json entries (per channel [3,1,1] in [0,1]); the episodes parquet keeps no camera stats."""
    for e, episode in enumerate(episodes):
        path = template_path(root, DATA_PATH, **chunk_file(e))
        table = pq.read_table(path)
        hf = json.loads(table.schema.metadata[b"huggingface"])
        for i, cam in enumerate(cameras):
            table = table.add_column(i, cam, _png_cells(np.asarray(episode[cam])))
        hf["info"]["features"] = {**{c: {"_type": "Image"} for c in cameras}, **hf["info"]["features"]}
        pq.write_table(table.replace_schema_metadata({"huggingface": json.dumps(hf)}), path)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"] = {**{c: features[c] | {"dtype": "image"} for c in cameras}, **info["features"]}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    stats = json.loads((root / "meta" / "stats.json").read_text())
    for cam in cameras:
        pooled = aggregate_stats([feature_stats(np.asarray(e[cam]), {"dtype": "video"}) for e in episodes])
        stats |= stats_to_json({cam: pooled})
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
