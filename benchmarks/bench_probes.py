"""Probe benchmarks, measured side by side in one run (medians over repeats):

1. extraction frames/s of the `tiny` preset with 2 cameras (the suite's), first denoising step and mean over steps;
2. t-SNE of 10k clustered points, one thread: `probes.embed.tsne`'s methods against "opentsne" (openTSNE's
   defaults, the call the probes made before "fft"), seconds, ratio and embedding quality (trustworthiness, 2D
   kNN accuracy of the cluster label, KL divergence under the same exact-neighbour affinities);
3. probe fit time: the paper's linear KL probe and the logistic regression on 5k frames.

    .venv/bin/python benchmarks/bench_probes.py [--repeats 3] [--points 10000] [--parts extraction,tsne,probes]
        [--tsne-methods fft,opentsne[,sklearn]] [--baseline-repeats N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from guidedvla.config import GuidanceConfig, preset
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation
from probes.embed import TSNE_METHODS, tsne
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
    parser.add_argument(
        "--tsne-methods", default="fft,opentsne", help=f"t-SNE methods to time, of {', '.join(TSNE_METHODS)}"
    )
    parser.add_argument("--baseline-repeats", type=int, help="repeats of 'opentsne' (default: --repeats)")
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    methods = args.tsne_methods.split(",")
    if not set(methods) <= set(TSNE_METHODS):
        parser.error(f"--tsne-methods takes {', '.join(TSNE_METHODS)}; got {args.tsne_methods!r}")

    if "extraction" in parts:
        extraction_rate(args.batch, args.repeats)  # steps=all: the record the report and the workbench share
    if "tsne" in parts:
        compare_tsne(args.points, methods, args.repeats, args.baseline_repeats or args.repeats)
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


def compare_tsne(points: int, methods: list[str], repeats: int, baseline_repeats: int) -> None:
    """Seconds (median; the methods take turns, so machine load falls on all alike), ratio to "opentsne" and
    quality of each method's embedding of the same clustered points, torch and every thread pool at 1 thread."""
    from openTSNE import affinity, nearest_neighbors
    from openTSNE.tsne import kl_divergence_fft
    from sklearn.manifold import trustworthiness
    from sklearn.model_selection import cross_val_score
    from sklearn.neighbors import KNeighborsClassifier, NearestNeighbors

    x, labels = clusters(points)
    runs = {m: baseline_repeats if m == "opentsne" else repeats for m in methods}
    seconds: dict[str, list[float]] = {m: [] for m in methods}
    embeddings = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        for turn in range(max(runs.values())):
            for m in methods:
                if turn < runs[m]:
                    started = time.perf_counter()
                    embeddings[m] = tsne(x, m)
                    seconds[m].append(time.perf_counter() - started)
        # one yardstick for every embedding: the affinities of perplexity 30 over the exact 90 nearest neighbours
        distances, indices = NearestNeighbors(n_neighbors=min(points, 91)).fit(x).kneighbors(x)
        neighbours = nearest_neighbors.PrecomputedNeighbors(indices[:, 1:], distances[:, 1:])
        P = affinity.MultiscaleMixture(perplexities=[30.0], knn_index=neighbours).P
    torch.set_num_threads(threads)
    sample = np.random.default_rng(0).choice(points, min(points, 3000), replace=False)
    baseline = statistics.median(seconds["opentsne"]) if "opentsne" in seconds else None
    for m in methods:
        y = embeddings[m]
        kl, _ = kl_divergence_fft(
            np.ascontiguousarray(y, dtype=np.float64),
            P,
            dof=1,
            fft_params={"n_interpolation_points": 3, "min_num_intervals": 50, "ints_in_interval": 1},
            should_eval_error=True,
        )
        trust = trustworthiness(x[sample], y[sample], n_neighbors=10)
        knn = cross_val_score(KNeighborsClassifier(n_neighbors=10), y[sample], labels[sample], cv=5).mean()
        t = statistics.median(seconds[m])
        ratio = f", opentsne/{m} = {baseline / t:.2f}x" if baseline is not None and m != "opentsne" else ""
        print(
            f"t-SNE {points} points x {x.shape[1]} dims, 1 thread, {m}: {t:.1f} s (median of {len(seconds[m])}: "
            f"{', '.join(f'{s:.1f}' for s in seconds[m])}){ratio}; trustworthiness(k=10, {len(sample)} points) "
            f"{trust:.4f}, 2D 10-NN accuracy of the {len(np.unique(labels))} clusters {knn:.4f}, KL {kl:.4f}",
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
