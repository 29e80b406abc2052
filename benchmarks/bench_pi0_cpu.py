"""The full `pi0` preset (gemma_2b + gemma_300m + SigLIP So400m/14) on this CPU: fp32, batch 1, 3 cameras, one
training-mode forward (flow-matching loss, no grad) and one `sample_actions` (10 steps); time and peak memory.
The reference (openpi's PyTorch port) took 70 s, 84 s and 15.0 GB here.

Weights are random (no checkpoint can be fetched): built on the meta device, then materialised in place with
N(0, 0.02). The expert's `lm_head` (263M parameters that pi0 never uses; loaders tolerate its absence) is left
unallocated, which is one of the memory savings.

    .venv/bin/python benchmarks/bench_pi0_cpu.py [THREADS]
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_capture import observation  # noqa: E402

from guidedvla.config import preset  # noqa: E402
from guidedvla.model import Pi0Model  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def main() -> None:
    if len(sys.argv) > 1:
        torch.set_num_threads(int(sys.argv[1]))
    cfg = preset("pi0")
    t0 = time.perf_counter()
    with torch.device("meta"):
        model = Pi0Model(cfg)
    unused = model.paligemma_with_expert.gemma_expert.lm_head
    gen = torch.Generator().manual_seed(0)
    for name, module in model.named_modules():
        if module is unused:
            continue
        for pname, p in list(module.named_parameters(recurse=False)):
            real = torch.empty(p.shape, dtype=p.dtype)
            if "norm" in name:
                real.zero_()
            else:
                real.normal_(0.0, 0.02, generator=gen)
            setattr(module, pname, torch.nn.Parameter(real, requires_grad=False))
    pali = model.paligemma_with_expert.paligemma
    pali.lm_head.weight = pali.model.language_model.embed_tokens.weight  # keep the tie
    model.eval()
    build = time.perf_counter() - t0
    params = sum(p.numel() for p in model.parameters() if p.device.type == "cpu")
    print(f"pi0 preset: {params / 1e6:.1f}M materialised parameters ({params * 4 / 1e9:.1f} GB fp32), "
          f"built in {build:.1f} s, torch threads {torch.get_num_threads()}")
    obs = observation(cfg, 1)
    obs.image_masks[:] = True  # 3 cameras
    actions = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    with torch.no_grad():
        t0 = time.perf_counter()
        loss = model.compute_loss(obs, actions)
        fwd = time.perf_counter() - t0
        print(f"forward (loss {float(loss.mean()):.3f}): {fwd:.1f} s, peak RSS so far {peak_rss_gb():.2f} GB")
        t0 = time.perf_counter()
        sampled = model.sample_actions(obs)
        smp = time.perf_counter() - t0
    print(f"sample_actions ({tuple(sampled.shape)}): {smp:.1f} s, peak RSS {peak_rss_gb():.2f} GB")
    print(f"vs reference 70 s / 84 s / 15.0 GB: forward x{70 / fwd:.2f}, sample x{84 / smp:.2f} faster")


if __name__ == "__main__":
    main()
