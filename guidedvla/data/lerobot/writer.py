"""Writing LeRobot v3.0 datasets: whole episodes appended one atomic commit at a time, resumable after a crash.

Written on pyarrow + PyAV against the documented v3.0 layout (`layout.py`), because lerobot itself cannot sit
beside this project's torch: the newest lerobot on PyPI here (0.4.4) pins torch<2.11, av<16 and torchvision, and
0.6.1 (the version that wrote the test fixture) is not published.

The writer keeps the simplest valid layout: episode e gets its own data file and its own video file per camera,
at chunk e // chunks_size, file e % chunks_size, with from_timestamp 0. That makes each append atomic (each file
through `guidedvla.atomic`: temp name, fsync, rename) and costs nothing to read (a whole-file decode *is* the
episode). Episode rows go 200 to a meta/episodes file; rewriting the newest one atomically is the commit point:
an episode exists once its row is there. On reopen the writer removes what a crash can leave (temp files and the
files of the one episode after the last committed), and refuses, touching nothing, a dataset whose metadata
disagrees with itself or with its files (a lost meta/episodes/, episode files no row lists, listed files gone).
Video is h264 (libx264, yuv420p, crf 18) rather than lerobot's default AV1: both encode ~1.5-2k frames/s at
112 px here, but libsvtav1 prints a banner to stderr for every file, which would shred the collector's progress
bar. lerobot 0.4.4's LeRobotDataset (with torchvision stubbed out and its decoder swapped for PyAV, in a separate
venv) reads the writer's output frame for frame: tasks, Image/Array2D columns, extras, stats, video spans.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from guidedvla.atomic import atomic_path, atomic_write_json, atomic_write_text, is_temp_file
from guidedvla.data.lerobot.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    SWSCALE_THREADS,
    VIDEO_CODEC,
    VIDEO_PATH,
    chunk_file,
    normalise_features,
    template_path,
)
from guidedvla.data.lerobot.reader import check_episode_count, read_episode_rows, read_info, read_tasks
from guidedvla.data.lerobot.stats import aggregate_stats, feature_stats, row_stats, stats_to_json
from guidedvla.errors import UserError

# each commit rewrites the newest episodes file, so keep those small (lerobot rolls them by size)
EPISODES_PER_META_FILE = 200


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


def _atomic_write_table(path: Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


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
        self._check_metadata_matches_files()
        # dataset stats, pooled once here and then one episode at a time (the pooling is associative)
        self._stats = (
            {k: aggregate_stats([row_stats(r, k) for r in rows]) for k in self.features} if rows else {}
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
            rows = read_episode_rows(root)
            # tasks.parquet is written after info.json when a dataset is created: absent only while empty
            has_tasks = rows or (root / "meta" / "tasks.parquet").exists()
            return cls(root, info, rows, read_tasks(root) if has_tasks else [])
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
            self._stats[key] = aggregate_stats([*pooled, row_stats(row, key)])
        self._write_meta()
        return episode

    def _write_episode_files(self, frames, length: int, task: str, task_index: int) -> dict[str, Any]:
        """Data parquet and videos of the next episode under their final names; returns its metadata row."""
        episode = len(self._rows)
        start = self._rows[-1]["dataset_to_index"] if self._rows else 0
        where = chunk_file(episode, int(self.info["chunks_size"]))
        meta_where = chunk_file(episode // EPISODES_PER_META_FILE, int(self.info["chunks_size"]))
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
            with atomic_path(template_path(self.root, VIDEO_PATH, video_key=camera, **where)) as tmp:
                _encode_video(tmp, np.asarray(frames[camera]), int(self.info["fps"]))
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
        _atomic_write_table(
            template_path(self.root, DATA_PATH, **where), pa.Table.from_arrays(list(arrays), schema=schema)
        )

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
        path = template_path(self.root, EPISODES_PATH, **chunk_file(meta_file, int(self.info["chunks_size"])))
        _atomic_write_table(path, table)

    def _write_meta(self) -> None:
        self.info.update(
            total_episodes=len(self._rows),
            total_frames=self._rows[-1]["dataset_to_index"] if self._rows else 0,
            total_tasks=len(self._tasks),
            splits={"train": f"0:{len(self._rows)}"} if self._rows else {},
        )
        atomic_write_json(self.root / "meta" / "info.json", self.info, indent=4)
        _atomic_write_table(self.root / "meta" / "tasks.parquet", _tasks_table(list(self._tasks)))
        if self._stats:
            text = json.dumps(stats_to_json(self._stats), indent=2)
            atomic_write_text(self.root / "meta" / "stats.json", text)

    def _episode_files(self, episode: int) -> list[Path]:
        """Where this writer keeps episode `episode`: its data parquet, then one mp4 per camera."""
        where = chunk_file(episode, int(self.info["chunks_size"]))
        return [
            template_path(self.root, DATA_PATH, **where),
            *(template_path(self.root, VIDEO_PATH, video_key=c, **where) for c in self.camera_keys),
        ]

    def _check_metadata_matches_files(self) -> None:
        """Refuse, before anything is written or removed, a dataset whose metadata disagrees with itself or its
        files: trusting it would overwrite or delete episodes that are there (a lost meta/episodes/ lists none)."""
        root, rows = self.root, self._rows
        check_episode_count(root, self.info, rows)
        chunks_size = int(self.info["chunks_size"])
        own_files = [(r["data/chunk_index"], r["data/file_index"]) for r in rows]
        if own_files != [tuple(chunk_file(e, chunks_size).values()) for e in range(len(rows))]:
            raise UserError(
                f"{root} stores several episodes per file (written by another tool); this writer "
                "only appends to datasets it wrote, so write new episodes to a new folder."
            )
        unknown = sorted({r["tasks"][0] for r in rows} - set(self._tasks))
        if unknown:
            raise UserError(
                f"{root / 'meta/tasks.parquet'} lacks the task {unknown[0]!r} of a committed episode; the task "
                "metadata is damaged, so restore it from a copy of the dataset (nothing was changed)."
            )
        listed = {path for e in range(len(rows)) for path in self._episode_files(e)}
        missing = sorted(path for path in listed if not path.exists())
        if missing:
            raise UserError(
                f"{missing[0]} is missing although {root / 'meta/episodes'} lists its episode; restore the "
                "dataset's files from a copy or collect into a new folder (nothing was changed)."
            )
        # a crash can leave the files of the one episode after the last committed; any other is an episode
        # that the metadata lost, so appending (and removing leftovers) would destroy it
        present = {*root.glob("data/chunk-*/file-*.parquet"), *root.glob("videos/*/chunk-*/file-*.mp4")}
        unlisted = sorted(present - listed - set(self._episode_files(len(rows))))
        if unlisted:
            raise UserError(
                f"{root} holds {len(unlisted)} episode files that {root / 'meta/episodes'} does not list (e.g. "
                f"{unlisted[0].relative_to(root)}); its episode metadata is lost or damaged, so restore it from "
                "a copy of the dataset or collect into a new folder (nothing was changed)."
            )

    def _remove_uncommitted(self) -> None:
        """Delete what a crash leaves: temp files and the files of the episode after the last committed."""
        for path in self._episode_files(len(self._rows)):
            path.unlink(missing_ok=True)
        for folder in ("data", "videos", "meta"):
            for path in (self.root / folder).rglob("*"):
                if path.is_file() and is_temp_file(path):
                    path.unlink(missing_ok=True)
