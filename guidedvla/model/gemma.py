"""Gemma streams of pi0: the PaliGemma language model (prefix) and the action expert (suffix).

Axis alphabet: B batch, T query tokens, S key tokens, D width, N query heads, G kv heads, H head dim.
Module names follow HF Gemma / openpi (`layers.{i}.self_attn.q_proj`, `mlp.gate_proj`, `input_layernorm`), so
openpi and lerobot state_dicts load unchanged (notes/pi0-reference.md §3).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from guidedvla.config import GemmaConfig

# lerobot OPENPI_ATTENTION_MASK_VALUE: finite, so a fully-masked query row (a padded prefix token) gets a uniform
# softmax instead of NaN, and blocked keys get probability exactly 0.
MASK_VALUE = -2.3819763e38


class RMSNorm(nn.Module):
    """Gemma RMSNorm: y = x * rsqrt(mean(x^2) + eps) * (1 + w), computed in float32 (openpi GemmaRMSNorm)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * (1.0 + self.weight.float())).to(x.dtype)


class AdaRMSNorm(nn.Module):
    """pi0.5's adaptive RMSNorm of the action expert: `dense` maps the time condition [B, D] to [scale | shift |
    gate] [B, 3D]; y = x * rsqrt(mean(x^2) + eps) * (1 + scale) + shift in float32, no learned weight; the gate
    scales the residual branch (lerobot `PiGemmaRMSNorm`, `_gated_residual`)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)  # lerobot's init: the modulation starts independent of the time

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, T, D], cond [B, D] -> (normed x [B, T, D], gate [B, 1, D])."""
        scale, shift, gate = self.dense(cond)[:, None].chunk(3, dim=-1)
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * (1.0 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def norm(layer_norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None):
    """(normed x, residual gate or None): a plain RMSNorm, or pi0.5's adaptive one with the time condition."""
    if isinstance(layer_norm, AdaRMSNorm):
        return layer_norm(x, cond)
    return layer_norm(x), None


def gated_residual(x: torch.Tensor, y: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    """x + y, or x + y * gate under an adaptive norm (the gate used raw: no 1 +, no activation)."""
    return x + y if gate is None else x + y * gate


class GemmaMLP(nn.Module):
    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.up_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.down_proj = nn.Linear(cfg.mlp_dim, cfg.width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaAttention(nn.Module):
    """The projections of one attention block; the attention itself is computed by the caller, because in pi0
    the two streams share one softmax over their concatenated keys. `extra_q` widens q_proj (GuidedVLA's
    head-wise gate logits ride on the branch's query projection)."""

    def __init__(self, cfg: GemmaConfig, extra_q: int = 0):
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.width, cfg.num_heads * cfg.head_dim + extra_q, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.num_heads * cfg.head_dim, cfg.width, bias=False)

    def qkv(self, h: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]):
        """h [B, T, D] -> q [B, N, T, H], k/v [B, G, T, H] with RoPE on q and k; plus extra q columns [B, T, E]."""
        B, T, _ = h.shape
        q_all = self.q_proj(h)
        nq = self.num_heads * self.head_dim
        q, extra = q_all[..., :nq], q_all[..., nq:]
        q = q.view(B, T, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(h).view(B, T, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(h).view(B, T, self.num_kv_heads, self.head_dim).transpose(1, 2)
        cos, sin = rope
        return apply_rope(q, cos, sin), apply_rope(k, cos, sin), v, extra

    def out(self, heads: torch.Tensor) -> torch.Tensor:
        """Per-head outputs [B, N, T, H] -> o_proj over the concatenated heads [B, T, D]."""
        B, N, T, H = heads.shape
        return self.o_proj(heads.transpose(1, 2).reshape(B, T, N * H))


def _norm(cfg: GemmaConfig, adaptive: bool) -> nn.Module:
    return AdaRMSNorm(cfg.width, cfg.rms_eps) if adaptive else RMSNorm(cfg.width, cfg.rms_eps)


class GemmaDecoderLayer(nn.Module):
    def __init__(self, cfg: GemmaConfig, adaptive: bool = False):
        super().__init__()
        self.self_attn = GemmaAttention(cfg)
        self.mlp = GemmaMLP(cfg)
        self.input_layernorm = _norm(cfg, adaptive)
        self.post_attention_layernorm = _norm(cfg, adaptive)


class GemmaModel(nn.Module):
    """`embed_tokens` (LM only; the expert's is None as in openpi), the layers and the final norm; `adaptive`:
    every norm is pi0.5's time-conditioned AdaRMSNorm (its action expert)."""

    def __init__(self, cfg: GemmaConfig, vocab_size: int | None, adaptive: bool = False):
        super().__init__()
        self.embed_tokens = nn.Embedding(vocab_size, cfg.width) if vocab_size else None
        self.layers = nn.ModuleList(GemmaDecoderLayer(cfg, adaptive) for _ in range(cfg.depth))
        self.norm = _norm(cfg, adaptive)


class GemmaForCausalLM(nn.Module):
    """State-dict container for the expert: `model.*` plus an `lm_head` that pi0 never uses but stores."""

    def __init__(self, cfg: GemmaConfig, vocab_size: int, adaptive: bool = False):
        super().__init__()
        self.model = GemmaModel(cfg, vocab_size=None, adaptive=adaptive)
        self.lm_head = nn.Linear(cfg.width, vocab_size, bias=False)


def rope_tables(positions: torch.Tensor, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin [B, T, H] for integer positions [B, T] (HF Gemma rotary embedding, float32)."""
    steps = torch.arange(0, head_dim, 2, dtype=torch.int64, device=positions.device)
    inv_freq = 1.0 / (theta ** (steps.float() / head_dim))
    freqs = (inv_freq[None, :, None] @ positions[:, None, :].float()).transpose(1, 2)  # [B, T, H/2]
    emb = torch.cat((freqs, freqs), dim=-1)
    return emb.cos(), emb.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """HF rotate_half convention on x [B, N, T, H] (equals JAX `_apply_rope` with split halves)."""
    x1, x2 = x[..., : x.shape[-1] // 2], x[..., x.shape[-1] // 2 :]
    rotated = torch.cat((-x2, x1), dim=-1)
    return (x * cos[:, None] + rotated * sin[:, None]).to(x.dtype)


def expand_kv(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """GQA: [B, G, S, H] -> [B, N, S, H] as a broadcast view (openpi repeat_kv, without the copy)."""
    B, G, S, H = x.shape
    if num_heads == G:
        return x
    return x[:, :, None].expand(B, G, num_heads // G, S, H).reshape(B, num_heads, S, H)


def eager_probs(q: torch.Tensor, k: torch.Tensor, mask: torch.Tensor | None, scale: float) -> torch.Tensor:
    """Attention probabilities as the reference computes them: (q k^T) * scale + mask, softmax in float32.

    q [B, n, T, H]; k [B, G, S, H] (G = 1 broadcasts as it is); mask additive [B, 1, T, S] or None -> [B, n, T, S]."""
    if k.shape[1] != 1:
        k = expand_kv(k, q.shape[1])
    logits = torch.matmul(q, k.transpose(-1, -2)) * scale
    if mask is not None:
        logits = logits + mask
    return torch.softmax(logits, dim=-1, dtype=torch.float32).to(q.dtype)


def sdpa(q, k, v, mask, scale: float) -> torch.Tensor:
    """Fused attention; k/v are broadcast from G kv heads to the N query heads."""
    n = q.shape[1]
    if mask is not None:  # SDPA wants an additive mask in the query's dtype (bfloat16 serving)
        mask = mask.to(q.dtype)
    return F.scaled_dot_product_attention(q, expand_kv(k, n), expand_kv(v, n), attn_mask=mask, scale=scale)


def lm_prefix_forward(
    lm: GemmaModel,
    cfg: GemmaConfig,
    x: torch.Tensor,
    mask: torch.Tensor,
    positions: torch.Tensor,
    eager: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Run the PaliGemma LM over the prefix alone (it never attends to the suffix, so this equals the joint
    layer's prefix half). Returns the post-RoPE K/V of every layer, [B, G, P, H]: all the suffix reads, so the
    last layer stops at its K/V (its attention output and MLP would feed nothing)."""
    rope = rope_tables(positions, cfg.head_dim, cfg.rope_theta)
    scale = cfg.head_dim**-0.5
    cache = []
    for i, layer in enumerate(lm.layers):
        h = layer.input_layernorm(x)
        q, k, v, _ = layer.self_attn.qkv(h, rope)
        cache.append((k, v))
        if i == len(lm.layers) - 1:
            break
        if eager:
            heads = torch.matmul(eager_probs(q, k, mask, scale), expand_kv(v, q.shape[1]))
        else:
            heads = sdpa(q, k, v, mask, scale)
        x = x + layer.self_attn.out(heads)
        x = x + layer.mlp(layer.post_attention_layernorm(x))
    return cache


def embed_scale(width: int, dtype: torch.dtype) -> torch.Tensor:
    # openpi: embed_tokens(tokens) * sqrt(width), the scale a float32 scalar tensor
    return torch.tensor(math.sqrt(width), dtype=dtype)
