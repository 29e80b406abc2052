"""Decoupling: are the per-head outputs of the guided layers separated by head group? (paper Fig. t-SNE of
attention outputs: GuidedVLA's object / depth / skill heads form separate clusters, the mixture's overlap).

Points are (frame, guided layer, head) triples, each the head's output before o_proj averaged over the action
queries. Two numbers say how separated the groups are, both on the standardised head outputs themselves (not on
the 2D picture, whose distances t-SNE does not preserve): the silhouette score of the group labels and the
cross-validated k-nearest-neighbour accuracy of the group label (chance: the largest group's share).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence

import numpy as np

from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from probes.extract import StepRecord
from probes.grounding import head_groups, probe_layers

# benchmarks/bench_probes.py --parts tsne, 10k points x 16 dims, one thread, medians of 3 on the shared 2-core
# machine: "fft" 11.0 s, openTSNE's defaults 55.6 s (5.0x), trustworthiness 0.950 vs 0.948; before, openTSNE 111 s
# vs scikit-learn 334 s (3.0x).
DEFAULT_TSNE = "fft"
TSNE_METHODS = ("fft", "opentsne", "sklearn")

# "fft" keeps openTSNE's objective, affinities (perplexity 30 over the 90 nearest neighbours, here found exactly),
# PCA initialisation, optimiser and learning rates (n / exaggeration), and replaces the repulsion (_repulsion) and
# the schedule: every iteration costs at least openTSNE's attractive term (~13 ms at 10k points), and its 250 + 500
# iterations took 26 s even with this repulsion. At 100 + 250, trustworthiness and 2D kNN accuracy match openTSNE's on
# the benchmark's clusters and the demo head outputs (10k points; 4k, the report's); the KL divergence ends 0.05
# (clusters) to 0.09 (head outputs) higher, the embedding less expanded.
_FFT_PHASES = ((100, 12.0), (250, None))  # (iterations, exaggeration): early exaggeration, then none
# Interpolation grid: node spacing in embedding units (the kernel's length scale is 1), at least _GRID_MIN_NODES
# nodes per axis, and nodes per axis of a point's centred Lagrange stencil. On a converged 10k embedding the
# repulsive forces are off by 3.0% of their RMS and Z by 0.07% (openTSNE's default grid: 3.3%, 0.3%).
_GRID_SPACING = 0.5
_GRID_MIN_NODES = 50
_STENCIL = 4
_OPENTSNE_PHASES = (250, 500)  # openTSNE's defaults: early exaggeration (12), then none
_PROGRESS_EVERY = 50  # iterations between progress reports


def head_points(
    records: Sequence[StepRecord], guidance: GuidanceConfig, max_points: int = 4000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features [M, H], group labels [M] (str), head index [M]) over the guided layers, subsampled to at most
    `max_points` points (the same for every model given the same records and seed)."""
    if not records:
        raise UserError("no episodes were extracted; pass a dataset with at least one episode")
    layers = probe_layers(guidance, records[0].num_layers)
    rows = records[0].rows(layers)
    out = np.concatenate([r.head_out[:, rows] for r in records])  # [F, Lg, N, H]
    F, Lg, N, H = out.shape
    names = np.array(head_groups(guidance, N))
    feats = out.reshape(F * Lg * N, H)
    heads = np.tile(np.arange(N), F * Lg)
    if len(feats) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(feats), max_points, replace=False))
        feats, heads = feats[keep], heads[keep]
    return feats.astype(np.float32), names[heads], heads


def tsne(
    features: np.ndarray,
    method: str = DEFAULT_TSNE,
    seed: int = 0,
    n_jobs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """2D t-SNE (perplexity 30, PCA initialisation): [M, 2]. `method` "fft" (the default: openTSNE's t-SNE with
    exact neighbours, a faster repulsion and a shorter schedule), "opentsne" (openTSNE's defaults) or "sklearn".
    `progress(done, total)` is called every 50 iterations and at the end (scikit-learn: at the end only). One
    thread by default: on a shared 2-core machine openTSNE's second thread made it 4x slower (768 points: 19 s vs
    5 s)."""
    x = np.ascontiguousarray(features, dtype=np.float32)
    if x.ndim != 2 or len(x) < 4:
        raise UserError(f"t-SNE needs a [points, dims] array of at least 4 points; got shape {x.shape}")
    if not np.isfinite(x).all() or np.ptp(x, 0).max() == 0:
        raise UserError(
            "t-SNE needs finite features that are not all the same point; these head outputs are "
            + ("not finite" if not np.isfinite(x).all() else "identical")
        )
    # at most (M - 1) / 3, the most openTSNE's 3 x perplexity neighbours allow
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3.5), (len(x) - 1) / 3))
    if method == "fft":
        return _fft_tsne(x, perplexity, seed, n_jobs, progress)
    if method == "opentsne":
        from openTSNE import TSNE

        report = _Progress(progress, _OPENTSNE_PHASES)
        fit = TSNE(
            perplexity=perplexity,
            early_exaggeration_iter=_OPENTSNE_PHASES[0],
            n_iter=_OPENTSNE_PHASES[1],
            initialization="pca",
            random_state=seed,
            n_jobs=n_jobs,
            callbacks=report.callbacks,
            callbacks_every_iters=_PROGRESS_EVERY,
        )
        embedding = np.asarray(fit.fit(x))
        report.finish()
        return embedding
    if method == "sklearn":
        from sklearn.manifold import TSNE

        fit = TSNE(perplexity=perplexity, init="pca", random_state=seed, n_jobs=n_jobs)
        embedding = fit.fit_transform(x)
        if progress is not None:
            progress(fit.n_iter_, fit.n_iter_)
        return embedding
    raise UserError(f"unknown t-SNE implementation {method!r}; use one of {', '.join(TSNE_METHODS)}")


class _Progress:
    """openTSNE callback: reports (iterations done over all phases, total) to `report` and never stops."""

    def __init__(self, report: Callable[[int, int], None] | None, phases: Sequence[int]):
        self.report, self.phases, self.phase, self.done = report, tuple(phases), -1, 0
        self.callbacks = None if report is None else [self]

    def optimization_about_to_start(self) -> None:
        self.phase += 1

    def __call__(self, iteration: int, error: float, embedding: np.ndarray) -> bool:
        self.done = sum(self.phases[: self.phase]) + iteration
        self.report(self.done, sum(self.phases))
        return False

    def finish(self) -> None:
        if self.report is not None and self.done < sum(self.phases):
            self.report(sum(self.phases), sum(self.phases))


def _fft_tsne(
    x: np.ndarray, perplexity: float, seed: int, n_jobs: int, progress: Callable[[int, int], None] | None
) -> np.ndarray:
    from openTSNE import TSNEEmbedding, affinity, initialization, nearest_neighbors

    neighbours = nearest_neighbors.PrecomputedNeighbors(
        *_exact_neighbours(x, min(len(x) - 1, int(3 * perplexity)))
    )
    affinities = affinity.MultiscaleMixture(perplexities=[perplexity], knn_index=neighbours, n_jobs=n_jobs)
    embedding = TSNEEmbedding(
        initialization.pca(x, random_state=seed),
        affinities,
        negative_gradient_method=_kl_divergence_grid,
        random_state=seed,
        n_jobs=n_jobs,
    )
    report = _Progress(progress, [n for n, _ in _FFT_PHASES])
    for n_iter, exaggeration in _FFT_PHASES:
        embedding.optimize(
            n_iter,
            exaggeration=exaggeration,
            inplace=True,
            callbacks=report.callbacks,
            callbacks_every_iters=_PROGRESS_EVERY,
        )
    report.finish()
    return np.asarray(embedding)


def _exact_neighbours(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices and Euclidean distances [M, k] of each point's k nearest other points, nearest first: brute force
    in blocks of rows (10k x 16 on one thread: ~1 s, against 7.6 s for openTSNE's approximate Annoy index)."""
    import torch

    exact = x.astype(np.float64)
    exact -= exact.mean(0)  # a shared offset would cost the float32 ranking its precision
    points = torch.from_numpy(exact.astype(np.float32))
    squares = (points * points).sum(1)
    indices = np.empty((len(x), k), dtype=np.int64)
    distances = np.empty((len(x), k))
    block = max(1, min(2**24 // len(x), 2**23 // (k * x.shape[1])))  # scores and the float64 re-sort bounded
    for start in range(0, len(x), block):
        rows = slice(start, min(start + block, len(x)))
        # |a - b|^2 less |a|^2, which is the same along a row: ranks the candidates as the distance does
        scores = torch.addmm(squares[None], points[rows], points.T, alpha=-2)
        scores[torch.arange(len(scores)), torch.arange(rows.start, rows.stop)] = float("inf")  # not itself
        candidates = scores.topk(k, dim=1, largest=False).indices.numpy()
        dist = np.linalg.norm(exact[rows, None] - exact[candidates], axis=2)  # in float64
        order = np.argsort(dist, axis=1, kind="stable")
        indices[rows] = np.take_along_axis(candidates, order, 1)
        distances[rows] = np.take_along_axis(dist, order, 1)
    return indices, distances


def _kl_divergence_grid(
    embedding: np.ndarray, affinities, dof: float, should_eval_error: bool = False, n_jobs: int = 1, **_
) -> tuple[float, np.ndarray]:
    """openTSNE objective (a callable `negative_gradient_method`): KL divergence and its gradient, the
    attractive term by openTSNE's own routine (as openTSNE.tsne.kl_divergence_fft), the repulsion by
    _repulsion."""
    from openTSNE import _tsne

    y = np.asarray(embedding)
    force, sum_q = _repulsion(y)
    gradient = np.ascontiguousarray(-force / sum_q)
    sum_p, kl = _tsne.estimate_positive_gradient_nn(
        affinities.indices,
        affinities.indptr,
        affinities.data,
        y,
        y,
        gradient,
        dof,
        num_threads=n_jobs,
        should_eval_error=should_eval_error,
    )
    if should_eval_error:
        kl += sum_p * np.log(sum_q + np.finfo(np.float64).eps)
    return kl, gradient


def _repulsion(y: np.ndarray) -> tuple[np.ndarray, float]:
    """t-SNE's repulsive forces sum_j q_ij^2 (y_i - y_j) [M, 2] and normaliser Z = sum_{i != j} q_ij, where
    q_ij = 1 / (1 + |y_i - y_j|^2), interpolated on a uniform grid (FIt-SNE's scheme, Linderman et al. 2019,
    with one centred Lagrange stencil per point instead of per-box nodes): charges 1, y_j spread onto the grid
    nodes, convolved by FFT with (1 + r^2)^-2 and read back with the same weights; Z by Parseval from the
    spectrum of the unit charges and that of (1 + r^2)^-1."""
    import scipy.fft

    n = len(y)
    centred = (y - y.mean(0)).astype(np.float32)
    low = centred.min(0)
    span = max(float((centred.max(0) - low).max()), 1e-12)
    # at least _GRID_MIN_NODES nodes per axis (dense early embeddings), in steps of 2^(1/4) so that the kernels
    # are reused while the embedding grows
    spacing = _GRID_SPACING / 2 ** (max(0, np.ceil(4 * np.log2(_GRID_MIN_NODES * _GRID_SPACING / span))) / 4)
    grid = (centred - low) / spacing + _STENCIL // 2  # [M, 2] node coordinates, every stencil inside
    side = int(grid.max()) + _STENCIL // 2 + 2  # nodes per axis
    size = scipy.fft.next_fast_len(2 * side - 1, real=True)  # FFT length: its cyclic convolution is linear
    cauchy, cauchy_sq, self_pairs = _kernels(size, spacing)

    # each point's stencil nodes as flat indices into [side, size] planes (rows padded to the FFT length)
    first, axis_weights = _lagrange(grid)
    steps = np.arange(_STENCIL)
    nodes = (first[:, 0] * size + first[:, 1])[:, None] + (steps[:, None] * size + steps[None]).ravel()
    weights = (axis_weights[:, 0, :, None] * axis_weights[:, 1, None, :]).reshape(n, -1)  # [M, stencil^2]
    charges = np.empty((3, side, size), np.float32)  # 1, y_0, y_1
    for plane, value in zip(charges, (None, *centred.T), strict=True):
        charge = weights if value is None else weights * value[:, None]
        plane.flat = np.bincount(nodes.ravel(), charge.ravel(), plane.size)

    # 2D FFTs by axis, skipping the rows that are zero (forward) or not needed (backward)
    spectrum = scipy.fft.fft(scipy.fft.rfft(charges, axis=2), n=size, axis=1)
    potential = scipy.fft.irfft(scipy.fft.ifft(spectrum * cauchy_sq, axis=1)[:, :side], n=size, axis=2)
    phi = np.stack([np.einsum("nj,nj->n", plane.ravel()[nodes], weights) for plane in potential])
    phi = phi.astype(np.float64)  # [3, M]: sum_j q_ij^2 times 1, y_j0, y_j1

    # sum_ij q_ij by Parseval over the full spectrum (an rfft column other than 0 and size/2 stands for two),
    # less each point's interpolated pairing with itself
    power = (np.abs(spectrum[0].astype(np.complex128)) ** 2 * cauchy).sum(0)
    total = (2 * power.sum() - power[0] - (power[-1] if size % 2 == 0 else 0)) / size**2
    sum_q = float(total - np.einsum("nj,jk,nk->", weights, self_pairs, weights, optimize=True))
    return centred.astype(np.float64) * phi[0][:, None] - phi[1:].T, sum_q


def _lagrange(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First node [...] and weights [..., _STENCIL] of the centred Lagrange interpolation at grid coordinates u."""
    first = np.floor(u - (_STENCIL - 2) / 2)
    offsets = (u - first)[..., None] - np.arange(_STENCIL, dtype=u.dtype)  # to each node of the stencil
    weights = np.empty_like(offsets)
    for k in range(_STENCIL):
        others = [m for m in range(_STENCIL) if m != k]
        weights[..., k] = offsets[..., others].prod(-1) / np.prod([k - m for m in others])
    return first.astype(np.int64), weights


@functools.lru_cache(maxsize=8)
def _kernels(size: int, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rfft2 of (1 + r^2)^-1 and of (1 + r^2)^-2 at the node offsets of a cyclic `size` x `size` grid (real: the
    kernels are even), and (1 + r^2)^-1 between the nodes of one stencil [stencil^2, stencil^2]."""
    import scipy.fft

    offsets = np.fft.fftfreq(size, 1 / size) * spacing
    cauchy = 1 / (1 + offsets[:, None] ** 2 + offsets[None, :] ** 2)
    stencil = np.stack(np.meshgrid(*[np.arange(_STENCIL) * spacing] * 2, indexing="ij"), -1).reshape(-1, 2)
    self_pairs = 1 / (1 + ((stencil[:, None] - stencil[None]) ** 2).sum(-1))
    return *(scipy.fft.rfft2(k).real.astype(np.float32) for k in (cauchy, cauchy**2)), self_pairs


def pca(features: np.ndarray, components: int = 2) -> tuple[np.ndarray, list[float]]:
    """PCA projection [M, components] and the explained variance ratio of each component."""
    from sklearn.decomposition import PCA

    fit = PCA(n_components=components, random_state=0).fit(features)
    return fit.transform(features), [float(v) for v in fit.explained_variance_ratio_]


def separation(features: np.ndarray, labels: np.ndarray, k: int = 10, seed: int = 0) -> dict[str, float]:
    """Silhouette score and 5-fold kNN accuracy of `labels` on standardised `features`, with kNN chance."""
    from sklearn.metrics import silhouette_score
    from sklearn.model_selection import StratifiedKFold, cross_val_score
    from sklearn.neighbors import KNeighborsClassifier

    values, counts = np.unique(labels, return_counts=True)
    if len(values) < 2:
        raise UserError("the head outputs carry a single head group, so their separation is undefined")
    x = (features - features.mean(0)) / (features.std(0) + 1e-6)
    folds = StratifiedKFold(n_splits=min(5, int(counts.min())), shuffle=True, random_state=seed)
    knn = cross_val_score(KNeighborsClassifier(n_neighbors=k), x, labels, cv=folds)
    return {
        "silhouette": float(silhouette_score(x, labels, sample_size=min(len(x), 4000), random_state=seed)),
        "knn_accuracy": float(knn.mean()),
        "knn_chance": float(counts.max() / counts.sum()),
        "points": int(len(x)),
    }


def decoupling(
    records: Sequence[StepRecord],
    guidance: GuidanceConfig,
    *,
    method: str = DEFAULT_TSNE,
    max_points: int = 4000,
    seed: int = 0,
) -> dict:
    """Head-group separation of the guided layers' head outputs, with a t-SNE and a PCA embedding.

    Returns {"method", "seconds", "points", "silhouette", "knn_accuracy", "knn_chance", "pca_explained",
    "tsne": [M, 2], "pca": [M, 2], "groups": [M] labels, "heads": [M] head indices} (the arrays as numpy)."""
    feats, groups, heads = head_points(records, guidance, max_points, seed)
    started = time.perf_counter()
    embedding = tsne(feats, method, seed)
    seconds = time.perf_counter() - started
    projected, explained = pca(feats)
    return {
        "method": method,
        "seconds": seconds,
        **separation(feats, groups, seed=seed),
        "pca_explained": explained,
        "tsne": embedding,
        "pca": projected,
        "groups": groups,
        "heads": heads,
    }
