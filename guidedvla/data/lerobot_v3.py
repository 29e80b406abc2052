"""LeRobot v3.0 datasets on disk: a reader for files lerobot writes and an atomic, resumable writer.

Written on pyarrow + PyAV against the documented v3.0 layout, because lerobot itself cannot sit beside
this project's torch: the newest lerobot on PyPI here (0.4.4) pins torch<2.11, av<16 and torchvision, and
0.6.1 (the version that wrote the test fixture) is not published. Layout (see lerobot `datasets/utils.py`):

    meta/info.json                                      codebase_version "v3.0", fps, features, path templates
    meta/tasks.parquet                                  one row per task string, column task_index
    meta/episodes/chunk-XXX/file-YYY.parquet            one row per episode: length, data/video file indices,
                                                        per-camera from/to timestamps, stats/..., extras
    meta/stats.json                                     per feature min/max/mean/std/count/q01..q99
    data/chunk-XXX/file-YYY.parquet                     one row per frame
    videos/<camera key>/chunk-XXX/file-YYY.mp4          one stream per camera; episodes may share a file

The reader handles any v3.0 file layout (shared files, cameras splitting files at different episodes).
The writer keeps the simplest valid one: episode e gets its own data file and its own video file per camera,
at chunk e // chunks_size, file e % chunks_size, with from_timestamp 0. That makes each append atomic (write
temp names, fsync, rename) and costs nothing to read (a whole-file decode *is* the episode). Episode rows go
200 to a meta/episodes file; rewriting the newest one atomically is the commit point: an episode exists once
its row is there; files without a row are leftovers of a crash and are removed on reopen. Video is h264
(libx264, yuv420p, crf 18) rather than lerobot's default AV1: both encode ~1.5-2k frames/s at 112 px here,
but libsvtav1 prints a banner to stderr for every file, which would shred the collector's progress bar.
lerobot 0.4.4's LeRobotDataset (with torchvision stubbed out and its decoder swapped for PyAV, in a separate
venv) reads the writer's output frame for frame: tasks, Image/Array2D columns, extras, stats, video spans.

Frames (what `read_episode` returns and `add_episode` takes): leading axis T; cameras uint8 [T,H,W,3]; depth
float32 metres [T,H,W] (stored as uint16 millimetres in 16-bit TIFF images inside the data parquet, 0 = no
reading); object masks uint8 [T,H,W]; vectors [T,D]; shape-[1] features as [T].
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from guidedvla.demo import resolve
from guidedvla.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
# each commit rewrites the newest episodes file, so keep those small (lerobot rolls them by size)
EPISODES_PER_META_FILE = 200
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
PIXEL_SAMPLES = 50_000
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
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


def _resolve(root: Path, template: str, **fields) -> Path:
    return root / template.format(**fields)


def _chunk_file(n: int, chunks_size: int) -> dict[str, int]:
    return {"chunk_index": n // chunks_size, "file_index": n % chunks_size}


# ---------------------------------------------------------------------------------------------------- reading


def _column_to_numpy(column: pa.ChunkedArray | pa.Array, feature: Mapping) -> np.ndarray:
    """A data-parquet column as a [T, *shape] array (shape-[1] features as [T])."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    shape = [int(s) for s in feature["shape"]]
    while (
        pa.types.is_list(array.type)
        or pa.types.is_fixed_size_list(array.type)
        or pa.types.is_large_list(array.type)
    ):
        array = array.flatten()
    values = array.to_numpy(zero_copy_only=False)
    if shape == [1]:
        return values
    return values.reshape(len(column), *shape)


def _decode_image_cell(cell: Mapping, root: Path) -> np.ndarray:
    data = cell.get("bytes")
    if data is None:
        if not cell.get("path"):
            raise UserError(
                f"an image cell under {root} has neither bytes nor a path; re-export the dataset."
            )
        data = (root / cell["path"]).read_bytes()
    with Image.open(io.BytesIO(data)) as image:
        return np.array(image)


def decode_video(path: Path, from_timestamp: float, length: int, fps: float) -> np.ndarray:
    """The `length` frames of one episode as uint8 [T,H,W,3]: seeks to the keyframe before from_timestamp
    and places each decoded frame by its presentation time (frame i sits at from_timestamp + i/fps)."""
    if not path.exists():
        raise UserError(f"video file {path} is missing; the dataset is incomplete, copy or re-export it.")
    frames: np.ndarray | None = None
    filled = np.zeros(length, dtype=bool)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if from_timestamp > 0:
            container.seek(
                int(from_timestamp / stream.time_base), stream=stream, backward=True, any_frame=False
            )
        for frame in container.decode(stream):
            i = round((float(frame.pts * stream.time_base) - from_timestamp) * fps)
            if i < 0:
                continue
            if i >= length:
                break
            # swscale defaults, as lerobot's pyav backend, on one thread (see SWSCALE_THREADS)
            rgb = frame.to_ndarray(format="rgb24", threads=SWSCALE_THREADS)
            if frames is None:
                frames = np.empty((length, *rgb.shape), dtype=np.uint8)
            frames[i] = rgb
            filled[i] = True
    if frames is None or not filled.all():
        raise UserError(
            f"video file {path} holds {int(filled.sum())} of the {length} frames expected from "
            f"{from_timestamp:.3f} s; the file is truncated, re-export the dataset."
        )
    return frames


class LeRobotV3Dataset:
    """Read access to a LeRobot v3.0 dataset folder.

    `episodes[e]` is episode e's metadata row (stats columns left out, extras kept), `tasks` the task strings
    by task_index, `stats` the dataset stats as arrays. `read_episode(e)` returns its non-video features and
    `read_video(e, camera)` its decoded frames; both keep a bounded LRU cache of recent episodes.
    """

    def __init__(self, root: str | Path, cache_episodes: int = 16):
        root = resolve(root)  # `demo:data`: the shipped demo episodes
        self.root = Path(root)
        self.info = read_info(self.root)
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.camera_keys = [
            k
            for k, f in self.features.items()
            if f["dtype"] == "video" or (f["dtype"] == "image" and not is_depth_feature(f))
        ]
        self.depth_keys = [
            k for k, f in self.features.items() if f["dtype"] == "image" and is_depth_feature(f)
        ]
        self.tasks = read_tasks(self.root)
        self.episodes = read_episode_rows(self.root, with_stats=False)
        stats_path = self.root / "meta" / "stats.json"
        raw_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        self.stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw_stats.items()}
        self._cache_size = cache_episodes
        self._frames_cache: collections.OrderedDict[tuple, Any] = collections.OrderedDict()
        self._index_cache: dict[Path, np.ndarray] = {}

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return sum(int(e["length"]) for e in self.episodes)

    def episode(self, episode_index: int) -> dict:
        if not 0 <= episode_index < len(self.episodes):
            raise UserError(
                f"episode_index={episode_index} is out of range for {self.root} "
                f"({len(self.episodes)} episodes); pick one in 0..{len(self.episodes) - 1}."
            )
        return self.episodes[episode_index]

    def task(self, episode_index: int) -> str:
        return self.episode(episode_index)["tasks"][0]

    def require(self, key: str) -> dict:
        if key not in self.features:
            raise UserError(
                f"{self.root / 'meta/info.json'} has no feature {key!r} (it has {sorted(self.features)}); "
                "collect the dataset with that feature or choose another key."
            )
        return self.features[key]

    def data_path(self, episode_index: int) -> Path:
        row = self.episode(episode_index)
        return _resolve(
            self.root,
            self.info["data_path"],
            chunk_index=int(row["data/chunk_index"]),
            file_index=int(row["data/file_index"]),
        )

    def video_span(self, episode_index: int, camera: str) -> tuple[Path, float, float]:
        """(mp4 path, from_timestamp, to_timestamp) of one camera of one episode."""
        row = self.episode(episode_index)
        self.require(camera)
        prefix = f"videos/{camera}/"
        path = _resolve(
            self.root,
            self.info["video_path"],
            video_key=camera,
            chunk_index=int(row[prefix + "chunk_index"]),
            file_index=int(row[prefix + "file_index"]),
        )
        return path, float(row[prefix + "from_timestamp"]), float(row[prefix + "to_timestamp"])

    def _cached(self, key: tuple, make):
        if key in self._frames_cache:
            self._frames_cache.move_to_end(key)
            return self._frames_cache[key]
        value = make()
        self._frames_cache[key] = value
        while len(self._frames_cache) > self._cache_size:
            self._frames_cache.popitem(last=False)
        return value

    def _episode_rows(self, episode_index: int, columns: list[str]) -> pa.Table:
        """The episode's rows of its data file, reading only the row groups that hold them."""
        path = self.data_path(episode_index)
        if not path.exists():
            raise UserError(f"data file {path} is missing; the dataset is incomplete, copy or re-export it.")
        row = self.episode(episode_index)
        file = pq.ParquetFile(path)
        if path not in self._index_cache:
            self._index_cache[path] = file.read(columns=["index"]).column("index").to_numpy()
        index = self._index_cache[path]
        lo, hi = np.searchsorted(index, [int(row["dataset_from_index"]), int(row["dataset_to_index"])])
        if hi - lo != int(row["length"]):
            raise UserError(
                f"{path} holds {hi - lo} frames of episode {episode_index}, its metadata says "
                f"{row['length']}; the dataset is inconsistent, re-export it."
            )
        starts = np.cumsum([0] + [file.metadata.row_group(g).num_rows for g in range(file.num_row_groups)])
        groups = [g for g in range(file.num_row_groups) if starts[g] < hi and starts[g + 1] > lo]
        table = file.read_row_groups(groups, columns=columns)
        return table.slice(lo - starts[groups[0]], hi - lo)

    def read_episode(self, episode_index: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Non-video features of one episode, each with leading axis T (depth in metres, see module doc)."""
        self.episode(episode_index)
        if keys is None:
            keys = [k for k, f in self.features.items() if f["dtype"] != "video"]
        keys = list(keys)
        for key in keys:
            if self.require(key)["dtype"] == "video":
                raise UserError(f"{key!r} is a video feature; read it with read_video(episode, {key!r}).")
        return self._cached(
            ("data", episode_index, tuple(keys)), lambda: self._read_columns(episode_index, keys)
        )

    def _read_columns(self, episode_index: int, keys: list[str]) -> dict[str, np.ndarray]:
        table = self._episode_rows(episode_index, keys)
        out = {}
        for key in keys:
            feature = self.features[key]
            if feature["dtype"] == "image":
                images = np.stack([_decode_image_cell(c, self.root) for c in table.column(key).to_pylist()])
                if is_depth_feature(feature):
                    unit = (feature.get("info") or {}).get("depth_unit", "mm")
                    images = images.astype(np.float32) * np.float32(DEPTH_UNITS_IN_METRES[unit])
                out[key] = images
            else:
                out[key] = _column_to_numpy(table.column(key), feature)
        return out

    def read_video(self, episode_index: int, camera: str) -> np.ndarray:
        """Decoded frames of one camera of one episode, uint8 [T,H,W,3]."""
        path, from_ts, _ = self.video_span(episode_index, camera)
        if self.features[camera]["dtype"] == "image":
            return self.read_episode(episode_index, [camera])[camera]
        length = int(self.episode(episode_index)["length"])
        return self._cached(
            ("video", episode_index, camera), lambda: decode_video(path, from_ts, length, self.fps)
        )


def read_info(root: Path) -> dict:
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise UserError(f"{path} does not exist; point at the root folder of a LeRobot v3.0 dataset.")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise UserError(
            f"{path} is not valid JSON ({error}); restore it from the dataset's source."
        ) from None
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise UserError(
            f"{path} has codebase_version {info.get('codebase_version')!r}, this reader needs "
            f"{CODEBASE_VERSION!r}; convert the dataset with lerobot's convert_dataset_v21_to_v30 script."
        )
    return info


def read_tasks(root: Path) -> list[str]:
    path = Path(root) / "meta" / "tasks.parquet"
    if not path.exists():
        return []
    table = pq.read_table(path)
    by_index = dict(
        zip(table.column("task_index").to_pylist(), table.column("task").to_pylist(), strict=True)
    )
    return [by_index[i] for i in range(len(by_index))]


def read_episode_rows(root: Path, with_stats: bool = True) -> list[dict]:
    """All rows of meta/episodes/*/*.parquet, ordered by episode_index (which must run 0..N-1); the
    per-episode `stats/...` columns only when asked for."""
    files = sorted((Path(root) / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    rows = []
    for f in files:
        names = pq.read_schema(f).names
        columns = names if with_stats else [c for c in names if not c.startswith("stats/")]
        rows += pq.read_table(f, columns=columns).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        raise UserError(
            f"{Path(root) / 'meta/episodes'} does not hold episodes 0..N-1; re-export the dataset."
        )
    return rows


# ---------------------------------------------------------------------------------------------------- stats


def feature_stats(values: np.ndarray, feature: Mapping) -> dict[str, np.ndarray]:
    """One episode's stats of one feature, shaped like lerobot's: cameras per channel [3,1,1] in [0,1], depth
    [1,1,1] in the stored unit, masks [1] (mean coverage), vectors [D], scalars [1]; pixel stats come from a
    strided sample of each frame."""
    if values.ndim >= 3:  # pixels: a strided sample of about PIXEL_SAMPLES per channel is plenty
        stride = max(1, int(np.ceil(np.sqrt(np.prod(values.shape[:3]) / PIXEL_SAMPLES))))
        channels = 3 if feature["dtype"] == "video" else 1
        x = values[:, ::stride, ::stride].reshape(-1, channels).astype(np.float64)
        x = x / 255.0 if feature["dtype"] == "video" else x
        shape = {"video": (3, 1, 1), "image": (1, 1, 1)}.get(feature["dtype"], (1,))
    else:
        x = values.reshape(len(values), -1).astype(np.float64)
        shape = (x.shape[1],)
    stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        **{name: np.quantile(x, q, axis=0) for name, q in QUANTILES.items()},
    }
    stats = {k: v.reshape(shape) for k, v in stats.items()}
    stats["count"] = np.array([len(values)])
    return stats


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stats over episodes: min/max/mean/std/count pooled exactly; quantiles as the count-weighted mean of
    the episodes' quantiles (lerobot's `aggregate_stats` approximation)."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    weights = (counts / counts.sum()).reshape(-1, *[1] * per_episode[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in per_episode])
    mean = (weights * means).sum(0)
    variance = (weights * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.stack([s["min"] for s in per_episode]).min(0),
        "max": np.stack([s["max"] for s in per_episode]).max(0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(counts.sum())]),
    }
    for name in QUANTILES:
        if all(name in s for s in per_episode):
            out[name] = (weights * np.stack([s[name] for s in per_episode])).sum(0)
    return out


# ---------------------------------------------------------------------------------------------------- writing


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _commit(tmp: Path, final: Path) -> None:
    """fsync a finished temp file and move it into place atomically."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    _fsync_dir(final.parent)


def _temp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp{final.suffix}")  # keeps the suffix so PyAV picks the container


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    tmp.write_text(text)
    _commit(tmp, path)


def _atomic_write_table(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    pq.write_table(table, tmp)
    _commit(tmp, path)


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


def _hf_features(features: Mapping[str, Mapping]) -> dict:
    """The `huggingface` schema metadata that lets `datasets` (and so lerobot) type the data parquet."""
    out = {}
    for key, f in features.items():
        if f["dtype"] == "video":
            continue
        if f["dtype"] == "image":
            out[key] = {"_type": "Image"}
        elif len(f["shape"]) == 2:
            out[key] = {"shape": f["shape"], "dtype": f["dtype"], "_type": "Array2D"}
        elif f["shape"] == [1]:
            out[key] = {"dtype": f["dtype"], "_type": "Value"}
        else:
            out[key] = {
                "feature": {"dtype": f["dtype"], "_type": "Value"},
                "length": f["shape"][0],
                "_type": "List",
            }
    return {"info": {"features": out}}


def _encode_depth_tiff(depth_m: np.ndarray) -> bytes:
    millimetres = np.nan_to_num(depth_m * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
    image = Image.fromarray(np.clip(np.rint(millimetres), 0, 65535).astype(np.uint16))
    buffer = io.BytesIO()
    image.save(buffer, format="TIFF")
    return buffer.getvalue()


def _data_column(key: str, values: np.ndarray, feature: Mapping) -> tuple[pa.Field, pa.Array]:
    dtype = feature["dtype"]
    if dtype == "image":
        cells = [
            {"bytes": _encode_depth_tiff(d), "path": f"frame-{i:06d}.tiff"} for i, d in enumerate(values)
        ]
        arrow_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        return pa.field(key, arrow_type), pa.array(cells, type=arrow_type)
    numpy_dtype = np.dtype(dtype)
    if feature["shape"] == [1]:
        return pa.field(key, pa.from_numpy_dtype(numpy_dtype)), pa.array(
            values.reshape(-1).astype(numpy_dtype)
        )
    if len(feature["shape"]) == 2:  # datasets' Array2D: list<list<dtype>>, typed through field metadata
        T, H, W = values.shape
        flat = pa.array(values.astype(numpy_dtype).reshape(-1))
        rows = pa.ListArray.from_arrays(pa.array(np.arange(T * H + 1, dtype=np.int32) * W), flat)
        array = pa.ListArray.from_arrays(pa.array(np.arange(T + 1, dtype=np.int32) * H), rows)
        metadata = {
            "ARROW:extension:name": "datasets.features.features.Array2DExtensionType",
            "ARROW:extension:metadata": json.dumps([[H, W], dtype]),
        }
        return pa.field(key, array.type, metadata=metadata), array
    flat = pa.array(values.astype(numpy_dtype).reshape(-1))
    array = pa.FixedSizeListArray.from_arrays(flat, feature["shape"][0])
    return pa.field(key, array.type), array


def _encode_video(path: Path, frames: np.ndarray, fps: int) -> None:
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(VIDEO_CODEC["codec"], rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = VIDEO_CODEC["pix_fmt"]
        stream.options = {k: str(VIDEO_CODEC[k]) for k in ("crf", "preset", "g")}
        for i, rgb in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame = frame.reformat(format=VIDEO_CODEC["pix_fmt"], threads=SWSCALE_THREADS)
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def _tasks_table(tasks: list[str]) -> pa.Table:
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    # lerobot reads this file with pandas and expects the task string as the index
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64"},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object"},
        ],
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _row_stats(row: Mapping[str, Any], key: str) -> dict[str, np.ndarray]:
    """One feature's stats from an episodes-parquet row (columns `stats/<key>/<stat>`)."""
    prefix = f"stats/{key}/"
    return {k[len(prefix) :]: np.asarray(v) for k, v in row.items() if k.startswith(prefix)}


def _stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


class LeRobotV3Writer:
    """Appends whole episodes to a LeRobot v3.0 dataset, one atomic commit per episode (see module doc).

    Only one process may write a dataset at a time. Episode-level `meta` (seed, success, perturbation, ...)
    is stored as extra columns of the episodes parquet and is what `has_episode` matches against on resume.
    """

    RESERVED = ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index")

    def __init__(self, root: Path, info: dict, rows: list[dict], tasks: list[str]):
        self.root = root
        self.info = info
        self.features: dict[str, dict] = info["features"]
        self._rows = rows
        self._tasks = {t: i for i, t in enumerate(tasks)}
        for r in rows:
            if (r["data/chunk_index"], r["data/file_index"]) != tuple(
                _chunk_file(r["episode_index"], CHUNKS_SIZE).values()
            ):
                raise UserError(
                    f"{root} stores several episodes per file (written by another tool); this writer "
                    "only appends to datasets it wrote, so write new episodes to a new folder."
                )
        # dataset stats, pooled once here and then one episode at a time (the pooling is associative)
        self._stats = (
            {k: aggregate_stats([_row_stats(r, k) for r in rows]) for k in self.features} if rows else {}
        )
        self._remove_uncommitted()
        self._write_meta()

    @classmethod
    def open_or_create(
        cls, root: str | Path, fps: int, features: Mapping[str, Mapping], robot_type: str = "sawyer"
    ) -> LeRobotV3Writer:
        """Open `root` for appending (its features must match) or create an empty dataset there."""
        root = Path(root)
        wanted = normalise_features(features)
        for feature in wanted.values():
            if feature["dtype"] == "video":
                feature["info"]["video.fps"] = fps
        if (root / "meta" / "info.json").exists():
            info = read_info(root)
            if info["features"] != wanted or info["fps"] != fps:
                raise UserError(
                    f"{root / 'meta/info.json'} was written with other features or fps than asked for now; "
                    "append with the same settings or write to a new folder."
                )
            return cls(root, info, read_episode_rows(root), read_tasks(root))
        if any((root / name).exists() for name in ("meta", "data", "videos")):
            raise UserError(
                f"{root} holds meta/, data/ or videos/ but no meta/info.json; it is not a dataset this writer "
                "can append to, so choose an empty folder."
            )
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 0,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": wanted,
        }
        return cls(root, info, [], [])

    @property
    def num_episodes(self) -> int:
        return len(self._rows)

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f["dtype"] == "video"]

    def episode_meta(self) -> list[dict]:
        """Per committed episode: episode_index, task, length and the extras given to `add_episode`."""
        return [
            {
                "episode_index": r["episode_index"],
                "task": r["tasks"][0],
                "length": r["length"],
                **{k: v for k, v in r.items() if k not in self.RESERVED and "/" not in k},
            }
            for r in self._rows
        ]

    def has_episode(self, match: Mapping[str, Any] | None = None, **fields: Any) -> bool:
        """True if a committed episode's metadata equals all given fields, e.g. `has_episode(seed=3)`."""
        wanted = {**(match or {}), **fields}
        return any(all(m.get(k) == v for k, v in wanted.items()) for m in self.episode_meta())

    def add_episode(
        self, frames: Mapping[str, np.ndarray], task: str, meta: Mapping[str, Any] | None = None
    ) -> int:
        """Write one episode and commit it; returns its episode_index. Nothing is visible until the commit."""
        meta = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in (meta or {}).items()}
        clash = [k for k in meta if k in self.RESERVED or "/" in k]
        if clash:
            raise UserError(f"episode meta keys {clash} clash with LeRobot's own columns; rename them.")
        length = self._check_frames(frames)
        episode = len(self._rows)
        new_task = task not in self._tasks
        task_index = self._tasks.setdefault(task, len(self._tasks))
        try:
            row = self._write_episode_files(frames, length, task, task_index)
            row.update(meta)
            self._rows.append(row)
            _atomic_write_table(self.root / "meta" / "tasks.parquet", _tasks_table(list(self._tasks)))
            self._write_episodes_file(episode // EPISODES_PER_META_FILE)  # the commit point
        except BaseException:
            del self._rows[episode:]  # never happened; its files get overwritten, or removed on reopen
            if new_task:
                del self._tasks[task]
            raise
        for key in self.features:
            pooled = [self._stats[key]] if key in self._stats else []
            self._stats[key] = aggregate_stats([*pooled, _row_stats(row, key)])
        self._write_meta()
        return episode

    def _write_episode_files(self, frames, length: int, task: str, task_index: int) -> dict[str, Any]:
        """Data parquet and videos of the next episode under their final names; returns its metadata row."""
        episode = len(self._rows)
        start = self._rows[-1]["dataset_to_index"] if self._rows else 0
        where = _chunk_file(episode, int(self.info["chunks_size"]))
        meta_where = _chunk_file(episode // EPISODES_PER_META_FILE, int(self.info["chunks_size"]))
        row: dict[str, Any] = {
            "episode_index": episode,
            "tasks": [task],
            "length": length,
            "data/chunk_index": where["chunk_index"],
            "data/file_index": where["file_index"],
            "dataset_from_index": start,
            "dataset_to_index": start + length,
        }
        self._write_data(episode, frames, length, start, task_index, where)
        for camera in self.camera_keys:
            final = _resolve(self.root, VIDEO_PATH, video_key=camera, **where)
            final.parent.mkdir(parents=True, exist_ok=True)
            tmp = _temp_name(final)
            _encode_video(tmp, np.asarray(frames[camera]), int(self.info["fps"]))
            _commit(tmp, final)
            row.update(
                {
                    f"videos/{camera}/chunk_index": where["chunk_index"],
                    f"videos/{camera}/file_index": where["file_index"],
                    f"videos/{camera}/from_timestamp": 0.0,
                    f"videos/{camera}/to_timestamp": length / float(self.info["fps"]),
                }
            )
        row["meta/episodes/chunk_index"] = meta_where["chunk_index"]
        row["meta/episodes/file_index"] = meta_where["file_index"]
        for key, stats in self._episode_stats(frames, length, start, episode, task_index).items():
            row.update({f"stats/{key}/{name}": value.tolist() for name, value in stats.items()})
        return row

    def close(self) -> None:
        """Rewrite info.json, tasks and stats.json from the committed episodes (each commit does so too)."""
        self._write_meta()

    def __enter__(self) -> LeRobotV3Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_frames(self, frames: Mapping[str, np.ndarray]) -> int:
        expected = [k for k in self.features if k not in DEFAULT_FEATURES]
        missing = [k for k in expected if k not in frames]
        extra = [k for k in frames if k not in self.features or k in DEFAULT_FEATURES]
        if missing or extra:
            raise UserError(
                f"add_episode frames are missing {missing} and have unknown keys {extra}; pass exactly the "
                f"features the dataset was created with ({expected})."
            )
        lengths = {k: len(frames[k]) for k in expected}
        if len(set(lengths.values())) != 1 or not next(iter(lengths.values())):
            raise UserError(f"add_episode frames need one common, non-zero leading length T, got {lengths}.")
        for key in expected:
            feature, shape = self.features[key], tuple(np.shape(frames[key])[1:])
            want = tuple(feature["shape"][:2]) if feature["dtype"] == "image" else tuple(feature["shape"])
            if shape != want and not (want == (1,) and shape == ()):
                raise UserError(
                    f"add_episode frames[{key!r}] has per-frame shape {shape}, the feature says {want}."
                )
        return next(iter(lengths.values()))

    def _bookkeeping(self, length: int, start: int, episode: int, task_index: int) -> dict[str, np.ndarray]:
        frame_index = np.arange(length, dtype=np.int64)
        return {
            "timestamp": (frame_index / float(self.info["fps"])).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(length, episode, dtype=np.int64),
            "index": start + frame_index,
            "task_index": np.full(length, task_index, dtype=np.int64),
        }

    def _write_data(self, episode, frames, length, start, task_index, where) -> None:
        columns = {k: np.asarray(v) for k, v in frames.items() if self.features[k]["dtype"] != "video"}
        columns.update(self._bookkeeping(length, start, episode, task_index))
        fields, arrays = zip(
            *(_data_column(k, columns[k], f) for k, f in self.features.items() if f["dtype"] != "video"),
            strict=True,
        )
        schema = pa.schema(fields, metadata={"huggingface": json.dumps(_hf_features(self.features))})
        final = _resolve(self.root, DATA_PATH, **where)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = _temp_name(final)
        pq.write_table(pa.Table.from_arrays(list(arrays), schema=schema), tmp)
        _commit(tmp, final)

    def _episode_stats(self, frames, length, start, episode, task_index) -> dict[str, dict[str, np.ndarray]]:
        columns = dict(frames)
        columns.update(self._bookkeeping(length, start, episode, task_index))
        out = {}
        for key, feature in self.features.items():
            values = np.asarray(columns[key])
            if feature["dtype"] == "image":  # depth stats in the stored unit, as lerobot's
                values = np.clip(np.rint(np.nan_to_num(values * 1000.0, posinf=0.0, neginf=0.0)), 0, 65535)
            out[key] = feature_stats(values, feature)
        return out

    def _write_episodes_file(self, meta_file: int) -> None:
        rows = [r for r in self._rows if r["episode_index"] // EPISODES_PER_META_FILE == meta_file]
        try:
            keys = dict.fromkeys(k for r in rows for k in r)  # extras may first appear in a later episode
            table = pa.table({k: pa.array([r.get(k) for r in rows]) for k in keys})
        except (pa.ArrowInvalid, pa.ArrowTypeError) as error:
            raise UserError(
                f"episode meta values must keep one type per key across episodes ({error})."
            ) from None
        path = _resolve(self.root, EPISODES_PATH, **_chunk_file(meta_file, int(self.info["chunks_size"])))
        _atomic_write_table(path, table)

    def _write_meta(self) -> None:
        self.info.update(
            total_episodes=len(self._rows),
            total_frames=self._rows[-1]["dataset_to_index"] if self._rows else 0,
            total_tasks=len(self._tasks),
            splits={"train": f"0:{len(self._rows)}"} if self._rows else {},
        )
        _atomic_write_text(self.root / "meta" / "info.json", json.dumps(self.info, indent=4))
        _atomic_write_table(self.root / "meta" / "tasks.parquet", _tasks_table(list(self._tasks)))
        if self._stats:
            text = json.dumps(_stats_to_json(self._stats), indent=2)
            _atomic_write_text(self.root / "meta" / "stats.json", text)

    def _remove_uncommitted(self) -> None:
        """Delete temp files and episode files that no committed row names (left by a crash)."""
        committed = {
            _resolve(self.root, DATA_PATH, **_chunk_file(r["episode_index"], CHUNKS_SIZE)) for r in self._rows
        }
        committed |= {
            _resolve(self.root, VIDEO_PATH, video_key=c, **_chunk_file(r["episode_index"], CHUNKS_SIZE))
            for r in self._rows
            for c in self.camera_keys
        }
        for folder in ("data", "videos", "meta"):
            for path in (self.root / folder).rglob("*"):
                if not path.is_file():
                    continue
                leftover = path.name.startswith(".") and ".tmp" in path.name
                if leftover or (folder != "meta" and path not in committed):
                    with contextlib.suppress(FileNotFoundError):
                        path.unlink()
