"""Expert data collection throughput: frames/s and episodes/min with 1 vs 2 worker processes, 2 cameras,
RGB + depth + segmentation at 112x112, written as LeRobot v3 (video encode included); then where one
episode's time goes. Runs are interleaved (1, 2, 1, 2, ...) so load from other processes hits both alike;
medians are printed with the 2-vs-1 ratio.

    .venv/bin/python benchmarks/bench_collect.py [--repeats 3] [--episodes 2]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from guidedvla.sim.collect import collect, dataset_features
from guidedvla.sim.env import FPS, SuiteEnv
from guidedvla.sim.expert import BranchTracer, make_expert, run_expert
from guidedvla.sim.tasks import resolve_tasks

TASKS = "pick-place,button-press-topdown"


def _cpu_s() -> float:
    """CPU seconds of this process plus its reaped children (the pool's workers, once joined)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def one_run(workers: int, episodes: int) -> tuple[float, float, int, int]:
    out = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    try:
        t0, c0 = time.perf_counter(), _cpu_s()
        report = collect(resolve_tasks(tasks=TASKS), episodes, out / "ds", workers=workers, progress=False)
        return time.perf_counter() - t0, _cpu_s() - c0, report.frames, report.written
    finally:
        shutil.rmtree(out, ignore_errors=True)


def breakdown() -> dict[str, float]:
    """ms per step of each stage of one pick-place episode, measured inline."""
    parts = {
        "expert (traced)": 0.0,
        "physics": 0.0,
        "rgb x2": 0.0,
        "depth": 0.0,
        "segmentation x2 + masks": 0.0,
    }
    with SuiteEnv("pick-place") as env:
        env.reset(0)
        tracer = BranchTracer(make_expert(env.task))
        r, opt, cams = env.renderer, env._scene_option, {"front": env.front, "wrist": env._wrist}
        steps = 0
        for _ in range(env.task.max_steps):
            t0 = time.perf_counter()
            action, _ = tracer.act(env.expert_obs())
            t1 = time.perf_counter()
            _, success = env.step(action, observe=False)
            t2 = time.perf_counter()
            for cam in cams.values():
                r.update_scene(env.data, camera=cam, scene_option=opt)
                r.render()
            t3 = time.perf_counter()
            r.enable_depth_rendering()
            r.update_scene(env.data, camera=env.front, scene_option=opt)
            r.render()
            r.disable_depth_rendering()
            t4 = time.perf_counter()
            r.enable_segmentation_rendering()
            for cam in cams.values():
                r.update_scene(env.data, camera=cam, scene_option=opt)
                seg = r.render()
                for lut in env._role_luts.values():
                    lut[np.where(seg[..., 1] == 5, seg[..., 0], -1)]
            r.disable_segmentation_rendering()
            t5 = time.perf_counter()
            for name, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                parts[name] += dt
            steps += 1
            if success:
                break
        episode = run_expert(env, 0)
    from guidedvla.data.lerobot import LeRobotV3Writer

    out = Path(tempfile.mkdtemp(prefix="bench_write_"))
    try:
        writer = LeRobotV3Writer.open_or_create(out, fps=FPS, features=dataset_features())
        t0 = time.perf_counter()
        writer.add_episode(episode.frames, task=episode.instruction, meta=episode.meta())
        parts["write (video + parquet)"] = (time.perf_counter() - t0) * steps / episode.length
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {k: 1000 * v / steps for k, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task per run (2 tasks)")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    runs: dict[int, list[tuple[float, float, int, int]]] = {1: [], 2: []}
    for _ in range(args.repeats):
        for workers in (1, 2):
            runs[workers].append(one_run(workers, args.episodes))
    print(
        f"collect {TASKS}, {args.episodes} episodes each, 112x112, 2 cameras, RGB+depth+seg, LeRobot v3 files"
    )
    print(
        f"{'workers':>8} {'wall s':>8} {'frames/s':>9} {'episodes/min':>13} {'CPU ms/frame':>13}"
        f"   (median of {args.repeats})"
    )
    medians = {}
    for workers, results in runs.items():
        fps = statistics.median(f / w for w, _, f, _ in results)
        epm = statistics.median(60 * e / w for w, _, _, e in results)
        wall = statistics.median(w for w, _, _, _ in results)
        cpu = statistics.median(1000 * c / f for _, c, f, _ in results)
        medians[workers] = fps
        print(f"{workers:>8} {wall:>8.1f} {fps:>9.1f} {epm:>13.1f} {cpu:>13.1f}")
    print(f"2 workers / 1 worker frames/s: {medians[2] / medians[1]:.2f}x (includes spawning the 2 workers)")
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    print("where one pick-place episode's time goes (ms per step, 1 process):")
    parts = breakdown()
    total = sum(parts.values())
    for name, ms in parts.items():
        print(f"  {name:<28} {ms:6.2f}  {100 * ms / total:5.1f}%")


if __name__ == "__main__":
    main()
