"""Open-loop head scan cost: one batch's scan of every (layer, head) and head group (`probes.headscan.knock_batch`:
the prefix encoded once, cells stacked along the batch) against one plain `sample_actions` of the same batch, and
against the naive scan (one full `sample_actions` with `ScaleHeads` per cell), in one run (medians).

.venv/bin/python benchmarks/bench_headscan.py [--preset tiny] [--batch 4] [--repeats 3] [--threads 1]

Printed: scan time per frame / plain sample_actions time per frame (the issue's ratio), and per cell / plain (what
one knockout costs against a full call; the naive scan's is about 1). On CPU the default is --threads 1. With
--cells N only the first N cells are timed and the scan's time is scaled to all cells (cells cost alike).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402

from guidedvla.capture import ScaleHeads  # noqa: E402
from guidedvla.commands.inspect import random_observation  # noqa: E402
from guidedvla.config import GuidanceConfig, preset  # noqa: E402
from guidedvla.model import Pi0Model  # noqa: E402
from probes.headscan import cells, knock_batch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rows", type=int, default=256, help="rows per stacked pass (rows_per_pass)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--cells", type=int, default=0, help="time the first N cells only (0: all) and scale to all of them"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    model = Pi0Model(cfg, GuidanceConfig(variant="all")).eval().to(args.device)
    obs = random_observation(cfg, seed=0, batch=args.batch)
    noise = torch.randn(args.batch, cfg.action_horizon, cfg.action_dim)
    heads, groups = cells(model, "zero")
    every = heads + groups
    todo = every[: args.cells] if args.cells else every
    steps = cfg.num_steps

    def sync():
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    def plain():
        model.sample_actions(obs, noise=noise)
        sync()

    def one_naive_cell():  # what each cell of the naive scan costs
        model.sample_actions(obs, noise=noise, intervene=[ScaleHeads([0], 0.0, [0])])
        sync()

    def headscan():
        knock_batch(model, obs, noise, todo, "zero", steps, args.rows)
        sync()

    med = interleaved_medians(
        {"plain": plain, "naive cell": one_naive_cell, "scan": headscan}, repeats=args.repeats, warmup=1
    )
    print(
        f"{args.preset} on {args.device}: LM {cfg.lm.width}x{cfg.lm.depth}, expert {cfg.expert.width}x"
        f"{cfg.expert.depth}, {len(heads)} heads + {len(groups)} groups ({len(todo)} timed), batch {args.batch}, "
        f"{steps} steps, "
        f"threads {torch.get_num_threads()}, torch {torch.__version__}"
    )
    for name, t in med.items():
        print(f"  {name:>10}: {t * 1e3:9.1f} ms")
    plain_s, scan_s = med["plain"], med["scan"] * len(every) / len(todo)  # cells cost alike: scaled linearly
    naive = len(every) * med["naive cell"]
    print(f"scan per frame / plain sample_actions per frame: {scan_s / plain_s:7.2f}")
    print(f"scan per cell / plain sample_actions:            {scan_s / len(every) / plain_s:7.3f}")
    print(f"naive scan ({len(every)} full calls) / this scan:       {naive / scan_s:7.2f}")


if __name__ == "__main__":
    main()
