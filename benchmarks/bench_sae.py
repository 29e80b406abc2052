"""SAE training time per 10k activations (tokens through the TopK SAE's training step, `probes.sae.train_sae`)
as a ratio to one plain `sample_actions` of a batch-1 GuidedVLA `--preset` model, both measured in this run
(interleaved medians, one thread). Activations: the skill place of the preset (2 skill heads x head dim) and,
for scale, a pi0-sized skill place (2 x 256); their values do not change the time.

.venv/bin/python benchmarks/bench_sae.py [--preset tiny] [--repeats 5] [--width 128] [--k 8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402

from guidedvla.commands.inspect import random_observation  # noqa: E402
from guidedvla.config import GuidanceConfig, preset  # noqa: E402
from guidedvla.model import Pi0Model  # noqa: E402
from probes.sae import SAEConfig, train_sae  # noqa: E402

TOKENS = 10_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = preset(args.preset)
    model = Pi0Model.from_pi0(Pi0Model(cfg).eval(), GuidanceConfig(variant="all")).eval()
    obs = random_observation(cfg, seed=0, batch=1)
    noise = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    steps = -(-TOKENS // args.batch_size)  # 10k tokens (rounded up to whole batches)
    dims = {f"{args.preset} skill place": 2 * cfg.expert.head_dim, "pi0-sized skill place": 2 * 256}
    rng = np.random.default_rng(0)
    data = {name: rng.standard_normal((TOKENS, d)).astype(np.float32) for name, d in dims.items()}
    config = SAEConfig(width=args.width, k=args.k, steps=steps, batch_size=args.batch_size)
    fns = {"sample_actions": lambda: model.sample_actions(obs, noise=noise)}
    fns |= {name: (lambda x=x: train_sae(x, config)) for name, x in data.items()}
    medians = interleaved_medians(fns, repeats=args.repeats, warmup=1)
    base = medians["sample_actions"]
    tokens = steps * args.batch_size
    print(f"plain sample_actions ({args.preset}, batch 1, {cfg.num_steps} steps): {base * 1e3:.1f} ms")
    for name, d in dims.items():
        per_10k = medians[name] * TOKENS / tokens
        print(
            f"SAE training, {name} (dim {d}, width {args.width}, k {args.k}, batch {args.batch_size}): "
            f"{per_10k:.3f} s per 10k activations = {per_10k / base:.1f}x one sample_actions"
        )


if __name__ == "__main__":
    main()
