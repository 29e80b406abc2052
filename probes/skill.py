"""Skill probes: how linearly the action features encode the task phase.

- The paper's linear probe (appendix, factor-quality ablation): frozen features f -> softmax(W f + b) trained with
  the skill loss (KL to the soft labels, equal to `guidedvla.losses.skill_kl_loss`), scored by soft accuracy
  (`guidedvla.losses.soft_accuracy`), so the probe's metric is the skill head's own training signal.
- A hard-label multinomial logistic regression (scikit-learn) on the frame's skill id, scored by accuracy.

Every split is by episode (no frame of a test episode is seen in training). Beside every accuracy: the chance
level (the training label prior, which is what a constant predictor scores) and a label-shuffled control (the
same probe trained on labels permuted across the training frames, scored on the true test labels).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from guidedvla.losses import soft_accuracy
from probes.extract import StepRecord
from probes.grounding import GROUPS, head_groups, probe_layers


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run small fits on one thread: on a shared 2-core machine, torch and BLAS thread pools make these
    problems (thousands of frames x tens of features) up to 20x slower, not faster."""
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        torch.set_num_threads(before)


def split_by_episode(
    groups: np.ndarray, test_fraction: float = 0.25, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean train/test masks over samples, holding out whole episodes (at least one on each side)."""
    episodes = np.unique(groups)
    if len(episodes) < 2:
        raise UserError(
            f"a probe needs at least 2 episodes to split by episode, the data has {len(episodes)}; "
            "extract more episodes"
        )
    order = np.random.default_rng(seed).permutation(episodes)
    n_test = min(len(episodes) - 1, max(1, round(len(episodes) * test_fraction)))
    test = np.isin(groups, order[:n_test])
    return ~test, test


def _standardise(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, std = train.mean(0), train.std(0) + 1e-6
    return (train - mean) / std, (test - mean) / std


@dataclasses.dataclass
class LinearProbe:
    """softmax(W f + b) on standardised features."""

    weight: torch.Tensor  # [K, D]
    bias: torch.Tensor  # [K]

    def logits(self, features: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(features).float() @ self.weight.T + self.bias


def probe_objective(params: np.ndarray, x: np.ndarray, y: np.ndarray, weight_decay: float):
    """KL(y || softmax(W x + b)) batchmean (== `guidedvla.losses.skill_kl_loss`) + weight_decay |W|^2, and its
    gradient, for W, b flattened into `params` ([K, D] then [K]). numpy, because the optimiser's per-step
    overhead in torch is 20x the arithmetic at these sizes."""
    N, D = x.shape
    K = y.shape[1]
    W, b = params[: K * D].reshape(K, D), params[K * D :]
    z = x @ W.T + b
    z -= z.max(1, keepdims=True)
    log_p = z - np.log(np.exp(z).sum(1, keepdims=True))
    entropy = np.where(y > 0, y * np.log(np.where(y > 0, y, 1.0)), 0.0).sum()
    loss = (entropy - (y * log_p).sum()) / N + weight_decay * (W**2).sum()
    residual = (np.exp(log_p) * y.sum(1, keepdims=True) - y) / N  # d loss / d z
    grad_W = residual.T @ x + 2 * weight_decay * W
    return loss, np.concatenate([grad_W.ravel(), residual.sum(0)])


def fit_linear_probe(
    features: np.ndarray, soft_labels: np.ndarray, *, weight_decay: float = 1e-3, max_iter: int = 200
) -> LinearProbe:
    """W, b minimising KL(y || softmax(W f + b)) + weight_decay |W|^2 (L-BFGS, full batch, zero init)."""
    from scipy.optimize import minimize

    x, y = features.astype(np.float64), soft_labels.astype(np.float64)
    K, D = y.shape[1], x.shape[1]
    fit = minimize(
        probe_objective,
        np.zeros(K * D + K),
        args=(x, y, weight_decay),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": max_iter},
    )
    W, b = fit.x[: K * D].reshape(K, D), fit.x[K * D :]
    return LinearProbe(torch.from_numpy(W).float(), torch.from_numpy(b).float())


def _shuffled(labels: np.ndarray, seed: int) -> np.ndarray:
    return labels[np.random.default_rng(seed + 1).permutation(len(labels))]


def linear_kl_probe(
    features: np.ndarray, soft_labels: np.ndarray, groups: np.ndarray, *, seed: int = 0
) -> dict[str, float]:
    """The paper's probe: soft accuracy on held-out episodes, its top-1 accuracy against the soft label's
    argmax, the chance level (training prior as a constant prediction) and the label-shuffled control."""
    train, test = split_by_episode(groups, seed=seed)
    xtr, xte = _standardise(features[train], features[test])
    ytr, yte = torch.from_numpy(soft_labels[train]).float(), torch.from_numpy(soft_labels[test]).float()
    with one_thread():
        logits = fit_linear_probe(xtr, soft_labels[train]).logits(xte)
        control = fit_linear_probe(xtr, _shuffled(soft_labels[train], seed)).logits(xte)
    prior = ytr.mean(0).clamp_min(1e-6)
    return {
        "soft_accuracy": float(soft_accuracy(logits, yte)),
        "top1": float((logits.argmax(-1) == yte.argmax(-1)).float().mean()),
        "chance": float(soft_accuracy(prior.log().expand_as(yte), yte)),
        "shuffled": float(soft_accuracy(control, yte)),
        "train_frames": int(train.sum()),
        "test_frames": int(test.sum()),
    }


def logistic_probe(
    features: np.ndarray, labels: np.ndarray, groups: np.ndarray, *, seed: int = 0
) -> dict[str, float]:
    """Hard-label logistic regression: held-out-episode accuracy, chance (majority class of the training
    episodes, scored on the test frames) and the label-shuffled control."""
    from sklearn.linear_model import LogisticRegression

    train, test = split_by_episode(groups, seed=seed)
    xtr, xte = _standardise(features[train], features[test])
    ytr, yte = labels[train], labels[test]

    def fit_score(y: np.ndarray) -> float:
        if len(np.unique(y)) < 2:
            return float((yte == y[0]).mean())
        with one_thread():
            return float(LogisticRegression(C=1.0, max_iter=300).fit(xtr, y).score(xte, yte))

    values, counts = np.unique(ytr, return_counts=True)
    return {
        "accuracy": fit_score(ytr),
        "chance": float((yte == values[counts.argmax()]).mean()),
        "shuffled": fit_score(_shuffled(ytr, seed)),
        "classes": int(len(np.unique(labels))),
    }


def _require_labels(records: Sequence[StepRecord]) -> None:
    if not records:
        raise UserError("no episodes were extracted; pass a dataset with at least one episode")
    if any(r.skill_soft is None or r.skill_id is None for r in records):
        raise UserError(
            "the dataset has no skill labels (observation.skill_id), so skill probes cannot be trained; "
            "collect it with skill labels"
        )


def skill_features(
    records: Sequence[StepRecord], layers: Sequence[int], heads: Sequence[int]
) -> np.ndarray:
    """Per frame, the mean over `layers` and `heads` of the pooled head outputs: [F, H] (the paper's f-bar
    for the skill heads of the guided layers)."""
    rows = records[0].rows(layers)
    return np.concatenate([r.head_out[:, rows][:, :, list(heads)].mean((1, 2)) for r in records])


def skill_probes(
    records: Sequence[StepRecord],
    guidance: GuidanceConfig,
    *,
    layers: Sequence[int] | None = None,
    seed: int = 0,
) -> dict:
    """Both probes per layer (`layers`, default all) and head group, plus the paper's feature (skill heads,
    mean over guided layers).

    Returns {"num_classes", "frames", "episodes", "fit_seconds", "rows": [{"features", "layer" (None for a
    mean over layers), "group", "heads", "linear_kl": {...}, "logreg": {...}}]}."""
    _require_labels(records)
    soft = np.concatenate([r.skill_soft for r in records]).astype(np.float32)
    hard = np.concatenate([r.skill_id for r in records])
    groups = np.concatenate([np.full(r.num_frames, r.episode) for r in records])
    N = records[0].head_out.shape[2]
    names = head_groups(guidance, N)
    guided = probe_layers(guidance, records[0].num_layers)
    sets = [("paper f-bar", None, "skill", list(guided))]
    for layer in records[0].layers if layers is None else layers:
        sets += [(f"layer {layer} / {g}", layer, g, [layer]) for g in GROUPS if g in names]
    rows, started = [], time.perf_counter()
    for label, layer, group, pooled in sets:
        heads = [h for h in range(N) if names[h] == group]
        x = skill_features(records, pooled, heads)
        rows.append(
            {
                "features": label,
                "layer": layer,
                "group": group,
                "heads": heads,
                "linear_kl": linear_kl_probe(x, soft, groups, seed=seed),
                "logreg": logistic_probe(x, hard, groups, seed=seed),
            }
        )
    return {
        "num_classes": int(soft.shape[1]),
        "frames": int(len(hard)),
        "episodes": int(len(records)),
        "fit_seconds": time.perf_counter() - started,
        "rows": rows,
    }


def skill_head(records: Sequence[StepRecord]) -> dict | None:
    """The model's own skill head against the labels: soft accuracy (the control loss's S) and top-1."""
    if any(r.skill_logits is None for r in records) or any(r.skill_soft is None for r in records):
        return None
    logits = torch.from_numpy(np.concatenate([r.skill_logits for r in records])).float()
    soft = torch.from_numpy(np.concatenate([r.skill_soft for r in records])).float()
    if logits.shape[1] != soft.shape[1]:
        raise UserError(
            f"the skill head has {logits.shape[1]} classes but the labels {soft.shape[1]}; "
            "pass the dataset the model was trained on"
        )
    return {
        "soft_accuracy": float(soft_accuracy(logits, soft)),
        "top1": float((logits.argmax(-1) == soft.argmax(-1)).float().mean()),
        "frames": int(len(soft)),
    }
