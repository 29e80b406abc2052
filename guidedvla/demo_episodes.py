"""Copy a few episodes of a suite dataset into a small dataset to ship (one per task by default).

python -m guidedvla.demo_episodes SRC DEST [--per-task 1]
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from guidedvla.data.lerobot import LeRobotV3Dataset, LeRobotV3Writer, read_episode_rows

_SKIP = {"episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index", "task"}


def copy_episodes(src: str | Path, dest: str | Path, per_task: int = 1) -> list[int]:
    """Episodes of `src` (the first `per_task` successful ones of each task) written to a fresh `dest`."""
    source = LeRobotV3Dataset(src)
    rows = read_episode_rows(Path(src), with_stats=False)
    chosen, count = [], {}
    for row in rows:
        task = row["tasks"][0]
        ok = bool(row.get("success", True))
        key = row.get("task_name", task)
        if ok and count.get(key, 0) < per_task:
            chosen.append(int(row["episode_index"]))
            count[key] = count.get(key, 0) + 1
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    features = {
        k: v
        for k, v in source.features.items()
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    writer = LeRobotV3Writer.open_or_create(dest, fps=int(source.fps), features=features)
    for e in chosen:
        frames = source.read_episode(e, [k for k, f in features.items() if f["dtype"] != "video"])
        frames = dict(frames)
        for camera in source.camera_keys:
            frames[camera] = source.read_video(e, camera)
        meta = {
            k: v for k, v in rows[e].items() if k not in _SKIP and "/" not in k and not k.startswith("stats")
        }
        writer.add_episode(frames, source.task(e), meta)
    writer.close()
    suite = Path(src) / "meta" / "suite.json"  # the suite's skill vocabulary
    if suite.exists():
        shutil.copy(suite, dest / "meta" / "suite.json")
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src")
    parser.add_argument("dest")
    parser.add_argument("--per-task", type=int, default=1)
    args = parser.parse_args()
    chosen = copy_episodes(args.src, args.dest, args.per_task)
    print(f"copied episodes {chosen} to {args.dest}")


if __name__ == "__main__":
    main()
