"""Reading LeRobot v3.0 datasets: any v3.0 file layout (shared files, cameras splitting files at different
episodes), on pyarrow + PyAV.

A file that is missing, truncated or disagrees with `meta/info.json` is one UserError naming it, never a
pyarrow or PyAV traceback: every read of a file goes through `_reading`.
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from guidedvla.data.lerobot.layout import (
    CODEBASE_VERSION,
    DEPTH_UNITS_IN_METRES,
    SWSCALE_THREADS,
    is_depth_feature,
    template_path,
)
from guidedvla.data.lerobot.stats import stats_from_json
from guidedvla.demo import resolve
from guidedvla.errors import UserError


@contextlib.contextmanager
def _reading(path: Path, what: str) -> Iterator[None]:
    """Turn the libraries' errors on reading `path` into one sentence naming the file."""
    try:
        yield
    except FileNotFoundError:
        raise UserError(
            f"{what} {path} is missing; the dataset is incomplete, copy or re-export it."
        ) from None
    except (pa.ArrowException, av.FFmpegError, OSError):
        raise UserError(
            f"{what} {path} cannot be read: it is truncated or corrupt, copy or re-export the dataset."
        ) from None


def _column_to_numpy(column: pa.ChunkedArray, feature: Mapping, key: str, path: Path) -> np.ndarray:
    """A data-parquet column as a [T, *shape] array (shape-[1] features as [T])."""
    array = column.combine_chunks()
    if isinstance(array, pa.ExtensionArray):  # `datasets`' Array2D, when something registered its type
        array = array.storage
    shape = [int(s) for s in feature["shape"]]
    while (
        pa.types.is_list(array.type)
        or pa.types.is_fixed_size_list(array.type)
        or pa.types.is_large_list(array.type)
    ):
        array = array.flatten()
    values = array.to_numpy(zero_copy_only=False)
    if values.size != len(column) * int(np.prod(shape)):
        raise UserError(
            f"data file {path} holds {values.size // max(1, len(column))} values per frame of {key!r}, "
            f"meta/info.json says shape {shape}; the metadata and the data disagree, re-export the dataset."
        )
    return values if shape == [1] else values.reshape(len(column), *shape)


def _decode_image_cell(cell: Mapping, root: Path) -> np.ndarray:
    data = cell.get("bytes")
    if data is None:
        if not cell.get("path"):
            raise UserError(
                f"an image cell under {root} has neither bytes nor a path; re-export the dataset."
            )
        with _reading(root / cell["path"], "image file"):
            data = (root / cell["path"]).read_bytes()
    with Image.open(io.BytesIO(data)) as image:
        return np.array(image)


def decode_video(path: Path, from_timestamp: float, length: int, fps: float) -> np.ndarray:
    """The `length` frames of one episode as uint8 [T,H,W,3]: seeks to the keyframe before from_timestamp
    and places each decoded frame by its presentation time (frame i sits at from_timestamp + i/fps)."""
    frames: np.ndarray | None = None
    filled = np.zeros(length, dtype=bool)
    with _reading(path, "video file"), av.open(str(path)) as container:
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

    version = CODEBASE_VERSION

    def __init__(self, root: str | Path, cache_episodes: int = 16):
        root = resolve(root)  # `demo:data`: the shipped demo episodes
        self.root = Path(root)
        self.info = read_info(self.root)
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.camera_keys, self.depth_keys = split_cameras(self.features)
        self.episodes = read_episode_rows(self.root, with_stats=False)
        check_episode_count(self.root, self.info, self.episodes)
        self.tasks = read_tasks(self.root)
        stats_path = self.root / "meta" / "stats.json"
        self.stats = stats_from_json(_read_json(stats_path)) if stats_path.exists() else {}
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
        return template_path(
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
        path = template_path(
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

    def _episode_rows(self, episode_index: int, path: Path, columns: list[str]) -> pa.Table:
        """The episode's rows of its data file, reading only the row groups that hold them."""
        row = self.episode(episode_index)
        file = pq.ParquetFile(path)
        absent = [c for c in columns if c not in file.schema_arrow.names]
        if absent:
            raise UserError(
                f"data file {path} has no column {absent[0]!r} although meta/info.json lists that feature; "
                "the metadata and the data disagree, re-export the dataset."
            )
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
        """Non-video features of one episode, each with leading axis T (depth in metres, see layout)."""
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
        path = self.data_path(episode_index)
        out = {}
        with _reading(path, "data file"):
            table = self._episode_rows(episode_index, path, keys)
            for key in keys:
                feature = self.features[key]
                if feature["dtype"] != "image":
                    out[key] = _column_to_numpy(table.column(key), feature, key, path)
                    continue
                images = np.stack([_decode_image_cell(c, self.root) for c in table.column(key).to_pylist()])
                if images.shape[1:3] != tuple(feature["shape"][:2]):
                    raise UserError(
                        f"data file {path} holds {key!r} images of {images.shape[1]}x{images.shape[2]} "
                        f"pixels, meta/info.json says shape {feature['shape']}; the metadata and the data "
                        "disagree, re-export the dataset."
                    )
                if is_depth_feature(feature):
                    unit = (feature.get("info") or {}).get("depth_unit", "mm")
                    images = images.astype(np.float32) * np.float32(DEPTH_UNITS_IN_METRES[unit])
                out[key] = images
        return out

    def read_video(self, episode_index: int, camera: str) -> np.ndarray:
        """Decoded frames of one camera of one episode, uint8 [T,H,W,3]."""
        if self.require(camera)["dtype"] == "image":
            return self.read_episode(episode_index, [camera])[camera]
        path, from_ts, _ = self.video_span(episode_index, camera)
        length = int(self.episode(episode_index)["length"])
        return self._cached(
            ("video", episode_index, camera), lambda: self._decode(path, from_ts, length, camera)
        )

    def _decode(self, path: Path, from_ts: float, length: int, camera: str) -> np.ndarray:
        frames = decode_video(path, from_ts, length, self.fps)
        shape = list(self.features[camera]["shape"])
        if list(frames.shape[1:]) != shape:
            raise UserError(
                f"video file {path} holds frames of shape {list(frames.shape[1:])}, meta/info.json says "
                f"{shape} for {camera!r}; the metadata and the video disagree, re-export the dataset."
            )
        return frames


def _read_json(path: Path) -> Any:
    with _reading(path, "metadata file"):
        text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise UserError(
            f"{path} is not valid JSON ({error}); restore it from the dataset's source."
        ) from None


def read_info(root: Path) -> dict:
    """`meta/info.json`, checked to be v3.0 and to carry what a reader needs (fps, features, path templates)."""
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise UserError(f"{path} does not exist; point at the root folder of a LeRobot v3.0 dataset.")
    info = _read_json(path)
    if not isinstance(info, dict) or info.get("codebase_version") != CODEBASE_VERSION:
        version = info.get("codebase_version") if isinstance(info, dict) else None
        raise UserError(
            f"{path} has codebase_version {version!r}, this reader needs "
            f"{CODEBASE_VERSION!r}; convert the dataset with lerobot's convert_dataset_v21_to_v30 script."
        )
    return check_info(info, path, ["fps", "data_path"])


def split_cameras(features: dict[str, dict]) -> tuple[list[str], list[str]]:
    """(camera keys, depth keys) of a features table, in its order: videos and RGB images are cameras, images
    marked as depth (`layout.is_depth_feature`) are depth maps."""
    cameras = [
        k
        for k, f in features.items()
        if f["dtype"] == "video" or (f["dtype"] == "image" and not is_depth_feature(f))
    ]
    return cameras, [k for k, f in features.items() if f["dtype"] == "image" and is_depth_feature(f)]


def check_info(info: dict, path: Path, needed: list[str]) -> dict:
    """`info` (of `path`, any version) checked to hold a features table of dtype/shape entries and the `needed`
    keys, plus `video_path` when a feature is a video; returns it."""
    features = info.get("features")
    if not isinstance(features, dict):
        raise UserError(f"{path} has no features table; restore it from the dataset's source.")
    if any(isinstance(f, dict) and f.get("dtype") == "video" for f in features.values()):
        needed = [*needed, "video_path"]
    absent = [k for k in needed if k not in info]
    if absent:
        raise UserError(f"{path} has no {absent[0]!r}; restore it from the dataset's source.")
    for key, feature in features.items():
        if (
            not isinstance(feature, dict)
            or "dtype" not in feature
            or not isinstance(feature.get("shape"), list)
        ):
            raise UserError(
                f"{path} gives feature {key!r} no dtype or shape list; restore it from the dataset's source."
            )
    return info


def read_tasks(root: Path) -> list[str]:
    """The task strings of `meta/tasks.parquet`, by task_index."""
    path = Path(root) / "meta" / "tasks.parquet"
    with _reading(path, "tasks file"):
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
        with _reading(f, "episodes metadata file"):
            names = pq.read_schema(f).names
            columns = names if with_stats else [c for c in names if not c.startswith("stats/")]
            rows += pq.read_table(f, columns=columns).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        raise UserError(
            f"{Path(root) / 'meta/episodes'} does not hold episodes 0..N-1; re-export the dataset."
        )
    return rows


def check_episode_count(root: Path, info: Mapping, rows: list[dict]) -> None:
    """Refuse episode metadata that disagrees with `meta/info.json`'s total_episodes (a lost or partly lost
    `meta/episodes/`). One row more is a committed episode whose info.json rewrite a crash cut off."""
    total = int(info.get("total_episodes", len(rows)))
    if len(rows) not in (total, total + 1):
        raise UserError(
            f"{Path(root) / 'meta/info.json'} says the dataset holds {total} episodes but "
            f"{Path(root) / 'meta/episodes'} lists {len(rows)}; its episode metadata is lost or damaged, so "
            "restore meta/episodes/ from a copy of the dataset before reading or appending to it."
        )
