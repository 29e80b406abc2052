"""Closed-loop evaluation throughput with the tiny pi0 at random weights: env steps per second with 1, 2 and 8
env workers (the policy batched in the parent over every running episode, a chunk replanned every 2 steps),
and where the time goes. Runs are interleaved so load from other processes hits every setting alike; medians are
printed with the ratio to 1 worker.

    .venv/bin/python benchmarks/bench_eval.py [--repeats 3] [--threads 1] [--workers 1,2,8]
"""

from __future__ import annotations

import argparse
import os
import statistics

import numpy as np
import torch

from guidedvla.config import preset
from guidedvla.data.annotate import Normalizer
from guidedvla.model.pi0 import Pi0Model
from guidedvla.processor import Processor
from guidedvla.rollout import evaluate
from guidedvla.sim.tasks import TASKS
from guidedvla.tokenizer import WordTokenizer

TASKS_USED = ["pick-place", "button-press-topdown", "drawer-open", "push"]  # x 2 episodes: 8 workers all busy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads in the parent (default 1)")
    parser.add_argument("--steps", type=int, default=120, help="episode horizon (the suite's are 200 to 300)")
    parser.add_argument(
        "--workers", default="1,2,8", help="comma-separated worker counts; the first is the base"
    )
    parser.add_argument("--replan-every", type=int, default=2)
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    torch.set_num_threads(args.threads)
    model = Pi0Model(preset("tiny")).eval()
    tokenizer = WordTokenizer.from_texts([x for t in TASKS.values() for x in t.instructions])
    unit = Normalizer(np.zeros(4, np.float32), np.full(4, 0.3, np.float32))
    processor = Processor(tokenizer, unit, unit, max_token_len=model.config.max_token_len)
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    runs: dict[int, list[dict]] = {w: [] for w in counts}
    for _ in range(args.repeats):
        for workers in counts:
            result = evaluate(
                model,
                processor,
                TASKS_USED,
                episodes=2,
                workers=workers,
                replan_every=args.replan_every,
                max_steps=args.steps,
                progress=False,
            )
            runs[workers].append(result.timing)
    print(
        f"eval tiny pi0 (random weights, {args.threads} torch thread), {TASKS_USED} x 2 episodes x {args.steps} "
        f"steps, replan every {args.replan_every}"
    )
    print(
        f"{'workers':>8} {'steps/s':>8} {'wall s':>7} {'policy s':>9} {'env wait s':>11} {'env step s':>11}"
    )
    med = {}
    for workers, timings in runs.items():
        row = {k: statistics.median(t[k] for t in timings) for k in timings[0]}
        med[workers] = row
        print(
            f"{workers:>8} {row['steps_per_s']:>8.1f} {row['wall_s']:>7.1f} {row['policy_s']:>9.2f} "
            f"{row['env_wait_s']:>11.2f} {row['env_step_s']:>11.2f}"
        )
    base = counts[0]
    for workers in counts[1:]:
        ratio = med[workers]["steps_per_s"] / med[base]["steps_per_s"]
        print(f"{workers} workers / {base} steps/s: {ratio:.2f}x")
    top = counts[-1]
    row = med[top]
    calls = row["policy_calls"]
    print(
        f"per policy call ({top} workers, batch up to {top}): policy {1000 * row['policy_s'] / calls:.0f} ms, "
        f"processor {1000 * row['processor_s'] / calls:.1f} ms, "
        f"env round trip {1000 * row['env_wait_s'] / calls:.0f} ms "
        f"(of which reset {1000 * row['env_reset_s'] / calls:.0f} ms); in the workers: building envs "
        f"{row['env_build_s']:.2f} s, stepping + rendering {row['env_step_s']:.2f} s; worker start-up "
        f"{row['startup_s']:.1f} s (not in steps/s)"
    )


if __name__ == "__main__":
    main()
