"""LeRobot v3.0 files: lerobot 0.6.1's files read back exactly; ours read back and survive crashes."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV3Writer
from guidedvla.data.lerobot import writer as lerobot_writer
from guidedvla.errors import UserError
from tests.fixture_paths import lerobot_v3_fixture

FIXTURES = lerobot_v3_fixture()
SAMPLE = FIXTURES / "sample_a"
EXPECTED = json.loads((FIXTURES / "sample_a.expected.json").read_text())
FRONT, WRIST = "observation.images.front", "observation.images.wrist"


@pytest.fixture(scope="module")
def sample() -> LeRobotV3Dataset:
    return LeRobotV3Dataset(SAMPLE)


# ------------------------------------------------------------------------------------------- lerobot's files


def test_fixture_lengths_tasks_and_episode_file_map(sample):
    assert sample.num_episodes == 2 and sample.num_frames == 56 and sample.fps == 20
    assert sample.tasks == [t["task"] for t in EXPECTED["tasks_parquet"]]
    assert sample.camera_keys == [FRONT, WRIST] and sample.depth_keys == ["observation.depth"]
    for e, expected in enumerate(EXPECTED["episodes"]):
        row = sample.episode(e)
        assert row["length"] == expected["length"]
        assert sample.task(e) == expected["task"]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (
            expected["dataset_from_index"],
            expected["dataset_to_index"],
        )
        assert sample.data_path(e) == SAMPLE / expected["data_file"]
        for camera, span in expected["videos"].items():
            assert sample.video_span(e, camera) == (
                SAMPLE / span["file"],
                pytest.approx(span["from_timestamp"]),
                pytest.approx(span["to_timestamp"]),
            )


def test_fixture_low_dim_arrays_are_exact(sample):
    for e, expected in enumerate(EXPECTED["episodes"]):
        frames = sample.read_episode(e)
        np.testing.assert_array_equal(frames["observation.state"], np.float32(expected["observation.state"]))
        np.testing.assert_array_equal(frames["action"], np.float32(expected["action"]))
        np.testing.assert_array_equal(frames["observation.skill_id"], expected["observation.skill_id"])
        np.testing.assert_array_equal(frames["timestamp"], np.float32(expected["timestamps"]))
        np.testing.assert_array_equal(frames["frame_index"], np.arange(expected["length"]))
        assert (
            frames["observation.state"].dtype == np.float32
            and frames["observation.skill_id"].dtype == np.int64
        )


def test_fixture_depth_is_metres_and_mask_sums_match(sample):
    for e, expected in enumerate(EXPECTED["episodes"]):
        frames = sample.read_episode(e)
        depth_mm = frames["observation.depth"].astype(np.float64) * 1000.0
        assert np.abs(depth_mm - np.rint(depth_mm)).max() <= 1e-3  # float32 metres of integer millimetres
        np.testing.assert_array_equal(np.rint(depth_mm).sum((1, 2)), expected["depth_mm_sum"])
        mask = frames["observation.object_mask.front"]
        assert mask.dtype == np.uint8 and mask.shape == (expected["length"], 96, 96)
        np.testing.assert_array_equal(mask.sum((1, 2)), expected["mask_sum"])
    first = EXPECTED["frame_checks"][0]
    depth_mm = np.rint(sample.read_episode(0)["observation.depth"][0] * 1000.0)
    assert (depth_mm[0, 0], depth_mm[95, 95], depth_mm[36, 0]) == (1500, 2191, 800)
    assert depth_mm.sum() == first["depth"]["stored_sum"]
    y, x, side = first["mask"]["square_yx_side"]
    assert sample.read_episode(0)["observation.object_mask.front"][0, y : y + side, x : x + side].all()


def test_fixture_decoded_rgb_matches_lerobot_within_tolerance(sample):
    tolerance = float(
        EXPECTED["tolerances_suggested"][
            "video mean_rgb vs lerobot_mean_rgb_0_255 when decoding with another FFmpeg build"
        ]
    )
    for check in EXPECTED["frame_checks"]:
        for camera, expected in check["cameras"].items():
            frame = sample.read_video(check["episode_index"], camera)[check["frame_index"]]
            mean_rgb = frame.reshape(-1, 3).mean(0)
            assert np.abs(mean_rgb - expected["lerobot_mean_rgb_0_255"]).max() <= tolerance


def test_second_episode_is_found_by_its_from_timestamp(sample):
    with av.open(str(SAMPLE / "videos" / FRONT / "chunk-000" / "file-000.mp4")) as container:
        whole_file = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    assert len(whole_file) == 56
    np.testing.assert_array_equal(sample.read_video(1, FRONT), whole_file[25:])
    np.testing.assert_array_equal(sample.read_video(0, FRONT), whole_file[:25])


def test_cameras_that_split_files_at_different_episodes(tmp_path, sample):
    """Wrist moves episode 1 into its own file (as lerobot does when a file fills up); front stays shared."""
    root = tmp_path / "split"
    shutil.copytree(SAMPLE, root)
    wrist_ep1 = sample.read_video(1, WRIST)
    lerobot_writer._encode_video(root / "videos" / WRIST / "chunk-000" / "file-001.mp4", wrist_ep1, 20)
    episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(episodes_file)
    for column, value in ((f"videos/{WRIST}/file_index", 1), (f"videos/{WRIST}/from_timestamp", 0.0)):
        values = table.column(column).to_pylist()
        values[1] = value
        table = table.set_column(
            table.schema.get_field_index(column), column, pa.array(values, table.schema.field(column).type)
        )
    pq.write_table(table, episodes_file)
    split = LeRobotV3Dataset(root)
    assert split.video_span(1, WRIST)[0].name == "file-001.mp4"
    with av.open(str(root / "videos" / WRIST / "chunk-000" / "file-001.mp4")) as container:
        own_file = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    np.testing.assert_array_equal(split.read_video(1, WRIST), own_file)
    assert np.abs(own_file.astype(int) - wrist_ep1).mean() < 4.0
    np.testing.assert_array_equal(split.read_video(1, FRONT), sample.read_video(1, FRONT))


# ------------------------------------------------------------------------------------------- our writer

SIZE, T = 32, 12
FEATURES = {
    FRONT: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]},
    WRIST: {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]},
    "observation.depth": {"dtype": "float32", "shape": [SIZE, SIZE], "names": ["height", "width"]},
    "observation.object_mask.front": {"dtype": "uint8", "shape": [SIZE, SIZE], "names": ["height", "width"]},
    "observation.object_mask.wrist": {"dtype": "uint8", "shape": [SIZE, SIZE], "names": ["height", "width"]},
    "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "gripper"]},
    "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
    "observation.skill_id": {"dtype": "int64", "shape": [1], "names": ["skill_id"]},
}


def make_frames(seed: int, length: int = T) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:SIZE, :SIZE]
    t = np.arange(length)[:, None, None]
    front = np.stack([(xx * 6 + t * 5) % 256 + 0 * yy, yy * 7 + 0 * t, np.full_like(xx * t, 40 * seed)], -1)
    masks = np.zeros((length, SIZE, SIZE), dtype=np.uint8)
    masks[:, 8:16, 4:20] = 1
    return {
        FRONT: front.astype(np.uint8),
        WRIST: (255 - front).astype(np.uint8),
        "observation.depth": (0.5 + 0.01 * xx + 0.02 * yy + 0.001 * t).astype(np.float32),
        "observation.object_mask.front": masks,
        "observation.object_mask.wrist": masks[:, ::-1].astype(bool),
        "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(length, 4)).astype(np.float32),
        "observation.skill_id": rng.integers(0, 4, size=length),
    }


def write_dataset(root: Path, episodes: int = 2) -> list[dict[str, np.ndarray]]:
    writer = LeRobotV3Writer.open_or_create(root, fps=10, features=FEATURES, robot_type="sawyer")
    written = [make_frames(seed) for seed in range(episodes)]
    for seed, frames in enumerate(written):
        index = writer.add_episode(
            frames, task=f"task {seed % 2}", meta={"seed": seed, "success": bool(seed % 2)}
        )
        assert index == seed
    writer.close()
    return written


def test_written_episodes_read_back(tmp_path):
    written = write_dataset(tmp_path / "ds", episodes=3)
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    assert dataset.num_episodes == 3 and dataset.num_frames == 3 * T and dataset.tasks == ["task 0", "task 1"]
    for e, frames in enumerate(written):
        back = dataset.read_episode(e)
        for key in ("observation.state", "action", "observation.skill_id", "observation.object_mask.front"):
            np.testing.assert_array_equal(back[key], frames[key])
        np.testing.assert_array_equal(
            back["observation.object_mask.wrist"], frames["observation.object_mask.wrist"]
        )
        assert np.abs(back["observation.depth"] - frames["observation.depth"]).max() <= 0.5e-3 + 1e-6
        np.testing.assert_array_equal(back["index"], np.arange(e * T, (e + 1) * T))
        np.testing.assert_array_equal(back["task_index"], np.full(T, e % 2))
        for camera in (FRONT, WRIST):
            decoded = dataset.read_video(e, camera).astype(np.float64)
            assert decoded.shape == (T, SIZE, SIZE, 3)
            assert np.abs(decoded - frames[camera]).mean() < 4.0
        assert dataset.episode(e)["seed"] == e and dataset.episode(e)["success"] == bool(e % 2)


def test_written_files_follow_lerobot_conventions(tmp_path):
    write_dataset(tmp_path / "ds")
    root = tmp_path / "ds"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "sawyer"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 2 * T, 2)
    assert info["data_path"] == EXPECTED["info_json"]["data_path"]
    assert info["video_path"] == EXPECTED["info_json"]["video_path"]
    assert set(info["features"]) == set(FEATURES) | {
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    }
    assert (
        info["features"][FRONT]["dtype"] == "video"
        and info["features"][FRONT]["info"]["video.pix_fmt"] == "yuv420p"
    )
    assert info["features"]["observation.depth"] == {
        "dtype": "image",
        "shape": [SIZE, SIZE, 1],
        "names": ["height", "width", "channels"],
        "info": {"is_depth_map": True, "depth_unit": "mm"},
    }
    schema = pq.read_schema(root / "data" / "chunk-000" / "file-001.parquet")
    fixture_schema = pq.read_schema(SAMPLE / "data" / "chunk-000" / "file-000.parquet")
    for key in ("observation.depth", "observation.skill_id", "timestamp", "index", "task_index"):
        assert schema.field(key).type == fixture_schema.field(key).type
    assert schema.field("observation.state").type == pa.list_(pa.float32(), 4)  # fixture: the same, of 8
    mask_field, fixture_mask_field = (
        s.field("observation.object_mask.front") for s in (schema, fixture_schema)
    )
    assert mask_field.type == fixture_mask_field.type == pa.list_(pa.list_(pa.uint8()))
    name = b"ARROW:extension:name"
    assert mask_field.metadata[name] == fixture_mask_field.metadata[name]
    assert json.loads(mask_field.metadata[b"ARROW:extension:metadata"]) == [[SIZE, SIZE], "uint8"]
    cell = (
        pq.read_table(root / "data" / "chunk-000" / "file-000.parquet").column("observation.depth")[0].as_py()
    )
    assert cell["bytes"][:4] == bytes.fromhex("49492a00")  # little-endian TIFF, as the fixture
    episodes_columns = set(
        pq.read_schema(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").names
    )
    fixture_columns = set(
        pq.read_schema(SAMPLE / "meta" / "episodes" / "chunk-000" / "file-000.parquet").names
    )
    assert {c for c in fixture_columns if not c.startswith("stats/")} <= episodes_columns
    assert json.loads(pq.read_schema(root / "meta" / "tasks.parquet").metadata[b"pandas"])[
        "index_columns"
    ] == ["task"]
    with av.open(str(root / "videos" / FRONT / "chunk-000" / "file-001.mp4")) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt, stream.frames) == (
            "h264",
            "yuv420p",
            T,
        )


def test_stats_pool_all_frames_in_lerobot_layout(tmp_path):
    written = write_dataset(tmp_path / "ds", episodes=3)
    stats = json.loads((tmp_path / "ds" / "meta" / "stats.json").read_text())
    state = np.concatenate([f["observation.state"] for f in written]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["min"], state.min(0))
    assert stats["observation.state"]["count"] == [3 * T]
    front = stats[FRONT]
    assert np.shape(front["mean"]) == (3, 1, 1) and 0.0 <= np.min(front["min"]) <= np.max(front["max"]) <= 1.0
    assert np.shape(front["q01"]) == (3, 1, 1) and np.shape(stats["observation.depth"]["mean"]) == (1, 1, 1)
    assert front["mean"][2][0][0] == pytest.approx(np.mean([40 * s / 255 for s in range(3)]), abs=0.02)


def test_reopen_continues_indices_and_knows_what_is_done(tmp_path):
    write_dataset(tmp_path / "ds", episodes=2)
    writer = LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=10, features=FEATURES)
    assert writer.has_episode(seed=1) and not writer.has_episode(seed=2)
    assert [m["seed"] for m in writer.episode_meta()] == [0, 1]
    assert writer.add_episode(make_frames(2), task="task 2", meta={"seed": 2, "success": True}) == 2
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    np.testing.assert_array_equal(dataset.read_episode(2)["index"], np.arange(2 * T, 3 * T))
    assert dataset.tasks == ["task 0", "task 1", "task 2"]
    actions = np.concatenate([make_frames(seed)["action"] for seed in range(3)]).astype(np.float64)
    np.testing.assert_allclose(dataset.stats["action"]["std"], actions.std(0), rtol=1e-6)
    assert dataset.stats["action"]["count"].tolist() == [3 * T]


def test_episode_rows_roll_over_into_new_meta_files(tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot_writer, "EPISODES_PER_META_FILE", 2)
    write_dataset(tmp_path / "ds", episodes=3)
    files = sorted(p.name for p in (tmp_path / "ds" / "meta" / "episodes" / "chunk-000").iterdir())
    assert files == ["file-000.parquet", "file-001.parquet"]
    dataset = LeRobotV3Dataset(tmp_path / "ds")
    assert [dataset.episode(e)["meta/episodes/file_index"] for e in range(3)] == [0, 0, 1]
    writer = LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=10, features=FEATURES)
    assert writer.add_episode(make_frames(3), task="task 1", meta={"seed": 3}) == 3
    assert LeRobotV3Dataset(tmp_path / "ds").read_episode(3)["episode_index"].tolist() == [3] * T


def test_episode_extras_may_nest_and_first_appear_later(tmp_path):
    writer = LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=10, features=FEATURES)
    writer.add_episode(make_frames(0, length=3), task="t", meta={"seed": 0})
    perturbation = {"knob": "lighting", "level": 2}
    writer.add_episode(make_frames(1, length=3), task="t", meta={"seed": 1, "perturbation": perturbation})
    assert LeRobotV3Dataset(tmp_path / "ds").episode(1)["perturbation"] == perturbation
    assert LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=10, features=FEATURES).has_episode(
        seed=1, perturbation=perturbation
    )
    with pytest.raises(UserError, match="one type per key"):
        writer.add_episode(make_frames(2, length=3), task="t", meta={"seed": "two"})
    assert LeRobotV3Dataset(tmp_path / "ds").num_episodes == 2


def test_writer_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "data").mkdir()
    with pytest.raises(UserError, match="no meta/info.json"):
        LeRobotV3Writer.open_or_create(tmp_path, fps=10, features=FEATURES)


def test_failure_mid_episode_leaves_no_partial_episode(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    write_dataset(root, episodes=1)
    writer = LeRobotV3Writer.open_or_create(root, fps=10, features=FEATURES)

    def crash(path, frames, fps):
        raise RuntimeError("simulated crash while encoding video")

    monkeypatch.setattr(lerobot_writer, "_encode_video", crash)
    with pytest.raises(RuntimeError):
        writer.add_episode(make_frames(1), task="new task", meta={"seed": 1})
    assert (root / "data" / "chunk-000" / "file-001.parquet").exists()  # the data file was written ...
    dataset = LeRobotV3Dataset(root)  # ... but the episode is not there
    assert dataset.num_episodes == 1 and dataset.tasks == ["task 0"] and not writer.has_episode(seed=1)
    monkeypatch.undo()
    reopened = LeRobotV3Writer.open_or_create(root, fps=10, features=FEATURES)
    assert not (root / "data" / "chunk-000" / "file-001.parquet").exists()
    assert reopened.add_episode(make_frames(1), task="new task", meta={"seed": 1}) == 1
    assert LeRobotV3Dataset(root).read_episode(1)["task_index"].tolist() == [1] * T


def test_killed_process_mid_episode_leaves_a_readable_dataset(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, episodes=1)
    script = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_lerobot import FEATURES, make_frames
        from guidedvla.data.lerobot import writer as lerobot_writer
        writer = lerobot_writer.LeRobotV3Writer.open_or_create({str(root)!r}, fps=10, features=FEATURES)
        real_encode, calls = lerobot_writer._encode_video, []
        def encode_then_die(path, frames, fps):
            real_encode(path, frames, fps)
            calls.append(path)
            if len(calls) == 2:
                os._exit(9)  # killed with the data file and one video in place, the second one still a temp
        lerobot_writer._encode_video = encode_then_die
        writer.add_episode(make_frames(1), task="task 1", meta={{"seed": 1}})
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 9, result.stderr
    assert len(list(root.rglob(".file-001.mp4.tmp-*"))) == 1  # the second camera's video, cut off
    dataset = LeRobotV3Dataset(root)
    assert dataset.num_episodes == 1 and dataset.num_frames == T
    writer = LeRobotV3Writer.open_or_create(root, fps=10, features=FEATURES)
    assert not writer.has_episode(seed=1)
    assert (
        not list(root.rglob("*.tmp*"))
        and not (root / "videos" / FRONT / "chunk-000" / "file-001.mp4").exists()
    )


# ------------------------------------------------------------------------------------------- bad input


def test_missing_info_json_names_the_file(tmp_path):
    with pytest.raises(UserError, match="meta/info.json does not exist"):
        LeRobotV3Dataset(tmp_path)


def test_wrong_codebase_version_is_refused(tmp_path):
    root = tmp_path / "old"
    shutil.copytree(SAMPLE / "meta", root / "meta")
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(UserError, match="codebase_version 'v2.1'"):
        LeRobotV3Dataset(root)


def test_episode_out_of_range_and_missing_feature(sample):
    with pytest.raises(UserError, match="episode_index=2 is out of range"):
        sample.read_episode(2)
    with pytest.raises(UserError, match="no feature 'observation.object_mask.wrist'"):
        sample.read_episode(0, ["observation.object_mask.wrist"])


def test_writer_refuses_mismatched_frames_and_settings(tmp_path):
    write_dataset(tmp_path / "ds", episodes=1)
    writer = LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=10, features=FEATURES)
    frames = make_frames(0)
    del frames["action"]
    with pytest.raises(UserError, match=r"missing \['action'\]"):
        writer.add_episode(frames, task="t", meta={})
    with pytest.raises(UserError, match="other features or fps"):
        LeRobotV3Writer.open_or_create(tmp_path / "ds", fps=20, features=FEATURES)
    with pytest.raises(UserError, match="clash"):
        writer.add_episode(make_frames(0), task="t", meta={"length": 3})


def truncate(path: Path) -> None:
    """Keep the first half of the file's bytes, as a copy or a download cut off midway leaves it."""
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def edit_info(root: Path, edit) -> None:
    info = json.loads((root / "meta" / "info.json").read_text())
    edit(info)
    (root / "meta" / "info.json").write_text(json.dumps(info))


def _shape(key: str, shape: list[int]):
    return lambda info: info["features"][key].update(shape=shape)


DATA_0, DATA_1 = "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet"
FRONT_0 = f"videos/{FRONT}/chunk-000/file-000.mp4"
EPISODES_META = "meta/episodes/chunk-000/file-000.parquet"
CORRUPTIONS = {
    # name: (damage done to the dataset root, a read of the damaged dataset, the file its error must name)
    "truncated data parquet": (
        lambda r: truncate(r / DATA_1),
        lambda r: LeRobotV3Dataset(r).read_episode(1),
        DATA_1,
    ),
    "missing data parquet": (
        lambda r: (r / DATA_1).unlink(),
        lambda r: LeRobotV3Dataset(r).read_episode(1),
        DATA_1,
    ),
    "truncated mp4": (
        lambda r: truncate(r / FRONT_0),
        lambda r: LeRobotV3Dataset(r).read_video(0, FRONT),
        FRONT_0,
    ),
    "garbage mp4": (
        lambda r: (r / FRONT_0).write_bytes(b"\0" * 4096),
        lambda r: LeRobotV3Dataset(r).read_video(0, FRONT),
        FRONT_0,
    ),
    "missing mp4": (
        lambda r: (r / FRONT_0).unlink(),
        lambda r: LeRobotV3Dataset(r).read_video(0, FRONT),
        FRONT_0,
    ),
    "state shape changed in info.json": (
        lambda r: edit_info(r, _shape("observation.state", [5])),
        lambda r: LeRobotV3Dataset(r).read_episode(0, ["observation.state"]),
        "info.json",
    ),
    "depth image shape changed in info.json": (
        lambda r: edit_info(r, _shape("observation.depth", [16, 16, 1])),
        lambda r: LeRobotV3Dataset(r).read_episode(0, ["observation.depth"]),
        "info.json",
    ),
    "camera shape changed in info.json": (
        lambda r: edit_info(r, _shape(FRONT, [16, 16, 3])),
        lambda r: LeRobotV3Dataset(r).read_video(0, FRONT),
        "info.json",
    ),
    "a feature info.json lists but the data lacks": (
        lambda r: edit_info(r, lambda i: i["features"].update(extra={"dtype": "float32", "shape": [2]})),
        lambda r: LeRobotV3Dataset(r).read_episode(0),
        DATA_0,
    ),
    "info.json without features": (
        lambda r: edit_info(r, lambda i: i.pop("features")),
        LeRobotV3Dataset,
        "info.json",
    ),
    "truncated episodes metadata": (lambda r: truncate(r / EPISODES_META), LeRobotV3Dataset, EPISODES_META),
    "truncated tasks parquet": (
        lambda r: truncate(r / "meta/tasks.parquet"),
        LeRobotV3Dataset,
        "tasks.parquet",
    ),
    "missing tasks parquet": (
        lambda r: (r / "meta/tasks.parquet").unlink(),
        LeRobotV3Dataset,
        "tasks.parquet",
    ),
    "truncated stats.json": (lambda r: truncate(r / "meta/stats.json"), LeRobotV3Dataset, "stats.json"),
    "missing meta/episodes": (
        lambda r: shutil.rmtree(r / "meta/episodes"),
        LeRobotV3Dataset,
        "meta/episodes",
    ),
}


@pytest.mark.parametrize("case", CORRUPTIONS)
def test_a_damaged_dataset_is_one_sentence_naming_the_file_not_a_library_traceback(tmp_path, case):
    damage, read, file_named = CORRUPTIONS[case]
    root = tmp_path / "ds"
    write_dataset(root, episodes=2)
    damage(root)
    with pytest.raises(UserError) as caught:
        read(root)
    message = str(caught.value)
    assert file_named in message and "\n" not in message, message


def test_a_camera_stored_as_images_reads_through_read_video(tmp_path):
    """lerobot's `image` dtype keeps a camera's PNGs in the data parquet, with no videos/ columns to look up."""
    root = tmp_path / "ds"
    write_dataset(root, episodes=1)
    front = make_frames(0)[FRONT]
    cells = []
    for i, rgb in enumerate(front):
        buffer = io.BytesIO()
        Image.fromarray(rgb).save(buffer, format="PNG")
        cells.append({"bytes": buffer.getvalue(), "path": f"frame-{i:06d}.png"})
    table = pq.read_table(root / DATA_0)
    pq.write_table(table.append_column("observation.images.side", pa.array(cells)), root / DATA_0)
    side = {"dtype": "image", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]}
    edit_info(root, lambda info: info["features"].update({"observation.images.side": side}))
    dataset = LeRobotV3Dataset(root)
    assert "observation.images.side" in dataset.camera_keys
    np.testing.assert_array_equal(dataset.read_video(0, "observation.images.side"), front)
