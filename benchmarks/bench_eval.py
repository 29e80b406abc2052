"""Closed-loop evaluation throughput with the tiny pi0 at random weights: env steps per second for each env
worker count (a chunk replanned every 2 steps) and path, and where the time goes. Paths:
  full     the loop before issue 16: every running episode in one lockstep batch, the full prefix
           (`Pi0Model.compact_prefix = False`; it does stop the LM's last layer at its K/V, bitwise as before and
           ~1.09x on its own);
  compact  the prefix tokens no row attends (the empty third camera slot, the language pad) left out;
  overlap  compact, with evaluate's two worker groups taking turns, one executing its chunk while the other's
           policy call runs (`evaluate(overlap=True)`, off by default).
Runs are interleaved so load from other processes hits every setting alike; medians are printed with the ratio
of each path to full in env steps/s, policy vs env seconds, and the ratio to the first worker count. A
policy-only line times `sample_actions` alone on an eval-like batch (8 rows of the 4 tasks' instructions, the
third camera slot masked), full and compact interleaved: the same comparison without the env's noise.

    .venv/bin/python benchmarks/bench_eval.py [--repeats 3] [--threads 1] [--workers 8] [--paths full,compact,overlap]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from guidedvla.config import preset
from guidedvla.data.annotate import Normalizer
from guidedvla.model.pi0 import Pi0Model
from guidedvla.observation import Observation
from guidedvla.processor import Processor
from guidedvla.rollout import evaluate
from guidedvla.sim.tasks import TASKS
from guidedvla.tokenizer import WordTokenizer

TASKS_USED = ["pick-place", "button-press-topdown", "drawer-open", "push"]  # x 2 episodes: 8 workers all busy
# path name -> (Pi0Model.compact_prefix, evaluate's overlap); "full" is the loop before issue 16
PATHS = {"full": (False, False), "compact": (True, False), "overlap": (True, True)}


def policy_only(model: Pi0Model, processor: Processor, paths: list[str], repeats: int) -> dict[str, float]:
    """Median seconds of one sample_actions call per path on an eval-like batch of 8, paths interleaved."""
    cfg = model.config
    tokens, token_masks = processor.tokenize([TASKS[t].instructions[0] for t in TASKS_USED for _ in range(2)])
    B, s = tokens.shape[0], cfg.vision.image_size
    masks = torch.ones(B, cfg.num_cameras, dtype=torch.bool)
    masks[:, 2] = False  # the suite renders two cameras (front, wrist)
    gen = torch.Generator().manual_seed(0)
    obs = Observation(
        images=torch.rand(B, cfg.num_cameras, 3, s, s, generator=gen) * 2 - 1,
        image_masks=masks,
        tokens=tokens,
        token_masks=token_masks,
        state=torch.randn(B, cfg.action_dim, generator=gen),
    )
    noise = torch.randn(B, cfg.action_horizon, cfg.action_dim, generator=gen)
    times: dict[str, list[float]] = {p: [] for p in paths}
    for _ in range(repeats):
        for path in paths:
            model.compact_prefix = PATHS[path][0]
            t0 = time.perf_counter()
            model.sample_actions(obs, noise=noise)
            times[path].append(time.perf_counter() - t0)
    return {p: statistics.median(t) for p, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads in the parent (default 1)")
    parser.add_argument("--steps", type=int, default=120, help="episode horizon (the suite's are 200 to 300)")
    parser.add_argument(
        "--workers", default="8", help="comma-separated worker counts; the first is the base (e.g. 1,2,8)"
    )
    parser.add_argument(
        "--paths", default="full,compact,overlap", help="comma-separated of full, compact, overlap"
    )
    parser.add_argument("--replan-every", type=int, default=2)
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    paths = args.paths.split(",")
    unknown = [p for p in paths if p not in PATHS]
    if unknown:
        parser.error(f"--paths: unknown {unknown}; choose from {list(PATHS)}")
    torch.set_num_threads(args.threads)
    model = Pi0Model(preset("tiny")).eval()
    tokenizer = WordTokenizer.from_texts([x for t in TASKS.values() for x in t.instructions])
    unit = Normalizer(np.zeros(4, np.float32), np.full(4, 0.3, np.float32))
    processor = Processor(tokenizer, unit, unit, max_token_len=model.config.max_token_len)
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    alone = policy_only(model, processor, [p for p in paths if p != "overlap"], 5 * args.repeats)
    print(
        "policy only, sample_actions at batch 8: "
        + ", ".join(f"{p} {1000 * t:.0f} ms" for p, t in alone.items())
        + (f" ({alone['full'] / alone['compact']:.2f}x)" if {"full", "compact"} <= set(paths) else "")
    )
    runs: dict[tuple[int, str], list[dict]] = {(w, p): [] for w in counts for p in paths}
    for _ in range(args.repeats):
        for workers in counts:
            for path in paths:
                model.compact_prefix, overlap = PATHS[path]
                result = evaluate(
                    model,
                    processor,
                    TASKS_USED,
                    episodes=2,
                    workers=workers,
                    replan_every=args.replan_every,
                    max_steps=args.steps,
                    progress=False,
                    overlap=overlap,
                )
                runs[workers, path].append(result.timing)
    print(
        f"eval tiny pi0 (random weights, {args.threads} torch thread), {TASKS_USED} x 2 episodes x {args.steps} "
        f"steps, replan every {args.replan_every}, medians of {args.repeats}"
    )
    print(
        f"{'workers':>8} {'path':>8} {'steps/s':>8} {'wall s':>7} {'policy s':>9} {'env wait s':>11} "
        f"{'policy/env':>11} {'env step s':>11}"
    )
    med = {}
    for (workers, path), timings in runs.items():
        row = {k: statistics.median(t[k] for t in timings) for k in timings[0]}
        med[workers, path] = row
        print(
            f"{workers:>8} {path:>8} {row['steps_per_s']:>8.1f} {row['wall_s']:>7.1f} {row['policy_s']:>9.2f} "
            f"{row['env_wait_s']:>11.2f} {row['policy_s'] / row['env_wait_s']:>11.2f} {row['env_step_s']:>11.2f}"
        )
    if "full" in paths:
        for workers in counts:
            full = med[workers, "full"]
            for path in [p for p in paths if p != "full"]:
                row = med[workers, path]
                print(
                    f"{workers} workers, {path} / full: env steps/s {row['steps_per_s'] / full['steps_per_s']:.2f}x, "
                    f"policy time {full['policy_s'] / row['policy_s']:.2f}x faster"
                )
    base = counts[0]
    for workers in counts[1:]:
        for path in paths:
            ratio = med[workers, path]["steps_per_s"] / med[base, path]["steps_per_s"]
            print(f"{path}: {workers} workers / {base} steps/s: {ratio:.2f}x")
    top = counts[-1]
    for path in paths:
        row = med[top, path]
        calls = row["policy_calls"]
        print(
            f"{path}, per policy call ({top} workers, batch up to {top}): policy "
            f"{1000 * row['policy_s'] / calls:.0f} ms, processor {1000 * row['processor_s'] / calls:.1f} ms, "
            f"env round trip {1000 * row['env_wait_s'] / calls:.0f} ms "
            f"(of which reset {1000 * row['env_reset_s'] / calls:.0f} ms); in the workers: building envs "
            f"{row['env_build_s']:.2f} s, stepping + rendering {row['env_step_s']:.2f} s; worker start-up "
            f"{row['startup_s']:.1f} s (not in steps/s)"
        )


if __name__ == "__main__":
    main()
