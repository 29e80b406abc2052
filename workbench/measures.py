"""Per-frame numbers the panels show beside the images (episode-level metrics, probes and embeddings live in
`probes`)."""

from __future__ import annotations

import numpy as np


def object_mass(patch_attention: np.ndarray, coverage: np.ndarray, tau: float = 0.5) -> float | None:
    """Share of attention [P] (a distribution over one camera's patches or a part of it) that falls on patches
    whose mask coverage is >= tau; None when the view's mask is empty (unlabelled, paper appendix)."""
    inside = np.asarray(coverage) >= tau
    if not inside.any():
        return None
    total = float(np.sum(patch_attention))
    return float(np.sum(patch_attention[inside]) / total) if total > 0 else 0.0
