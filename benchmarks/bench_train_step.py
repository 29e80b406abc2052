"""Training step (forward + backward) of the `tiny` preset at batch 16: our fused-attention path vs an all-eager
attention path (every softmax explicit, as the reference computes it). Prints the median ratio.

    .venv/bin/python benchmarks/bench_train_step.py [--repeats 5] [--variant pi0|all]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402
from bench_capture import observation  # noqa: E402

from guidedvla.config import GuidanceConfig, preset  # noqa: E402
from guidedvla.losses import training_loss  # noqa: E402
from guidedvla.model import Pi0Model  # noqa: E402
from guidedvla.observation import GuidanceTargets  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--variant", default="pi0")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = Pi0Model(cfg, GuidanceConfig(variant=args.variant)).train()
    obs = observation(cfg, args.batch)
    actions = torch.randn(args.batch, cfg.action_horizon, cfg.action_dim)
    targets = None
    if model.guidance.enabled:
        maps = (torch.rand(args.batch, cfg.num_cameras, cfg.tokens_per_view) > 0.8).float()
        soft = torch.softmax(torch.randn(args.batch, model.guidance.skill_num_classes), -1)
        targets = GuidanceTargets(maps, torch.ones(args.batch, cfg.num_cameras, dtype=torch.bool), soft)

    def step(impl: str):
        def run():
            model.attn_impl = impl
            model.zero_grad(set_to_none=True)
            training_loss(model, obs, actions, targets, action_dims=4).total.backward()

        return run

    med = interleaved_medians({"fused (ours)": step("sdpa"), "eager": step("eager")}, repeats=args.repeats)
    n = sum(p.numel() for p in model.parameters())
    print(f"tiny ({n / 1e6:.2f}M params, variant {args.variant}), batch {args.batch}, 2 cameras + 1 padded, "
          f"fwd+bwd, median of {args.repeats}, torch threads {torch.get_num_threads()}")
    for k, t in med.items():
        print(f"  {k:>13}: {t * 1e3:8.1f} ms/step")
    print(f"  eager / fused = {med['eager'] / med['fused (ours)']:.3f}")


if __name__ == "__main__":
    main()
