"""Depth heads' inputs: a frozen depth encoder on the primary camera, TokenMerging2D-style downsampling to a small
token grid per guided layer, and the DepthKVProjector (RMSNorm, per-guided-layer K/V linears) giving per-head
keys/values that the depth heads attend to exclusively (paper eq. depth head, appendix Alg. depth_kv_and_attn;
the paper uses a frozen Depth Anything 3 small and 4 x (B, 16, 1024) tokens).

Any `nn.Module` with `feature_dim` and `features(images [B, 3, H, W] in [-1, 1]) -> [B, C, h, w]` can serve as
the encoder. The official depth path (Depth Anything 3 features of four layers, a shared TokenMerging2D conv, a
biased projector) is `guidedvla.model.da3` with `DepthKVProjector(bias=True)`. `TinyDepthNet` is the built-in
CPU-sized one; its training on the suite
(RGB -> metric depth) belongs to the training recipe, after which it is frozen and shipped.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from guidedvla.model.gemma import RMSNorm


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(8, cout), nn.GELU())


class TinyDepthNet(nn.Module):
    """A small conv encoder (stride 8) with a light decoder that predicts metric depth; `features` is what the
    depth heads read, `forward` (depth in metres, [B, H, W]) is what it is trained with."""

    def __init__(self, feature_dim: int = 64, max_depth: float = 4.0):
        super().__init__()
        self.feature_dim, self.max_depth = feature_dim, max_depth
        self.encoder = nn.Sequential(
            _conv(3, 32, 2),
            _conv(32, 32, 1),
            _conv(32, 48, 2),
            _conv(48, 48, 1),
            _conv(48, feature_dim, 2),
            _conv(feature_dim, feature_dim, 1),
        )
        self.decoder = nn.Sequential(_conv(feature_dim, 32, 1), nn.Conv2d(32, 1, 3, 1, 1))

    def features(self, images: torch.Tensor) -> torch.Tensor:
        return self.encoder(images)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        coarse = self.decoder(self.features(images))
        depth = torch.sigmoid(
            F.interpolate(coarse, size=images.shape[-2:], mode="bilinear", align_corners=False)
        )
        return depth[:, 0] * self.max_depth


class TokenMerging2D(nn.Module):
    """Feature map [B, C, h, w] -> grid x grid tokens [B, grid^2, D]: area-pool to 2*grid, then merge each 2x2
    neighbourhood by concatenation + LayerNorm + linear (Swin-style patch merging). Tokens in raster order."""

    def __init__(self, in_dim: int, out_dim: int, grid: int):
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(4 * in_dim)
        self.proj = nn.Linear(4 * in_dim, out_dim)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        g = self.grid
        x = F.adaptive_avg_pool2d(feats, (2 * g, 2 * g))  # [B, C, 2g, 2g]
        B, C = x.shape[:2]
        x = x.view(B, C, g, 2, g, 2).permute(0, 2, 4, 3, 5, 1).reshape(B, g * g, 4 * C)
        return self.proj(self.norm(x))


class DepthKVProjector(nn.Module):
    """One RMSNorm, then per-guided-layer `k_projectors[g]` / `v_projectors[g]` (width -> N*H, xavier init; with
    bias in the official model), giving per-head depth keys/values [B, N, Td, H] (public GuidedVLA
    `DepthTokenKVProjector`)."""

    def __init__(self, width: int, num_layers: int, num_heads: int, head_dim: int, bias: bool = False):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, head_dim
        self.norm = RMSNorm(width)
        self.k_projectors = nn.ModuleList(
            nn.Linear(width, num_heads * head_dim, bias=bias) for _ in range(num_layers)
        )
        self.v_projectors = nn.ModuleList(
            nn.Linear(width, num_heads * head_dim, bias=bias) for _ in range(num_layers)
        )
        for lin in [*self.k_projectors, *self.v_projectors]:
            nn.init.xavier_uniform_(lin.weight)
            if bias:
                nn.init.zeros_(lin.bias)

    def forward(self, tokens: torch.Tensor, g: int) -> tuple[torch.Tensor, torch.Tensor]:
        B, T, _ = tokens.shape
        x = self.norm(tokens)
        k = self.k_projectors[g](x).view(B, T, self.num_heads, self.head_dim).transpose(1, 2)
        v = self.v_projectors[g](x).view(B, T, self.num_heads, self.head_dim).transpose(1, 2)
        return k, v


class DepthBranch(nn.Module):
    """Trainable part of the depth pathway: a TokenMerging2D per guided layer and the K/V projector."""

    def __init__(
        self, feature_dim: int, width: int, num_layers: int, num_heads: int, head_dim: int, grid: int
    ):
        super().__init__()
        self.mergers = nn.ModuleList(TokenMerging2D(feature_dim, width, grid) for _ in range(num_layers))
        self.kv = DepthKVProjector(width, num_layers, num_heads, head_dim)

    def forward(self, feats: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Depth features [B, C, h, w] -> per guided layer (k, v), each [B, N, Td, H]."""
        return [self.kv(merge(feats), g) for g, merge in enumerate(self.mergers)]


def stack_layer_features(feats: list[torch.Tensor]) -> torch.Tensor:
    """Per-layer token features, G x [B, P, C] on a square patch grid, as one map [B, G*C, g, g]: channels of
    layer i are i*C..(i+1)*C-1, so per-channel statistics and noise mixing treat every layer's channels apart."""
    B, P, C = feats[0].shape
    g = int(round(P**0.5))
    return torch.cat([f.transpose(1, 2).reshape(B, C, g, g) for f in feats], 1)


def split_layer_features(stacked: torch.Tensor, groups: int) -> list[torch.Tensor]:
    """Inverse of `stack_layer_features`: [B, G*C, g, g] -> G x [B, g*g, C] (patch = row * g + col)."""
    B, GC, g, _ = stacked.shape
    return [x.reshape(B, GC // groups, g * g).transpose(1, 2) for x in stacked.chunk(groups, 1)]


def channel_stats(feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std of features [B, C, h, w] over batch and positions (detached)."""
    feats = feats.detach()
    return feats.mean(dim=(0, 2, 3)), feats.std(dim=(0, 2, 3))


def mix_with_noise(
    feats: torch.Tensor,
    delta: float,
    seed: int,
    mean: torch.Tensor | None = None,
    std: torch.Tensor | None = None,
) -> torch.Tensor:
    """f~ = delta*f + (1-delta)*eps, eps ~ N(mean_c, std_c^2) per channel c (paper appendix, depth ablation).
    Without given statistics they are measured on this batch (over batch and positions, detached)."""
    if not 0.0 <= delta <= 1.0:
        raise ValueError(f"depth mix delta must be in [0, 1], got {delta}")
    if delta == 1.0:
        return feats
    if mean is None or std is None:
        mean, std = channel_stats(feats)
    gen = torch.Generator().manual_seed(seed)  # on the CPU: the same noise on every device
    eps = torch.randn(feats.shape, generator=gen, dtype=feats.dtype).to(feats.device)
    eps = eps * std.to(feats)[None, :, None, None] + mean.to(feats)[None, :, None, None]
    if delta == 0.0:
        return eps
    return delta * feats + (1.0 - delta) * eps
