"""Small builders shared by the tests: a tiny model and a random observation for it."""

from __future__ import annotations

import torch

from guidedvla.config import GemmaConfig, GuidanceConfig, Pi0Config, SiglipConfig
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation

# Smaller than the `tiny` preset so the tests stay fast; still 8 heads, 2 guided layers of 8.
MINI = Pi0Config(
    lm=GemmaConfig(width=64, depth=8, mlp_dim=128, head_dim=16),
    expert=GemmaConfig(width=32, depth=8, mlp_dim=64, head_dim=16),
    vision=SiglipConfig(width=64, depth=2, mlp_dim=128, num_heads=1, patch_size=14, image_size=56),
    vocab_size=64,
    num_cameras=3,
    max_token_len=8,
    action_horizon=10,
)


def random_observation(cfg: Pi0Config = MINI, batch: int = 2, seed: int = 1) -> Observation:
    gen = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    masks = torch.ones(batch, cfg.num_cameras, dtype=torch.bool)
    masks[-1, -1] = False
    tokens = torch.randint(0, cfg.vocab_size, (batch, cfg.max_token_len), generator=gen)
    token_masks = torch.ones(batch, cfg.max_token_len, dtype=torch.bool)
    token_masks[-1, cfg.max_token_len // 2 :] = False
    return Observation(
        images=torch.rand(batch, cfg.num_cameras, 3, s, s, generator=gen) * 2 - 1,
        image_masks=masks,
        tokens=tokens,
        token_masks=token_masks,
        state=torch.randn(batch, cfg.action_dim, generator=gen),
    )


def perturb_weights(model: torch.nn.Module, scale: float = 0.05, seed: int = 3) -> None:
    """Give zero-initialised parameters (fusion, norms) non-zero values, as training would."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=gen) * scale)


def guided(variant: str = "all", base: Pi0Model | None = None, **kw) -> Pi0Model:
    base = base or Pi0Model(MINI).eval()
    return Pi0Model.from_pi0(base, GuidanceConfig(variant=variant, **kw)).eval()
