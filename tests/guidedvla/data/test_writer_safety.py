"""Appending to a dataset never destroys what is there: `guidedvla collect` and the LeRobot writer refuse, in one
sentence and touching nothing, a dataset whose metadata disagrees with itself or with its files."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from guidedvla.cli import main
from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV3Writer
from guidedvla.data.lerobot import writer as lerobot_writer
from guidedvla.errors import UserError
from guidedvla.sim.collect import dataset_features, write_suite_meta
from guidedvla.sim.env import FPS

TASK = "button-press-topdown"
LENGTH = 3


def suite_dataset(root: Path, episodes: int) -> Path:
    """A dataset with the suite's own feature table (so `guidedvla collect` would append to it), written by
    the project's writer: `episodes` short episodes of random frames, seeds 0.., as the collector tags them."""
    features = dataset_features()
    with LeRobotV3Writer.open_or_create(root, fps=FPS, features=features) as writer:
        write_suite_meta(root)
        for seed in range(episodes):
            rng = np.random.default_rng(seed)
            frames = {}
            for key, feature in features.items():
                shape = [] if feature["shape"] == [1] else feature["shape"]
                high = 255 if feature["dtype"] in ("video", "uint8") else 2
                frames[key] = rng.integers(0, high, size=(LENGTH, *shape)).astype(
                    np.uint8 if feature["dtype"] == "video" else feature["dtype"]
                )
            writer.add_episode(
                frames,
                task="press the button",
                meta={"task_name": TASK, "seed": seed, "perturbation": "none"},
            )
    return root


def snapshot(root: Path) -> dict[str, str]:
    """Every file under `root` by relative path, with the sha256 of its bytes."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return suite_dataset(tmp_path_factory.mktemp("suite") / "ds", episodes=4)


@pytest.fixture
def dataset(source, tmp_path) -> Path:
    """A fresh copy of the 4-episode dataset, for a test to damage."""
    return Path(shutil.copytree(source, tmp_path / "ds"))


def keep_first_rows(root: Path, n: int) -> None:
    """Metadata that lost every episode after the first n, consistently: meta/episodes and info.json agree."""
    episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    pq.write_table(pq.read_table(episodes_file).slice(0, n), episodes_file)
    info = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps({**info, "total_episodes": n}))


def test_collect_refuses_dataset_without_episode_meta_and_touches_nothing(dataset, capsys):
    before = snapshot(dataset)
    shutil.rmtree(dataset / "meta" / "episodes")
    remaining = snapshot(dataset)
    args = ["collect", "--tasks", TASK, "--episodes", "1", "--out", str(dataset), "--workers", "1"]
    assert main([*args, "--max-steps", "5"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and len(error.splitlines()) == 1
    assert "says the dataset holds 4 episodes" in error and "meta/episodes" in error
    assert snapshot(dataset) == remaining
    episode_files = [k for k in before if k.startswith(("data/", "videos/"))]
    assert len(episode_files) == 4 * 3 and all(remaining[k] == before[k] for k in episode_files)


def test_writer_refuses_fewer_episode_rows_than_info_json_counts(tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot_writer, "EPISODES_PER_META_FILE", 2)
    root = suite_dataset(tmp_path / "ds", episodes=3)
    (root / "meta" / "episodes" / "chunk-000" / "file-001.parquet").unlink()  # rows of episode 2 lost
    before = snapshot(root)
    with pytest.raises(UserError, match="holds 3 episodes but .*meta/episodes lists 2"):
        LeRobotV3Writer.open_or_create(root, fps=FPS, features=dataset_features())
    with pytest.raises(UserError, match="holds 3 episodes"):
        LeRobotV3Dataset(root)
    assert snapshot(root) == before


def test_writer_refuses_episode_files_that_metadata_does_not_list_and_touches_nothing(dataset):
    keep_first_rows(dataset, 2)  # episodes 2 and 3 still on disk; 2 could be a crash's leftover, 3 cannot
    before = snapshot(dataset)
    with pytest.raises(
        UserError, match=r"holds 3 episode files that .* does not list \(e\.g\. data/chunk-000/"
    ):
        LeRobotV3Writer.open_or_create(dataset, fps=FPS, features=dataset_features())
    assert snapshot(dataset) == before


def test_writer_refuses_a_listed_episode_file_that_is_gone(dataset):
    (dataset / "videos" / "observation.images.wrist" / "chunk-000" / "file-001.mp4").unlink()
    before = snapshot(dataset)
    with pytest.raises(UserError, match="wrist/chunk-000/file-001.mp4 is missing although"):
        LeRobotV3Writer.open_or_create(dataset, fps=FPS, features=dataset_features())
    assert snapshot(dataset) == before


def test_writer_refuses_a_dataset_whose_tasks_file_is_gone(dataset):
    (dataset / "meta" / "tasks.parquet").unlink()
    before = snapshot(dataset)
    with pytest.raises(UserError, match="tasks file .*tasks.parquet is missing"):
        LeRobotV3Writer.open_or_create(dataset, fps=FPS, features=dataset_features())
    assert snapshot(dataset) == before


def test_writer_still_resumes_after_a_crash_between_commit_and_info_rewrite(dataset):
    """A committed episode whose info.json rewrite a crash cut off is one row more than total_episodes: kept."""
    info = json.loads((dataset / "meta" / "info.json").read_text())
    (dataset / "meta" / "info.json").write_text(json.dumps({**info, "total_episodes": 3}))
    assert LeRobotV3Dataset(dataset).num_episodes == 4
    writer = LeRobotV3Writer.open_or_create(dataset, fps=FPS, features=dataset_features())
    assert writer.num_episodes == 4 and writer.has_episode(seed=3)
    assert json.loads((dataset / "meta" / "info.json").read_text())["total_episodes"] == 4
