"""What `--ray` costs on top of the extraction itself: a local Ray cluster's start-up, the actors' start-up (a
fresh process each: import torch and the project, load the checkpoint, open the dataset) and the per-episode
time, beside the same episodes extracted in this process, in one run.

The MINI model of tests/e2e/builders on a synthetic dataset (12 frames per episode), 1 torch thread everywhere
(the machine is shared). Ray runs go into fresh sessions, so every episode is computed; the local runs too. The
local and Ray runs alternate `--repeats` times; medians are printed with their ratio.

    .venv/bin/python benchmarks/bench_ray_extract.py [--episodes 6] [--repeats 3] [--steps first|all]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", choices=("first", "all"), default="all")
    args = parser.parse_args()
    torch.set_num_threads(1)

    import ray

    from probes.distributed import extract_on_ray
    from probes.extract import ExtractSpec, extract_episode, load_model, open_frames
    from sessions import Session
    from tests.e2e import builders

    root = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    ckpt, _ = builders.checkpoints(root / "ckpt")
    data = builders.synthetic_dataset(root / "data", episodes=args.episodes)
    spec = ExtractSpec(steps=args.steps)
    started = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - started
    model = load_model(None, ckpt)
    frames = open_frames(data, model)
    runs = iter(range(10**6))
    times: dict[str, list[float]] = {"local": [], "ray 1 worker": [], "ray 2 workers": []}
    first: dict[str, list[float]] = {"ray 1 worker": [], "ray 2 workers": []}

    def local() -> None:
        session = Session.open(root / f"s{next(runs)}", create=True)
        for e in range(args.episodes):
            extract_episode(model, frames, e, session, spec)

    def on_ray(workers: int, name: str):
        def run() -> None:
            session = Session.open(root / f"s{next(runs)}", create=True)
            t0 = time.perf_counter()

            def progress(done: int, total: int, detail: str) -> None:
                if done == 0:  # the actors have started (model loaded, dataset opened)
                    first[name].append(time.perf_counter() - t0)

            extract_on_ray("local", model, frames, session, spec, workers=workers, on_progress=progress)

        return run

    fns = {
        "local": local,
        "ray 1 worker": on_ray(1, "ray 1 worker"),
        "ray 2 workers": on_ray(2, "ray 2 workers"),
    }
    local()  # warm-up: this process's first forward passes
    for _ in range(args.repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    ray.shutdown()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.episodes} episodes x 12 frames, steps={args.steps}, medians of {args.repeats}")
    print(f"ray.init (local, 2 CPUs): {init_s:.1f} s (once)")
    for name, t in med.items():
        line = f"{name:14s} {t:6.2f} s  ({t / args.episodes:.2f} s/episode, {t / med['local']:.2f}x local)"
        if name in first:
            start = statistics.median(first[name])
            line += f"; actor start-up {start:.2f} s, the rest {(t - start) / args.episodes:.2f} s/episode"
        print(line)


if __name__ == "__main__":
    main()
