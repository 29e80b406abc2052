"""GuidedVLA's guided heads in the action expert (paper Algorithm 1, appendix "head adapter").

A guided layer's `self_attn` (every expert layer's, with `control_layers="all"`) becomes a `ControlAttention`: the
pretrained attention (`origin`, the main branch) plus a factor branch (`object_branch`, initialised as a copy of
the main branch or, as the public code does, at random; with the head-wise gate its q_proj is widened by one gate
logit per head), fused by a zero-initialised linear (`zero_conv`), so a GuidedVLA model made from a pi0 model
starts with pi0's exact outputs. Names follow the public GuidedVLA code
(notes/pi0-reference.md §5.2) so such checkpoints load. Head roles (in the branch, or for object and skill in
the origin where `GuidanceConfig.object_reads` / `skill_reads` say "origin", as the official config does):
  object heads  attend the joint keys; their action-query mass inside the object mask is supervised;
  skill heads   attend the joint keys; their outputs, pooled, feed the linear skill classifier;
  depth heads   (branch, guided layers) attend only keys/values projected from the frozen depth encoder's tokens;
  free heads    attend the joint keys, unsupervised.
In the "mixture" control every head gets every factor: all heads attend [joint keys | depth keys]. The attention
itself is computed in `guidedvla.model.attention`; this module holds the branch's weights, gate and fusion.

Axes: B batch, N heads, Q suffix queries, D expert width.
"""

from __future__ import annotations

import torch
from torch import nn

from guidedvla.config import BranchInit, Fusion, GemmaConfig
from guidedvla.model.gemma import GemmaAttention


class ControlAttention(nn.Module):
    """Dual-path attention of a guided expert layer: origin (pretrained) + zero-fused factor branch."""

    def __init__(
        self,
        origin: nn.Module,
        cfg: GemmaConfig,
        fusion: Fusion,
        headwise_gate: bool,
        branch_init: BranchInit = "copy",
    ):
        super().__init__()
        self.origin = origin
        self.fusion, self.headwise_gate = fusion, headwise_gate
        self.object_branch = GemmaAttention(cfg, extra_q=cfg.num_heads if headwise_gate else 0)
        with torch.no_grad():
            if branch_init == "random":
                # the public GuidedVLA code: fresh projections N(0, 0.02^2), gate rows included
                for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
                    nn.init.normal_(getattr(self.object_branch, name).weight, std=0.02)
            else:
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
