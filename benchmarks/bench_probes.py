"""Probe benchmarks, measured side by side in one run (medians over repeats):

1. extraction frames/s of the `tiny` preset with 2 cameras (the suite's), first denoising step and mean over steps;
2. t-SNE of 10k points: openTSNE vs scikit-learn (the ratio decides `probes.embed.DEFAULT_TSNE`);
3. probe fit time: the paper's linear KL probe and the logistic regression on 5k frames.

    .venv/bin/python benchmarks/bench_probes.py [--repeats 3] [--points 10000] [--parts extraction,tsne,probes]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from guidedvla.config import GuidanceConfig, preset
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation
from probes.embed import tsne
from probes.extract import ExtractSpec, run_batch
from probes.skill import linear_kl_probe, logistic_probe


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def tiny_batch(batch: int) -> tuple[Pi0Model, Observation, torch.Tensor]:
    cfg = preset("tiny")
    model = Pi0Model.from_pi0(Pi0Model(cfg).eval(), GuidanceConfig(variant="all")).eval()
    gen = torch.Generator().manual_seed(0)
    masks = torch.ones(batch, cfg.num_cameras, dtype=torch.bool)
    masks[:, 2:] = False  # the suite fills 2 of the 3 camera slots
    s = cfg.vision.image_size
    obs = Observation(
        images=torch.rand(batch, cfg.num_cameras, 3, s, s, generator=gen) * 2 - 1,
        image_masks=masks,
        tokens=torch.randint(0, cfg.vocab_size, (batch, cfg.max_token_len), generator=gen),
        token_masks=torch.ones(batch, cfg.max_token_len, dtype=torch.bool),
        state=torch.randn(batch, cfg.action_dim, generator=gen),
    )
    noise = torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=gen)
    return model, obs, noise


def clusters(points: int, dim: int = 16, groups: int = 4, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, groups, points)
    centres = rng.normal(0, 3, (groups, dim))
    return (centres[labels] + rng.normal(size=(points, dim))).astype(np.float32), labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--parts", default="extraction,tsne,probes", help="which measurements to run")
    args = parser.parse_args()
    parts = set(args.parts.split(","))

    if "extraction" in parts:
        extraction_rate(args.batch, args.repeats)  # steps=all: the record the report and the workbench share
    if "tsne" in parts:
        compare_tsne(args.points, args.repeats)
    if "probes" in parts:
        probe_fits(args.repeats)


def extraction_rate(batch: int, repeats: int) -> None:
    model, obs, noise = tiny_batch(batch)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for steps in ("first", "all"):
            spec = ExtractSpec(steps=steps)
            run_batch(model, obs, noise, spec)  # warm-up
            seconds = median_seconds(lambda spec=spec: run_batch(model, obs, noise, spec), repeats)
            print(
                f"extraction tiny, 2 cameras, batch {batch}, steps={steps}, {threads} torch thread(s): "
                f"{batch / seconds:.1f} frames/s",
                flush=True,
            )


def compare_tsne(points: int, repeats: int) -> None:
    x, _ = clusters(points)
    t_open = median_seconds(lambda: tsne(x, "opentsne"), repeats)
    t_sk = median_seconds(lambda: tsne(x, "sklearn"), repeats)
    print(
        f"t-SNE {points} points x {x.shape[1]} dims (1 thread each): openTSNE {t_open:.1f} s, "
        f"scikit-learn {t_sk:.1f} s, sklearn/openTSNE = {t_sk / t_open:.2f}x",
        flush=True,
    )


def probe_fits(repeats: int) -> None:
    frames, k = 5000, 10
    feats, hard = clusters(frames, groups=k, seed=1)
    soft = np.eye(k, dtype=np.float32)[hard]
    episodes = np.arange(frames) // 100
    t_kl = median_seconds(lambda: linear_kl_probe(feats, soft, episodes), repeats)
    t_lr = median_seconds(lambda: logistic_probe(feats, hard, episodes), repeats)
    print(
        f"probe fit on {frames} frames x {feats.shape[1]} dims, K={k} (probe + shuffled control): "
        f"linear KL (scipy L-BFGS) {t_kl:.2f} s, logistic regression {t_lr:.2f} s"
    )


if __name__ == "__main__":
    main()
