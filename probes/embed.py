"""Decoupling: are the per-head outputs of the guided layers separated by head group? (paper Fig. t-SNE of
attention outputs: GuidedVLA's object / depth / skill heads form separate clusters, the mixture's overlap).

Points are (frame, guided layer, head) triples, each the head's output before o_proj averaged over the action
queries. Two numbers say how separated the groups are, both on the standardised head outputs themselves (not on
the 2D picture, whose distances t-SNE does not preserve): the silhouette score of the group labels and the
cross-validated k-nearest-neighbour accuracy of the group label (chance: the largest group's share).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from probes.extract import StepRecord
from probes.grounding import head_groups, probe_layers

# benchmarks/bench_probes.py, 10k points x 16 dims, one thread each, medians of 3 on the shared 2-core machine:
# openTSNE 111 s, scikit-learn 334 s (3.0x): openTSNE is the default.
DEFAULT_TSNE = "opentsne"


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


def tsne(features: np.ndarray, method: str = DEFAULT_TSNE, seed: int = 0, n_jobs: int = 1) -> np.ndarray:
    """2D t-SNE (perplexity 30, PCA initialisation) with openTSNE or scikit-learn: [M, 2]. One thread by
    default: on a shared 2-core machine openTSNE's second thread made it 4x slower (768 points: 19 s vs 5 s)."""
    x = np.ascontiguousarray(features, dtype=np.float32)
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3.5)))
    if method == "opentsne":
        from openTSNE import TSNE

        return np.asarray(
            TSNE(perplexity=perplexity, initialization="pca", random_state=seed, n_jobs=n_jobs).fit(x)
        )
    if method == "sklearn":
        from sklearn.manifold import TSNE

        return TSNE(perplexity=perplexity, init="pca", random_state=seed, n_jobs=n_jobs).fit_transform(x)
    raise UserError(f"unknown t-SNE implementation {method!r}; use 'opentsne' or 'sklearn'")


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
