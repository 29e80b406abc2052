"""GuidedVLA's guided heads in the action expert (paper Algorithm 1, appendix "head adapter").

A guided layer's `self_attn` becomes a `ControlAttention`: the pretrained attention (`origin`, the main branch)
plus a factor branch (`object_branch`, initialised as a copy of the main branch; with the head-wise gate its
q_proj is widened by one gate logit per head), fused by a zero-initialised linear (`zero_conv`), so a GuidedVLA
model made from a pi0 model starts with pi0's exact outputs. Names follow the public GuidedVLA code
(notes/pi0-reference.md §5.2) so such checkpoints load. In the branch:
  object heads  attend the joint keys; their action-query mass inside the object mask is supervised;
  skill heads   attend the joint keys; their outputs, pooled, feed the linear skill classifier;
  depth heads   attend only keys/values projected from the frozen depth encoder's tokens;
  free heads    attend the joint keys, unsupervised.
In the "mixture" control every head gets every factor: all heads attend [joint keys | depth keys].

Axes: B batch, N heads, Q suffix queries, S joint keys, Td depth tokens, H head dim, D expert width.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from guidedvla.config import Fusion, GemmaConfig
from guidedvla.model.gemma import GemmaAttention, eager_probs, expand_kv, sdpa
from guidedvla.model.tap import Site


def attend(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    mask: torch.Tensor | None,
    scale: float,
    site: Site | None,
    heads: tuple[int, ...],
    eager: bool = False,
    field: str = "pattern",
    split_at: int | None = None,
) -> torch.Tensor:
    """Attention of queries q [B, n, Q, H] (global head indices `heads`) over k/v [B, G, S, H].

    All heads run fused (SDPA) unless `eager`; heads a site needs probabilities for are recomputed eagerly
    beside it, and only heads whose probabilities were edited take the eager output. With `split_at`, the key
    axis is [joint | depth] and the probabilities are recorded as `pattern` and `depth_pattern`."""
    n = q.shape[1]
    if eager:
        probs = eager_probs(q, k, mask, scale)
        if site is not None:
            _edit_and_record(site, probs, heads, mask, field, split_at)
        return torch.matmul(probs, expand_kv(v, n))
    out = sdpa(q, k, v, mask, scale)
    if site is None:
        return out
    joint, depth = field == "pattern" or split_at is not None, field != "pattern" or split_at is not None
    need = site.prob_heads(heads, joint=joint, depth=depth)
    if not need:
        return out
    rows = [heads.index(h) for h in need]
    kk = k if k.shape[1] == 1 else expand_kv(k, n)[:, rows]
    vv = v if v.shape[1] == 1 else expand_kv(v, n)[:, rows]
    probs = eager_probs(q[:, rows], kk, mask, scale)
    if _edit_and_record(site, probs, tuple(need), mask, field, split_at):
        index = torch.tensor(rows)
        out = out.index_copy(1, index, torch.matmul(probs, vv))
    return out


def _edit_and_record(site: Site, probs, prob_heads, mask, field: str, split_at: int | None) -> bool:
    """Apply probability edits (clamps, joint keys only) in place, then record. Returns whether probs changed."""
    if split_at is None:
        changed = site.edit_probs(probs, prob_heads, mask) if field == "pattern" else False
        site.put_pattern(probs, prob_heads, field)
        return changed
    joint_mask = None if mask is None else mask[..., :split_at]
    joint = probs[..., :split_at]
    changed = site.edit_probs(joint, prob_heads, joint_mask)
    if changed:
        probs[..., :split_at] = joint
    site.put_pattern(probs[..., :split_at], prob_heads, "pattern")
    site.put_pattern(probs[..., split_at:], prob_heads, "depth_pattern")
    return changed


class ControlAttention(nn.Module):
    """Dual-path attention of a guided expert layer: origin (pretrained) + zero-fused factor branch."""

    def __init__(self, origin: nn.Module, cfg: GemmaConfig, fusion: Fusion, headwise_gate: bool):
        super().__init__()
        self.origin = origin
        self.fusion, self.headwise_gate = fusion, headwise_gate
        self.num_heads = cfg.num_heads
        self.object_branch = GemmaAttention(cfg, extra_q=cfg.num_heads if headwise_gate else 0)
        with torch.no_grad():
            # the branch starts as a copy of the pretrained attention; gate logits start at 0
            nq = cfg.num_heads * cfg.head_dim
            self.object_branch.q_proj.weight.zero_()
            self.object_branch.q_proj.weight[:nq].copy_(origin.q_proj.weight)
            for name in ("k_proj", "v_proj", "o_proj"):
                getattr(self.object_branch, name).weight.copy_(getattr(origin, name).weight)
        if fusion == "zero_linear":
            self.zero_conv = nn.Linear(cfg.width, cfg.width)
            nn.init.zeros_(self.zero_conv.weight)
            nn.init.zeros_(self.zero_conv.bias)
        elif fusion == "tanh_gate":
            self.fusion_gate = nn.Parameter(torch.zeros(()))
        elif fusion != "add":
            raise ValueError(f"unknown fusion {fusion!r}")

    def gate_heads(self, heads_out: torch.Tensor, gate_logits: torch.Tensor) -> torch.Tensor:
        """Head-wise gate: each branch head's output scaled by sigmoid(its gate logit) per query."""
        if not self.headwise_gate:
            return heads_out
        return heads_out * torch.sigmoid(gate_logits).transpose(1, 2)[..., None]  # [B, N, Q, 1]

    def fuse(self, main: torch.Tensor, branch: torch.Tensor) -> torch.Tensor:
        if self.fusion == "zero_linear":
            return main + self.zero_conv(branch)
        if self.fusion == "tanh_gate":
            return main + torch.tanh(self.fusion_gate) * branch
        return main + branch


def make_guided(attn: nn.Module, cfg: GemmaConfig, fusion: Fusion, headwise_gate: bool) -> ControlAttention:
    return ControlAttention(copy.deepcopy(attn), cfg, fusion, headwise_gate)
