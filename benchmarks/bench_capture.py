"""Capture overhead: GuidedVLA `sample_actions` with object + skill + depth captures on vs off (target <= 1.10).

.venv/bin/python benchmarks/bench_capture.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402

from guidedvla.capture import Capture  # noqa: E402
from guidedvla.commands.inspect import random_observation  # noqa: E402
from guidedvla.config import GuidanceConfig, preset  # noqa: E402
from guidedvla.model import Pi0Model  # noqa: E402
from guidedvla.observation import Observation  # noqa: E402


def observation(cfg, batch: int) -> Observation:
    return random_observation(cfg, seed=0, batch=batch)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {args.batch}")
    for name in ("tiny", "small"):
        cfg = preset(name)
        model = Pi0Model(cfg, GuidanceConfig(variant="all")).eval()
        obs = observation(cfg, args.batch)
        noise = torch.randn(args.batch, cfg.action_horizon, cfg.action_dim)
        groups = {
            "off": None,
            "obj+skill+depth": Capture(heads="all", patterns=True, depth_patterns=True, skill=True),
            "+head_outputs": Capture(heads="all", head_outputs=True),
            "all steps": Capture(heads="all", steps="all"),
        }
        fns = {
            k: (lambda c=c, m=model, o=obs, n=noise: m.sample_actions(o, noise=n, capture=c))
            for k, c in groups.items()
        }
        med = interleaved_medians(fns, repeats=args.repeats)
        base = med["off"]
        print(
            f"{name}: LM {cfg.lm.width}x{cfg.lm.depth}, expert {cfg.expert.width}, guided layers "
            f"{list(model.guided_layers)}; sample_actions median over {args.repeats} runs"
        )
        for k, t in med.items():
            print(f"  {k:>16}: {t * 1e3:8.1f} ms   ratio vs off {t / base:5.3f}")


if __name__ == "__main__":
    main()
