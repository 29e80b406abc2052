"""The LeRobot v3.0 layout on disk: path templates, the feature table of `meta/info.json`, file numbering.

    meta/info.json                                      codebase_version "v3.0", fps, features, path templates
    meta/tasks.parquet                                  one row per task string, column task_index
    meta/episodes/chunk-XXX/file-YYY.parquet            one row per episode: length, data/video file indices,
                                                        per-camera from/to timestamps, stats/..., extras
    meta/stats.json                                     per feature min/max/mean/std/count/q01..q99
    data/chunk-XXX/file-YYY.parquet                     one row per frame
    videos/<camera key>/chunk-XXX/file-YYY.mp4          one stream per camera; episodes may share a file

(see lerobot `datasets/utils.py`). Frames, as read and written here: leading axis T; cameras uint8 [T,H,W,3];
depth float32 metres [T,H,W] (stored as uint16 millimetres in 16-bit TIFF images inside the data parquet, 0 = no
reading); object masks uint8 [T,H,W]; vectors [T,D]; shape-[1] features as [T].
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from guidedvla.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
DEPTH_UNITS_IN_METRES = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
VIDEO_CODEC = {
    "codec": "libx264",
    "name": "h264",
    "pix_fmt": "yuv420p",
    "crf": 18,
    "preset": "veryfast",
    "g": 10,
}

# swscale's default thread pool, once made, deadlocks a forked child (a DataLoader worker, a collection
# worker) that converts frames again; these frames are small, so one thread costs nothing.
SWSCALE_THREADS = 1


def is_depth_feature(feature: Mapping) -> bool:
    return bool((feature.get("info") or {}).get("is_depth_map"))


def template_path(root: Path, template: str, **fields) -> Path:
    """`root / template` with its fields filled in, e.g. `template_path(root, DATA_PATH, **chunk_file(3))`."""
    return root / template.format(**fields)


def chunk_file(n: int, chunks_size: int = CHUNKS_SIZE) -> dict[str, int]:
    """The chunk and file index of the n-th file of a kind (files fill chunk 0 first, then chunk 1, ...)."""
    return {"chunk_index": n // chunks_size, "file_index": n % chunks_size}


def normalise_features(features: Mapping[str, Mapping]) -> dict[str, dict]:
    """The writer's feature table: cameras (`observation.images.*`) as video, `observation.depth` as a uint16
    millimetre depth image, everything else as given, plus lerobot's five bookkeeping columns."""
    out: dict[str, dict] = {}
    for key, given in features.items():
        if key in DEFAULT_FEATURES:
            continue
        feature = {
            "dtype": given["dtype"],
            "shape": [int(s) for s in given["shape"]],
            "names": given.get("names"),
        }
        if key.startswith("observation.images.") or feature["dtype"] == "video":
            height, width = feature["shape"][:2]
            if height % 2 or width % 2:
                raise UserError(
                    f"camera {key!r} is {height}x{width}; yuv420p video needs even sizes, render so."
                )
            feature.update(dtype="video", shape=[height, width, 3], names=["height", "width", "channels"])
            feature["info"] = {
                "video.height": height,
                "video.width": width,
                "video.codec": VIDEO_CODEC["name"],
                "video.pix_fmt": VIDEO_CODEC["pix_fmt"],
                "video.fps": None,
                "video.channels": 3,
                "has_audio": False,
                "video.g": VIDEO_CODEC["g"],
                "video.crf": VIDEO_CODEC["crf"],
                "video.preset": VIDEO_CODEC["preset"],
                "is_depth_map": False,
            }
        elif key == "observation.depth" or is_depth_feature(given):
            height, width = feature["shape"][:2]
            feature.update(dtype="image", shape=[height, width, 1], names=["height", "width", "channels"])
            feature["info"] = {"is_depth_map": True, "depth_unit": "mm"}
        elif key.startswith("observation.object_mask."):
            feature["dtype"] = "uint8"
        out[key] = feature
    out.update(DEFAULT_FEATURES)
    return json.loads(json.dumps(out))  # plain lists and dicts, as info.json holds them
