"""Expert data collection into a LeRobot v3 dataset: parallel, deterministic by seed, resumable.

Episode j of a task uses seed `seed + j` and condition `conditions[j % len(conditions)]`. The dataset holds,
per task, the first `episodes` seeds whose expert succeeds, in seed order: failed expert episodes are dropped
and counted, and later seeds take their place. Workers (spawned processes, each with its own EGL context)
simulate and render; the parent alone writes, one atomic commit per episode (`LeRobotV3Writer`), so an
interrupted collection leaves only whole episodes and a rerun skips every (task, seed, condition) committed.
"""

from __future__ import annotations

import atexit
import dataclasses
import multiprocessing
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from guidedvla.atomic import atomic_write_json
from guidedvla.sim.env import CAMERAS, FPS, IMAGE_SIZE, STATE_DIM, SuiteEnv
from guidedvla.sim.expert import Episode, run_expert
from guidedvla.sim.perturb import KNOBS, NONE, Perturbation
from guidedvla.sim.tasks import SKILLS, TaskSpec

MAX_ATTEMPTS_FACTOR = 3  # give up on a task after 3x the wanted number of seeds (plus a few)


def dataset_features(size: int = IMAGE_SIZE) -> dict[str, dict]:
    """The feature table of a suite dataset (what `LeRobotV3Writer.open_or_create` takes)."""
    features: dict[str, dict] = {}
    for cam in CAMERAS:
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [size, size, 3],
            "names": ["height", "width", "channels"],
        }
    features["observation.depth"] = {"dtype": "float32", "shape": [size, size], "names": ["height", "width"]}
    for cam in CAMERAS:
        features[f"observation.object_mask.{cam}"] = {
            "dtype": "uint8",
            "shape": [size, size],
            "names": ["height", "width"],
        }
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [STATE_DIM],
        "names": ["x", "y", "z", "grip"],
    }
    features["action"] = {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]}
    features["observation.skill_id"] = {"dtype": "int64", "shape": [1], "names": None}
    features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    return features


def write_suite_meta(root: Path) -> None:
    """`meta/suite.json`: the skill vocabulary (ids index it), cameras and knobs, for readers of the dataset."""
    atomic_write_json(
        root / "meta" / "suite.json", {"skills": list(SKILLS), "cameras": list(CAMERAS), "knobs": list(KNOBS)}
    )


@dataclasses.dataclass(frozen=True)
class Job:
    task: str
    seed: int
    condition: str
    max_steps: int | None = None


@dataclasses.dataclass
class CollectReport:
    """What one `collect` call did."""

    written: int = 0
    skipped: int = 0  # already in the dataset (resume)
    failed: int = 0  # expert did not succeed: dropped
    frames: int = 0
    short: dict[str, int] = dataclasses.field(default_factory=dict)  # task -> episodes missing after the cap


# --- worker side ---

_worker_env: SuiteEnv | None = None


def _run_job(job: Job) -> Episode:
    """In a worker: keep one env (rebuilt only when the task or the model's clutter changes), run one episode."""
    global _worker_env
    condition = Perturbation.parse(job.condition)
    if _worker_env is not None and _worker_env.serves(job.task, condition):
        _worker_env.set_perturbation(condition)
    else:
        if _worker_env is not None:
            _worker_env.close()
        _worker_env = SuiteEnv(job.task, condition)
        # close the renderer before EGL's own exit hook (registered with the first context) terminates the display
        atexit.unregister(_close_worker_env)
        atexit.register(_close_worker_env)
    return run_expert(_worker_env, job.seed, max_steps=job.max_steps)


def _close_worker_env() -> None:
    global _worker_env
    if _worker_env is not None:
        _worker_env.close()
        _worker_env = None


# --- parent side ---


def _rounds(tasks, episodes, seed, conditions, max_steps, done, tried) -> list[Job]:
    """The next seeds to try per task: as many as are still missing, skipping seeds committed or tried."""
    jobs = []
    for task in tasks:
        have = sum(1 for (t, _s, _c) in done if t == task.name)
        need = episodes - have
        j = 0
        cap = episodes * MAX_ATTEMPTS_FACTOR + 5
        while need > 0 and j < cap:
            cond = conditions[j % len(conditions)].name
            key = (task.name, seed + j, cond)
            if key not in done and key not in tried:
                jobs.append(Job(task.name, seed + j, cond, max_steps))
                need -= 1
            j += 1
    return jobs


def collect(
    tasks: Sequence[TaskSpec],
    episodes: int,
    out: str | Path,
    *,
    conditions: Sequence[Perturbation] = (NONE,),
    seed: int = 0,
    workers: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
) -> CollectReport:
    """Collect `episodes` successful expert episodes per task into the LeRobot v3 dataset at `out`."""
    from guidedvla.data.lerobot import LeRobotV3Writer

    conditions = list(conditions) or [NONE]
    root = Path(out)
    report = CollectReport()
    with LeRobotV3Writer.open_or_create(
        root, fps=FPS, features=dataset_features(), robot_type="sawyer"
    ) as writer:
        write_suite_meta(root)
        done = {(m["task_name"], int(m["seed"]), m["perturbation"]) for m in writer.episode_meta()}
        wanted = {(t.name, seed + j) for t in tasks for j in range(episodes * MAX_ATTEMPTS_FACTOR + 5)}
        report.skipped = sum(1 for (t, s, _c) in done if (t, s) in wanted)
        tried: set[tuple[str, int, str]] = set()
        bar = tqdm(total=episodes * len(tasks), initial=report.skipped, disable=not progress, unit="ep")
        pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None
        try:
            while jobs := _rounds(tasks, episodes, seed, conditions, max_steps, done, tried):
                tried |= {(j.task, j.seed, j.condition) for j in jobs}
                results = pool.imap(_run_job, jobs) if pool else map(_run_job, jobs)
                for episode in results:  # in job order: the dataset's order is the seeds' order
                    if not episode.success:
                        report.failed += 1
                        bar.set_postfix(dropped=report.failed)
                        continue
                    writer.add_episode(episode.frames, task=episode.instruction, meta=episode.meta())
                    done.add((episode.task, episode.seed, episode.perturbation))
                    report.written += 1
                    report.frames += episode.length
                    bar.update(1)
        except BaseException:
            if pool is not None:
                pool.terminate()
            raise
        finally:
            bar.close()
            if pool is not None:
                pool.close()
                pool.join()
            else:
                _close_worker_env()
    for task in tasks:
        have = sum(1 for (t, _s, _c) in done if t == task.name)
        if have < episodes:
            report.short[task.name] = episodes - have
    return report
