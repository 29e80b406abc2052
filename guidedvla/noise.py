"""Common random numbers for the flow's initial noise: a chunk's noise is a function of a few integers, never of
the global RNG, the batch it is sampled in or the process it runs in.

The probes key a dataset frame's noise by (seed, episode, frame); closed-loop rollouts key chunk j of the scene
with seed s by (noise seed, s, j) (`guidedvla.rollout.evaluate(noise_seed=...)`), so two checkpoints, a checkpoint
and an intervention, or two sweep levels meet the same noise on the same scene at the same replanning point and
their paired difference carries only what they do (`guidedvla.stats.paired`).
"""

from __future__ import annotations

import numpy as np
import torch

# how rollouts key their noise (recorded in results and cache keys, so a change of scheme is never mixed up)
ROLLOUT_NOISE = "frame_noise(noise seed, scene seed, chunk)"


def frame_noise(seed: int, a: int, b: int, horizon: int, action_dim: int) -> torch.Tensor:
    """Deterministic standard normal noise [horizon, action_dim] for the key (seed, a, b)."""
    state = np.random.SeedSequence([int(seed), int(a), int(b)]).generate_state(2, np.uint32)
    gen = torch.Generator().manual_seed(int(state[0]) << 31 | int(state[1]) >> 1)
    return torch.randn(horizon, action_dim, generator=gen)
