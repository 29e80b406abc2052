"""probes.embed.tsne: the default "fft" t-SNE separates clusters as openTSNE does, repeats itself for a seed, takes
inputs down to a handful of points and reports its progress; its grid repulsion matches the exact sums."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.manifold import trustworthiness
from sklearn.model_selection import cross_val_score
from sklearn.neighbors import KNeighborsClassifier

from guidedvla.errors import UserError
from probes.embed import DEFAULT_TSNE, _repulsion, tsne


def clusters(points: int, groups: int = 4, dim: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian clusters of unit spread whose centres lie ~12 apart: well separated in 16 dims."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, groups, points)
    centres = rng.normal(0, 3, (groups, dim))
    return (centres[labels] + rng.normal(size=(points, dim))).astype(np.float32), labels


def knn_accuracy(embedding: np.ndarray, labels: np.ndarray) -> float:
    return float(cross_val_score(KNeighborsClassifier(n_neighbors=10), embedding, labels, cv=5).mean())


def test_fft_is_the_default_and_separates_well_separated_clusters_as_opentsne_does():
    x, labels = clusters(800)
    fast, reference = tsne(x), tsne(x, "opentsne")
    assert DEFAULT_TSNE == "fft"
    assert fast.shape == (800, 2) and np.isfinite(fast).all()
    assert knn_accuracy(fast, labels) > 0.99
    assert trustworthiness(x, fast, n_neighbors=10) > trustworthiness(x, reference, n_neighbors=10) - 0.01


def test_the_same_seed_gives_the_same_embedding():
    x, _ = clusters(300)
    assert np.array_equal(tsne(x, seed=3), tsne(x, seed=3))


@pytest.mark.parametrize("points", [5, 50])
def test_tiny_inputs_embed_with_a_perplexity_that_fits_them(points, caplog):
    x, _ = clusters(points)
    embedding = tsne(x)
    assert embedding.shape == (points, 2) and np.isfinite(embedding).all()
    assert "too high" not in caplog.text  # openTSNE's complaint when the perplexity needs more points


def test_duplicate_points_embed():
    x, _ = clusters(100)
    embedding = tsne(np.concatenate([x, x[:40], np.zeros((20, 16), np.float32)]))
    assert embedding.shape == (160, 2) and np.isfinite(embedding).all()


@pytest.mark.parametrize("method", ["fft", "opentsne"])
def test_progress_counts_up_to_the_total_at_most_50_iterations_apart(method):
    calls: list[tuple[int, int]] = []
    tsne(clusters(60)[0], method, progress=lambda done, total: calls.append((done, total)))
    done = [d for d, _ in calls]
    total = calls[0][1]
    assert {t for _, t in calls} == {total} and done[-1] == total
    assert all(0 < b - a <= 50 for a, b in zip([0, *done], done, strict=False))


def test_sklearn_reports_its_end():
    calls: list[tuple[int, int]] = []
    tsne(clusters(40)[0], "sklearn", progress=lambda done, total: calls.append((done, total)))
    assert len(calls) == 1 and calls[0][0] == calls[0][1] > 0


def test_grid_repulsion_matches_the_exact_sums():
    """On points spread over ~60 units with a dense clump (the pairs closer than a grid node dominate there),
    the interpolated forces sum_j q_ij^2 (y_i - y_j) and Z = sum_{i != j} q_ij agree with the O(M^2) sums."""
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.normal(0, 15, (1500, 2)), rng.normal(5, 0.3, (500, 2))])
    diff = y[:, None] - y[None]
    q = 1 / (1 + (diff**2).sum(-1))
    np.fill_diagonal(q, 0)
    exact_force, exact_z = ((q**2)[..., None] * diff).sum(1), q.sum()
    force, z = _repulsion(y)
    error = np.linalg.norm(force - exact_force, axis=1).mean() / np.sqrt((exact_force**2).sum(1).mean())
    assert z == pytest.approx(exact_z, rel=0.02) and error < 0.05


def test_too_few_points_and_an_unknown_method_are_user_errors():
    with pytest.raises(UserError, match="at least 4 points"):
        tsne(np.zeros((3, 16), np.float32))
    with pytest.raises(UserError, match="fft, opentsne, sklearn"):
        tsne(clusters(20)[0], "umap")


def test_identical_or_non_finite_points_are_user_errors_not_nan_or_a_crash():
    with pytest.raises(UserError, match="identical"):
        tsne(np.ones((100, 8), np.float32))
    bad = np.random.default_rng(0).normal(size=(50, 8)).astype(np.float32)
    bad[3, 2] = np.nan
    with pytest.raises(UserError, match="not finite"):
        tsne(bad)


def test_exact_neighbours_stay_exact_under_a_shared_offset():
    from probes.embed import _exact_neighbours

    x = (100 + 0.01 * np.random.default_rng(0).normal(size=(800, 16))).astype(np.float32)
    found, _ = _exact_neighbours(x, 10)
    exact = x.astype(np.float64)
    d = ((exact[:, None] - exact[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    truth = np.argsort(d, 1)[:, :10]
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(found, truth, strict=True)])
    assert recall > 0.99  # float32 ranking of |b|^2 - 2ab around the offset 100 found 2% of them
