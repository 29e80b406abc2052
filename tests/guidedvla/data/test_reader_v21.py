"""LeRobot v2.1 files: lerobot 0.3.3's LIBERO-layout fixture read back exactly, other chunk sizes, per-episode
mp4 cameras, v2.0 stats, and damaged files refused with one sentence naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV21Dataset
from guidedvla.errors import UserError
from tests.fixture_paths import FIXTURES
from tests.libero_layout import CAMERAS, MASK_OF_CAMERA, libero_episode, write_libero_v3, write_libero_v21

FIXTURE = FIXTURES / "lerobot_v21_libero" if FIXTURES is not None else None
SAMPLE = FIXTURE / "sample_a" if FIXTURE is not None else None
MASKS = tuple(MASK_OF_CAMERA.values())
# libx264 crf 18 yuv420p at 64x64: chroma is halved, so the square's coloured edges smear by up to ~80/255 on a
# few pixels; the mean absolute error of a frame stays near 2/255
VIDEO_FRAME_MAE = 4.0


@pytest.fixture(scope="module")
def expected() -> dict:
    if FIXTURE is None or not SAMPLE.exists():
        pytest.skip("shared/fixtures/lerobot_v21_libero not found; set GUIDEDVLA_FIXTURES")
    return json.loads((FIXTURE / "sample_a.expected.json").read_text())


@pytest.fixture(scope="module")
def sample(expected) -> LeRobotV21Dataset:
    return LeRobotV21Dataset(SAMPLE)


def copy_sample(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(SAMPLE, root)
    for path in root.rglob("*"):  # the fixture is read-only
        path.chmod(0o755 if path.is_dir() else 0o644)
    return root


def edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=4))


def bbox(mask: np.ndarray) -> list[int] | None:
    rows, cols = np.nonzero(mask)
    return None if rows.size == 0 else [int(rows.min()), int(cols.min()), int(rows.max()), int(cols.max())]


# ------------------------------------------------------------------------------------------- lerobot's files


def test_fixture_episodes_tasks_and_index_ranges(sample, expected):
    assert sample.version == "v2.1" and LeRobotV3Dataset.version == "v3.0"
    assert sample.num_episodes == 3 and sample.num_frames == 34 and sample.fps == 10
    assert sample.tasks == [t["task"] for t in expected["meta_files"]["tasks_jsonl"]]
    assert sample.camera_keys == ["image", "wrist_image"] and sample.depth_keys == []
    assert sample.info == expected["info_json"]
    for e, want in enumerate(expected["episodes"]):
        row = sample.episode(e)
        assert (row["episode_index"], row["length"], row["tasks"]) == (e, want["length"], want["tasks"])
        assert sample.task(e) == want["task"] == sample.tasks[want["task_index"]]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (
            want["dataset_from_index"],
            want["dataset_to_index"],
        )
        assert sample.data_path(e) == SAMPLE / want["data_file"]


def test_fixture_per_frame_values_are_bit_exact(sample, expected):
    for e, want in enumerate(expected["episodes"]):
        got = sample.read_episode(e)
        assert list(got) == list(sample.features)  # every feature: the fixture has no video
        for key in ("state", "actions", "joint_state"):
            assert got[key].dtype == np.float32 and got[key].shape == (want["length"], len(want[key][0]))
            np.testing.assert_array_equal(got[key], np.float32(want[key]))
        np.testing.assert_array_equal(got["timestamp"], np.float32(want["timestamp"]))
        assert got["timestamp"].dtype == np.float32
        for key in ("frame_index", "index", "observation.skill_id"):
            assert got[key].dtype == np.int64 and got[key].shape == (want["length"],)
            np.testing.assert_array_equal(got[key], want[key])
        np.testing.assert_array_equal(got["episode_index"], np.full(want["length"], e))
        np.testing.assert_array_equal(got["task_index"], np.full(want["length"], want["task_index"]))
        assert got["observation.skill_text"].tolist() == want["observation.skill_text"]
        for key in MASKS:
            assert got[key].dtype == np.float32 and got[key].shape == (want["length"], 16, 16)
            assert set(np.unique(got[key])) <= {0.0, 1.0}
            assert got[key].sum((1, 2)).tolist() == want[f"{key}_sum"]
            assert [bbox(m) for m in got[key]] == want[f"{key}_bbox_rc"]


def test_fixture_decoded_png_frames_match_the_frame_checks(sample, expected):
    for check in expected["frame_checks"]:
        e, t = check["episode_index"], check["frame_index"]
        for cam, want in check["cameras"].items():
            frames = sample.read_video(e, cam)
            assert frames.dtype == np.uint8 and frames.shape == (sample.episode(e)["length"], 64, 64, 3)
            mean = frames[t].reshape(-1, 3).mean(0)
            assert np.round(mean, 4).tolist() == want["parquet_png_direct_mean_rgb_0_255"]
            assert (
                np.round(mean, 4).tolist() == want["lerobot_mean_rgb_0_255"] == want["source_mean_rgb_0_255"]
            )
            np.testing.assert_allclose(mean / 255.0, want["lerobot_mean_rgb_0_1"], atol=1e-8)
            y, x, side = check["square_yx_side"][cam]
            square = frames[t, y : y + side, x : x + side].reshape(-1, 3)
            assert (square == square[0]).all()  # the square sits where the generator put it
        masks = sample.read_episode(e, list(check["mask_sums"]))
        assert {k: float(v[t].sum()) for k, v in masks.items()} == check["mask_sums"]


def lerobot_aggregate(per_episode: list[dict]) -> dict:
    """lerobot 0.3.3's aggregate_stats (compute_stats.py): count-weighted mean, pooled variance."""
    out = {}
    for key in dict.fromkeys(k for s in per_episode for k in s):
        stats = [
            {n: np.asarray(v, dtype=np.float64) for n, v in s[key].items()} for s in per_episode if key in s
        ]
        means, counts = np.stack([s["mean"] for s in stats]), np.stack([s["count"] for s in stats])
        total = counts.sum(0)
        counts = counts.reshape(-1, *[1] * (means.ndim - 1))
        mean = (means * counts).sum(0) / total
        variance = ((np.stack([s["std"] ** 2 for s in stats]) + (means - mean) ** 2) * counts).sum(0) / total
        out[key] = {
            "min": np.stack([s["min"] for s in stats]).min(0),
            "max": np.stack([s["max"] for s in stats]).max(0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": total,
        }
    return out


def test_fixture_stats_pool_episodes_stats_jsonl_as_lerobot(sample, expected):
    want = lerobot_aggregate([row["stats"] for row in expected["meta_files"]["episodes_stats_jsonl"]])
    assert set(sample.stats) == set(want) == set(sample.features) - {"observation.skill_text"}
    for key, stats in want.items():
        assert set(sample.stats[key]) == set(stats), key
        for name, value in stats.items():
            assert sample.stats[key][name].shape == value.shape, (key, name)
            np.testing.assert_allclose(sample.stats[key][name], value, rtol=1e-12, atol=1e-15, err_msg=key)
    assert sample.stats["image"]["mean"].shape == (3, 1, 1)
    assert sample.stats["wrist_attention_object_mask"]["std"].shape == (16, 16)
    assert sample.stats["observation.skill_id"]["max"].tolist() == [3]
    assert sample.stats["index"]["count"].tolist() == [34]


def test_other_chunks_size_reads_the_same(tmp_path, sample):
    root = copy_sample(tmp_path)
    edit_json(root / "meta" / "info.json", lambda info: info.update(chunks_size=2, total_chunks=2))
    with pytest.raises(UserError, match="chunk-001/episode_000002.parquet is missing"):
        LeRobotV21Dataset(root).read_episode(2)  # episode 2 now lives in chunk 1
    (root / "data" / "chunk-001").mkdir()
    (root / "data/chunk-000/episode_000002.parquet").rename(root / "data/chunk-001/episode_000002.parquet")
    moved = LeRobotV21Dataset(root)
    assert moved.data_path(2) == root / "data/chunk-001/episode_000002.parquet"
    assert moved.episodes == sample.episodes and moved.tasks == sample.tasks
    for e in range(3):
        for key, value in sample.read_episode(e).items():
            np.testing.assert_array_equal(moved.read_episode(e)[key], value, err_msg=key)


def test_v20_takes_stats_json_and_v21_prefers_the_episode_stats(tmp_path, sample):
    root = copy_sample(tmp_path)
    pooled = {"state": {"mean": [[0.5] * 8], "std": [1.0] * 8}}
    (root / "meta" / "stats.json").write_text(json.dumps(pooled))
    both = LeRobotV21Dataset(root)
    np.testing.assert_array_equal(both.stats["state"]["mean"], sample.stats["state"]["mean"])
    edit_json(root / "meta" / "info.json", lambda info: info.update(codebase_version="v2.0"))
    (root / "meta" / "episodes_stats.jsonl").unlink()
    old = LeRobotV21Dataset(root)
    assert old.version == "v2.0" and set(old.stats) == {"state"}
    np.testing.assert_array_equal(old.stats["state"]["mean"], np.full((1, 8), 0.5))
    np.testing.assert_array_equal(old.read_episode(1)["state"], sample.read_episode(1)["state"])


# -------------------------------------------------------------------------------- the test-side writers


def test_libero_writer_writes_the_fixture_layout(tmp_path, expected):
    """tests/libero_layout.py's v2.1 files have the fixture's info keys, column types, `huggingface` feature
    types and stats shapes, so tests written against it hold for lerobot's files too."""
    root = write_libero_v21(tmp_path / "ds", [libero_episode(0, 9), libero_episode(1, 14)])
    info = json.loads((root / "meta" / "info.json").read_text())
    assert list(info) == list(expected["info_json"])
    features = {k: {n: v for n, v in f.items() if n != "names"} for k, f in info["features"].items()}
    want = {
        k: {n: v for n, v in f.items() if n != "names"} for k, f in expected["info_json"]["features"].items()
    }
    assert features == want
    layout = expected["parquet_layout"]["data/chunk-000/episode_000000.parquet"]
    schema = pq.read_schema(root / "data/chunk-000/episode_000001.parquet")
    fixture_schema = pq.read_schema(SAMPLE / "data/chunk-000/episode_000000.parquet")
    assert list(schema.names) == list(layout["columns_plain_pyarrow"])
    assert {f.name: (str(f.type), f.metadata) for f in schema} == {
        f.name: (str(f.type), f.metadata) for f in fixture_schema
    }
    assert json.loads(schema.metadata[b"huggingface"])["info"]["features"] == layout["huggingface_features"]
    ours = json.loads((root / "meta" / "episodes_stats.jsonl").read_text().splitlines()[0])["stats"]
    theirs = expected["meta_files"]["episodes_stats_jsonl"][0]["stats"]
    shapes = {k: {n: np.shape(v) for n, v in s.items()} for k, s in ours.items()}
    assert shapes == {k: {n: np.shape(v) for n, v in s.items()} for k, s in theirs.items()}
    assert [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines()] == [
        {"episode_index": 0, "tasks": [libero_episode(0, 9)["task"]], "length": 9},
        {"episode_index": 1, "tasks": [libero_episode(1, 14)["task"]], "length": 14},
    ]


@pytest.fixture(scope="module")
def episodes() -> list[dict]:
    return [libero_episode(0, 12), libero_episode(1, 10), libero_episode(2, 9)]


def test_per_episode_mp4_cameras_read_back(tmp_path, episodes):
    root = write_libero_v21(tmp_path / "ds", episodes, video=True, chunks_size=2)
    dataset = LeRobotV21Dataset(root, cache_episodes=2)
    assert dataset.camera_keys == list(CAMERAS) and dataset.info["total_videos"] == 6
    assert "image" not in pq.read_schema(dataset.data_path(0)).names
    for e, written in enumerate(episodes):
        assert "image" not in dataset.read_episode(e)
        for cam in CAMERAS:
            path, start, end = dataset.video_span(e, cam)
            assert path == root / f"videos/chunk-{e // 2:03d}/{cam}/episode_{e:06d}.mp4" and path.exists()
            assert (start, end) == (0.0, len(written[cam]) / 10)
            frames = dataset.read_video(e, cam)
            assert frames.dtype == np.uint8 and frames.shape == written[cam].shape
            mae = np.abs(frames.astype(np.float64) - written[cam]).mean((1, 2, 3))
            assert mae.max() < VIDEO_FRAME_MAE, (e, cam, mae)
        np.testing.assert_array_equal(dataset.read_episode(e)["state"], written["state"])
    assert len(dataset._frames_cache) == 2  # bounded LRU
    with pytest.raises(UserError, match="'image' is a video feature"):
        dataset.read_episode(0, ["image"])


def test_v3_libero_layout_reads_like_v21(tmp_path, episodes):
    v21 = LeRobotV21Dataset(write_libero_v21(tmp_path / "v21", episodes))
    for video in (True, False):
        v3 = LeRobotV3Dataset(write_libero_v3(tmp_path / f"v3_{video}", episodes, video=video))
        assert v3.camera_keys == v21.camera_keys and v3.tasks == v21.tasks
        assert [v3.episode(e)["length"] for e in range(3)] == [v21.episode(e)["length"] for e in range(3)]
        for e in range(3):
            got, want = v3.read_episode(e), v21.read_episode(e)
            for key in ("state", "joint_state", "actions", "observation.skill_id", *MASKS, "index"):
                np.testing.assert_array_equal(got[key], want[key], err_msg=key)
            for cam in CAMERAS:
                diff = np.abs(v3.read_video(e, cam).astype(np.float64) - v21.read_video(e, cam))
                assert diff.mean((1, 2, 3)).max() < (VIDEO_FRAME_MAE if video else 1e-9)
    unannotated = LeRobotV21Dataset(write_libero_v21(tmp_path / "plain", episodes, annotations=False))
    assert list(unannotated.features)[:5] == ["image", "wrist_image", "state", "joint_state", "actions"]
    assert "observation.skill_id" not in unannotated.features and MASKS[0] not in unannotated.features


# ------------------------------------------------------------------------------------------- damaged files


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def edit_lines(path: Path, edit) -> None:
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    path.write_text("".join(json.dumps(r) + "\n" for r in edit(lines)))


def _set_length(rows):
    rows[0]["length"] += 1
    return rows


def _set_task(rows):
    rows[1]["tasks"] = ["a task tasks.jsonl lacks"]
    return rows


DATA_1 = "data/chunk-000/episode_000001.parquet"
INFO, EPISODES, TASKS, STATS = (
    "meta/info.json",
    "meta/episodes.jsonl",
    "meta/tasks.jsonl",
    "meta/episodes_stats.jsonl",
)
CORRUPTIONS = {
    # name: (damage done to a copy of the fixture, a read of it, the file its error must name)
    "missing episodes.jsonl": (lambda r: (r / EPISODES).unlink(), LeRobotV21Dataset, EPISODES),
    "missing tasks.jsonl": (lambda r: (r / TASKS).unlink(), LeRobotV21Dataset, TASKS),
    "missing info.json": (lambda r: (r / INFO).unlink(), LeRobotV21Dataset, INFO),
    "truncated info.json": (lambda r: truncate(r / INFO), LeRobotV21Dataset, INFO),
    "wrong codebase_version": (
        lambda r: edit_json(r / INFO, lambda i: i.update(codebase_version="v3.0")),
        LeRobotV21Dataset,
        INFO,
    ),
    "info.json without chunks_size": (
        lambda r: edit_json(r / INFO, lambda i: i.pop("chunks_size")),
        LeRobotV21Dataset,
        INFO,
    ),
    "truncated episodes.jsonl": (lambda r: truncate(r / EPISODES), LeRobotV21Dataset, EPISODES),
    "episodes.jsonl lost an episode": (
        lambda r: edit_lines(r / EPISODES, lambda rows: rows[:2]),
        LeRobotV21Dataset,
        EPISODES,
    ),
    "episodes.jsonl names an unknown task": (
        lambda r: edit_lines(r / EPISODES, _set_task),
        LeRobotV21Dataset,
        TASKS,
    ),
    "truncated tasks.jsonl": (lambda r: truncate(r / TASKS), LeRobotV21Dataset, TASKS),
    "truncated episodes_stats.jsonl": (lambda r: truncate(r / STATS), LeRobotV21Dataset, STATS),
    "truncated data parquet": (
        lambda r: truncate(r / DATA_1),
        lambda r: LeRobotV21Dataset(r).read_episode(1),
        DATA_1,
    ),
    "missing data parquet": (
        lambda r: (r / DATA_1).unlink(),
        lambda r: LeRobotV21Dataset(r).read_video(1, "image"),
        DATA_1,
    ),
    "frame count disagrees with episodes.jsonl": (
        lambda r: edit_lines(r / EPISODES, _set_length),
        lambda r: LeRobotV21Dataset(r).read_episode(0),
        "data/chunk-000/episode_000000.parquet",
    ),
    "a feature info.json lists but the data lacks": (
        lambda r: edit_json(
            r / INFO, lambda i: i["features"].update(extra={"dtype": "float32", "shape": [2]})
        ),
        lambda r: LeRobotV21Dataset(r).read_episode(1),
        DATA_1,
    ),
    "state shape changed in info.json": (
        lambda r: edit_json(r / INFO, lambda i: i["features"]["state"].update(shape=[5])),
        lambda r: LeRobotV21Dataset(r).read_episode(1, ["state"]),
        INFO,
    ),
}


@pytest.mark.parametrize("case", CORRUPTIONS)
def test_a_damaged_dataset_is_one_sentence_naming_the_file(tmp_path, expected, case):
    damage, read, file_named = CORRUPTIONS[case]
    root = copy_sample(tmp_path)
    damage(root)
    with pytest.raises(UserError) as caught:
        read(root)
    message = str(caught.value)
    assert file_named in message and "\n" not in message, message


VIDEO_0 = "videos/chunk-000/wrist_image/episode_000000.mp4"


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage"])
def test_a_damaged_mp4_is_one_sentence_naming_it(tmp_path, damage):
    root = write_libero_v21(tmp_path / "ds", [libero_episode(0, 12)], video=True)
    path = root / VIDEO_0
    {
        "missing": path.unlink,
        "truncated": lambda: truncate(path),
        "garbage": lambda: path.write_bytes(b"\0" * 512),
    }[damage]()
    with pytest.raises(UserError) as caught:
        LeRobotV21Dataset(root).read_video(0, "wrist_image")
    assert VIDEO_0 in str(caught.value) and "\n" not in str(caught.value), str(caught.value)
