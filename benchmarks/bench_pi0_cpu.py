"""The full `pi0` preset (gemma_2b + gemma_300m + SigLIP So400m/14) on this CPU: fp32, batch 1, 3 cameras, one
training-mode forward (flow-matching loss, no grad) and one `sample_actions` (10 steps); time, peak memory, and
each call's speed as a fraction of this machine's float32 matmul rate measured in the same run (FLOPs counted by
torch's FlopCounterMode over the timed call), which is the limit a big model's CPU speed is read against.

Weights are random (no checkpoint can be fetched): `bench_first_overlay.random_pi0` (meta device, then N(0, 0.02)
in place; the expert's unused `lm_head` left out). A comparison with another implementation counts only when
both ran in the same run on the same machine; see the README's row for the one made that way.

    .venv/bin/python benchmarks/bench_pi0_cpu.py [THREADS]
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).parent))
from _timing import matmul_gflops  # noqa: E402
from bench_capture import observation  # noqa: E402
from bench_first_overlay import random_pi0  # noqa: E402

from guidedvla.config import preset  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def timed(call) -> tuple[object, float, float]:
    """(result, seconds, GFLOPs) of one call, FLOPs counted by torch."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        t0 = time.perf_counter()
        out = call()
        seconds = time.perf_counter() - t0
    return out, seconds, counter.get_total_flops() / 1e9


def main() -> None:
    if len(sys.argv) > 1:
        torch.set_num_threads(int(sys.argv[1]))
    cfg = preset("pi0")
    t0 = time.perf_counter()
    model = random_pi0(cfg)
    params = sum(p.numel() for p in model.parameters())
    print(
        f"pi0 preset: {params / 1e6:.1f}M parameters ({params * 4 / 1e9:.1f} GB fp32), built in "
        f"{time.perf_counter() - t0:.1f} s, torch threads {torch.get_num_threads()}"
    )
    rate = matmul_gflops()
    print(f"float32 matmul 4096^2: {rate:.1f} GFLOP/s")
    obs = observation(cfg, 1)
    obs.image_masks[:] = True  # 3 cameras
    actions = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    loss, fwd, fwd_flops = timed(lambda: model.compute_loss(obs, actions))
    print(
        f"forward (loss {float(loss.mean()):.3f}): {fwd:.1f} s, {fwd_flops / 1e3:.2f} TFLOP = "
        f"{fwd_flops / fwd:.1f} GFLOP/s = {fwd_flops / fwd / rate:.2f} of the matmul rate; peak RSS so far "
        f"{peak_rss_gb():.2f} GB"
    )
    sampled, smp, smp_flops = timed(lambda: model.sample_actions(obs))
    print(
        f"sample_actions ({tuple(sampled.shape)}): {smp:.1f} s, {smp_flops / 1e3:.2f} TFLOP = "
        f"{smp_flops / smp:.1f} GFLOP/s = {smp_flops / smp / rate:.2f} of the matmul rate; peak RSS "
        f"{peak_rss_gb():.2f} GB"
    )
    print(f"matmul rate again after the calls: {matmul_gflops():.1f} GFLOP/s (a shared machine's rate drifts)")


if __name__ == "__main__":
    main()
