"""Capture-aware attention of the action expert: every expert layer's heads go through `attend`.

Axes: B batch, n query heads of one call (their global head indices are `heads`), G kv heads (1, or n), Q suffix
queries, S keys, S_j joint keys [prefix | suffix], Td depth tokens, H head dim.

One call runs one of three ways, picked by `attend`:
  fused         SDPA for every head: the path of an uninstrumented model (no Site);
  fused + probs SDPA for every head, and the heads whose probabilities the Site needs (captures, clamps,
                losses) recomputed eagerly beside it; when an edit (a clamp) changed any of them, those
                recomputed heads take the eager output, else the SDPA output stands, so a capture alone never
                changes the output;
  eager         every softmax explicit, as the reference computes it (`attn_impl = "eager"`).
A call's keys are joint keys, depth tokens, or both (`[joint | depth]`, the mixture control); `depth_keys` says how
many trailing keys are depth tokens. Probabilities over joint keys are the `pattern` (clamps edit them, the
object loss reads them); over depth tokens, the `depth_pattern`.

A compacted prefix (`Pi0Model.encode_prefix(compact=True)`) leaves out keys no row attends; `keys` then gives each
joint key's index in the full layout (`KeyLayout`), and the Site sees probabilities and mask scattered back to it
(exactly 0 and blocked at the left-out keys, as the full prefix gives them), so records, clamps and losses read
the full layout.
"""

from __future__ import annotations

import torch

from guidedvla.model.gemma import MASK_VALUE, eager_probs, expand_kv, sdpa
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
    depth_keys: int = 0,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-head outputs [B, n, Q, H] of queries q [B, n, Q, H] over k/v [B, G, S, H] (mask additive
    [B, 1, Q, S]), with the probabilities `site` asks for computed, edited and recorded. keys: the full-layout
    index of each joint key [S - depth_keys] of a compacted prefix, or None."""
    if eager:
        return eager_attention(q, k, v, mask, scale, site, heads, depth_keys, keys)
    if site is None:
        return sdpa(q, k, v, mask, scale)
    return fused_attention_with_probs(q, k, v, mask, scale, site, heads, depth_keys, keys)


def eager_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    mask: torch.Tensor | None,
    scale: float,
    site: Site | None,
    heads: tuple[int, ...],
    depth_keys: int = 0,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """Every head's probabilities explicit; edits apply before the values are read."""
    probs = eager_probs(q, k, mask, scale)  # [B, n, Q, S]
    if site is not None:
        edit_and_record(site, probs, heads, mask, depth_keys, keys)
    return torch.matmul(probs, expand_kv(v, q.shape[1]))


def fused_attention_with_probs(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    mask: torch.Tensor | None,
    scale: float,
    site: Site,
    heads: tuple[int, ...],
    depth_keys: int = 0,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """SDPA for every head; the heads `site` needs probabilities for are recomputed eagerly beside it."""
    out = sdpa(q, k, v, mask, scale)  # [B, n, Q, H]
    need = site.prob_heads(heads, joint=depth_keys < k.shape[2], depth=depth_keys > 0)
    if not need:
        return out
    rows = [heads.index(h) for h in need]
    n = q.shape[1]
    # one kv head broadcasts over the query heads as it is; otherwise take the needed heads' own k/v
    k_rows = k if k.shape[1] == 1 else expand_kv(k, n)[:, rows]
    v_rows = v if v.shape[1] == 1 else expand_kv(v, n)[:, rows]
    probs = eager_probs(q[:, rows], k_rows, mask, scale)  # [B, len(need), Q, S]
    if edit_and_record(site, probs, need, mask, depth_keys, keys):
        out = out.index_copy(1, torch.tensor(rows, device=out.device), torch.matmul(probs, v_rows))
    return out


def edit_and_record(
    site: Site,
    probs: torch.Tensor,
    heads: tuple[int, ...],
    mask: torch.Tensor | None,
    depth_keys: int,
    keys: torch.Tensor | None = None,
) -> bool:
    """Clamp the joint keys' probabilities of probs [B, n, Q, S] in place, then hand the joint and depth blocks
    to the site (the joint block in the full key layout when `keys` maps a compacted one). Returns whether any
    probability changed."""
    num_joint = probs.shape[-1] - depth_keys
    changed = False
    if num_joint:
        joint = probs[..., :num_joint]  # a view: edits land in probs
        joint_mask = None if mask is None else mask[..., :num_joint]
        if keys is not None:
            joint, joint_mask = full_layout(joint, joint_mask, keys, site.layout.num_keys)
        changed = site.edit_probs(joint, heads, joint_mask)
        site.put_pattern(joint, heads, "pattern")
        if keys is not None and changed:
            probs[..., :num_joint] = joint[..., keys]
    if depth_keys:
        site.put_pattern(probs[..., num_joint:], heads, "depth_pattern")
    return changed


def full_layout(
    probs: torch.Tensor, mask: torch.Tensor | None, keys: torch.Tensor, num_keys: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Probabilities [..., S_c] and additive mask [..., S_c] over compacted joint keys -> [..., num_keys] in the
    full layout: the left-out keys get probability 0 and MASK_VALUE, what the full prefix gives them."""
    full = probs.new_zeros(*probs.shape[:-1], num_keys)
    full[..., keys] = probs
    if mask is None:
        return full, None
    full_mask = mask.new_full((*mask.shape[:-1], num_keys), MASK_VALUE)
    full_mask[..., keys] = mask
    return full, full_mask


def attend_joint_and_depth(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    depth_kv: tuple[torch.Tensor, torch.Tensor],
    mask: torch.Tensor,
    scale: float,
    site: Site | None,
    eager: bool = False,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mixture control: every head attends [joint keys | depth tokens] in one softmax.

    k/v [B, G, S_j, H]; depth_kv per-head (k, v) [B, n, Td, H]; mask [B, 1, Q, S_j] (depth tokens always
    visible)."""
    depth_k, depth_v = depth_kv
    n, num_depth = q.shape[1], depth_k.shape[2]
    key_states = torch.cat([expand_kv(k, n), depth_k], 2)
    values = torch.cat([expand_kv(v, n), depth_v], 2)
    full_mask = torch.cat([mask, mask.new_zeros(*mask.shape[:3], num_depth)], -1)
    return attend(q, key_states, values, full_mask, scale, site, tuple(range(n)), eager, num_depth, keys)


def attend_depth_heads_apart(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    depth_kv: tuple[torch.Tensor, torch.Tensor],
    mask: torch.Tensor,
    scale: float,
    site: Site | None,
    depth_heads: tuple[int, ...],
    eager: bool = False,
    keys: torch.Tensor | None = None,
) -> torch.Tensor:
    """GuidedVLA's branch: the depth heads attend only the depth tokens, every other head the joint keys.

    Shapes as `attend_joint_and_depth`; returns all n heads' outputs in head order."""
    depth_k, depth_v = depth_kv
    all_heads = tuple(range(q.shape[1]))
    joint_heads = tuple(h for h in all_heads if h not in depth_heads)
    joint = attend(q[:, list(joint_heads)], k, v, mask, scale, site, joint_heads, eager, keys=keys)
    rows = list(depth_heads)
    depth_q, depth_k, depth_v = q[:, rows], depth_k[:, rows], depth_v[:, rows]
    # depth tokens are always visible: no mask
    depth = attend(
        depth_q, depth_k, depth_v, None, scale, site, depth_heads, eager, depth_keys=depth_k.shape[2]
    )
    order = torch.tensor([(joint_heads + depth_heads).index(h) for h in all_heads], device=q.device)
    return torch.cat([joint, depth], 1)[:, order]
