"""GuidedVLA's losses: object grounding (or its ablations: clamped mass, Gaussian-prior KL), skill KL, and the
soft-accuracy control loss of the factor-quality ablation; `GuidanceConfig` selects among them.

Total loss = L_FM + lambda_obj * L_object + lambda_skill * L_skill (paper eq. total_loss); the depth head has no
loss (it is a structural constraint). Axes: B batch, n heads, Q suffix queries (pi0: row 0 the state), S joint keys,
V cameras, P patches per camera, K skill classes.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from guidedvla.capture import KeyLayout
from guidedvla.config import GuidanceConfig
from guidedvla.observation import GuidanceTargets


def object_key_mask(object_maps: torch.Tensor, object_valid: torch.Tensor, num_keys: int) -> torch.Tensor:
    """Target weights M [B, S] on the joint key axis: each image key's object-map value on valid views (1 on the
    labelled patches of a binary map, the paper's M), 0 on every other key. Soft maps keep their values as
    weights, as the official `_build_object_key_weights` does."""
    B, V, P = object_maps.shape
    M = object_maps.to(torch.float32) * object_valid[:, :, None].to(torch.float32)
    keys = torch.zeros(B, num_keys, dtype=torch.float32, device=object_maps.device)
    keys[:, : V * P] = M.reshape(B, V * P)
    return keys


def object_mass(probs: torch.Tensor, key_mask: torch.Tensor, layout: KeyLayout) -> torch.Tensor:
    """m_{b,t} = sum_k mean_h P[b,h,t,k] M[b,k] over the action queries: [B, A] (paper, object mass)."""
    rows = layout.action_rows
    mean_heads = probs[:, :, rows, : key_mask.shape[1]].float().mean(dim=1)  # [B, A, S]
    return (mean_heads * key_mask[:, None, :]).sum(-1)


def _masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    weights = valid[:, None].to(values.dtype).expand_as(values)
    return (values * weights).sum() / (weights.sum() + 1e-9)


def object_grounding_loss(
    probs: torch.Tensor, key_mask: torch.Tensor, layout: KeyLayout, eps: float = 1e-6
) -> torch.Tensor:
    """Paper eq. grounding_loss: -mean over valid samples and action queries of log(max(m, eps)). A sample with
    no labelled object patch (v_b = 0) does not count."""
    m = object_mass(probs, key_mask, layout)
    valid = key_mask.amax(-1) > 0
    return _masked_mean(-torch.log(m.clamp_min(eps)), valid)


def smooth_l1(x: torch.Tensor, target: float, beta: float) -> torch.Tensor:
    """0.5 (x - target)^2 / beta if |x - target| < beta else |x - target| - 0.5 beta (paper appendix)."""
    return F.smooth_l1_loss(x, torch.full_like(x, target), reduction="none", beta=beta)


def object_clamped_loss(
    probs: torch.Tensor, key_mask: torch.Tensor, layout: KeyLayout, alpha: float, beta: float = 0.05
) -> torch.Tensor:
    """Factor-quality ablation: drive the object mass m to the target alpha with smooth-L1 (beta = 0.05)."""
    m = object_mass(probs, key_mask, layout)
    return _masked_mean(smooth_l1(m, alpha, beta), key_mask.sum(-1) > 0)


def gaussian_prior(
    object_maps: torch.Tensor, object_valid: torch.Tensor, grid: int, sigma: float
) -> torch.Tensor:
    """The paper's rejected alternative target: a 2D Gaussian (std `sigma` patches) at each valid view's mask
    centroid, normalised over all views and patches: [B, V, P] (rows without any valid view are all zero)."""
    B, V, P = object_maps.shape
    ys, xs = torch.meshgrid(
        *(torch.arange(grid, dtype=torch.float32, device=object_maps.device),) * 2, indexing="ij"
    )
    ys, xs = ys.reshape(-1), xs.reshape(-1)
    w = object_maps.float() * object_valid[..., None].float()
    total = w.sum(-1, keepdim=True)
    cy = (w * ys).sum(-1, keepdim=True) / total.clamp_min(1e-9)
    cx = (w * xs).sum(-1, keepdim=True) / total.clamp_min(1e-9)
    g = torch.exp(-((ys - cy) ** 2 + (xs - cx) ** 2) / (2 * sigma**2)) * (total > 0)
    return g / g.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)


def object_gaussian_kl(
    probs: torch.Tensor, prior: torch.Tensor, layout: KeyLayout, eps: float = 1e-6
) -> torch.Tensor:
    """KL(G || A) over image keys per action query, averaged (paper appendix, object-head ablation)."""
    rows = layout.action_rows
    B, V, P = prior.shape
    A = probs[:, :, rows, : V * P].float().mean(1)  # [B, A, V*P]
    G = prior.reshape(B, 1, V * P)
    kl = (G * (torch.log(G.clamp_min(1e-12)) - torch.log(A.clamp_min(eps)))).sum(-1)  # [B, A]
    return _masked_mean(kl, prior.reshape(B, -1).sum(-1) > 0)


def skill_kl_loss(logits: torch.Tensor, soft_labels: torch.Tensor) -> torch.Tensor:
    """Paper eq. skill_loss: KL(y || softmax(W f + b)), batchmean."""
    return F.kl_div(F.log_softmax(logits.float(), -1), soft_labels.float(), reduction="batchmean")


def soft_accuracy(logits: torch.Tensor, soft_labels: torch.Tensor) -> torch.Tensor:
    """S = mean_i p_i(y_i); with soft labels the probability given to the label distribution, sum_k y_k p_k
    (equal to p(y) for one-hot labels)."""
    return (F.softmax(logits.float(), -1) * soft_labels.float()).sum(-1).mean()


def skill_control_loss(logits: torch.Tensor, soft_labels: torch.Tensor, gamma: float, beta: float = 0.02):
    """Factor-quality ablation: smooth-L1 of the soft accuracy S to the target gamma (beta = 0.02)."""
    return smooth_l1(soft_accuracy(logits, soft_labels)[None], gamma, beta)[0]


@dataclasses.dataclass
class LossTerms:
    total: torch.Tensor
    fm: torch.Tensor
    object: torch.Tensor | None = None
    skill: torch.Tensor | None = None
    skill_control: torch.Tensor | None = None
    object_mass: torch.Tensor | None = None  # mean mass inside the mask over valid samples (a metric)
    skill_soft_accuracy: torch.Tensor | None = None

    def scalars(self) -> dict[str, float]:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {k: float(v.detach()) for k, v in values.items() if v is not None}


def flow_matching_loss(
    per_element: torch.Tensor, action_dims: int | None = None, action_is_pad: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean of the per-element loss over the real action dims and the non-padded chunk steps."""
    loss = per_element if action_dims is None else per_element[..., :action_dims]
    if action_is_pad is None:
        return loss.mean()
    keep = (~action_is_pad)[..., None].to(loss.dtype)
    return (loss * keep).sum() / (keep.sum() * loss.shape[-1]).clamp_min(1)


def guidance_loss(
    out,
    targets: GuidanceTargets | None,
    guidance: GuidanceConfig,
    layout: KeyLayout,
    fm: torch.Tensor,
) -> LossTerms:
    """Combine the flow-matching loss with the guided heads' losses of a `ForwardOutput`."""
    terms = LossTerms(total=fm, fm=fm)
    if targets is None or not guidance.enabled:
        return terms
    total = fm
    if guidance.uses_object and out.object_probs and targets.object_maps is not None:
        keys = object_key_mask(targets.object_maps, targets.object_valid, layout.num_keys)
        layers = sorted(out.object_probs)
        if guidance.object_loss == "clamped":
            per_layer = [
                object_clamped_loss(out.object_probs[i], keys, layout, guidance.object_alpha) for i in layers
            ]
        elif guidance.object_loss == "gaussian_kl":
            grid = math.isqrt(layout.tokens_per_view)
            prior = gaussian_prior(targets.object_maps, targets.object_valid, grid, guidance.object_sigma)
            per_layer = [
                object_gaussian_kl(out.object_probs[i], prior, layout, guidance.object_eps) for i in layers
            ]
        else:
            per_layer = [
                object_grounding_loss(out.object_probs[i], keys, layout, guidance.object_eps) for i in layers
            ]
        terms.object = torch.stack(per_layer).mean()  # averaged over guided layers (paper appendix)
        valid = keys.sum(-1) > 0
        with torch.no_grad():
            masses = torch.stack([object_mass(out.object_probs[i], keys, layout) for i in layers]).mean(0)
            terms.object_mass = _masked_mean(masses, valid)
        total = total + guidance.object_weight * terms.object
    if guidance.uses_skill and out.skill_logits is not None and targets.skill_soft is not None:
        terms.skill = skill_kl_loss(out.skill_logits, targets.skill_soft)
        terms.skill_soft_accuracy = soft_accuracy(out.skill_logits, targets.skill_soft).detach()
        total = total + guidance.skill_weight * terms.skill
        if guidance.skill_control_gamma is not None:
            terms.skill_control = skill_control_loss(
                out.skill_logits, targets.skill_soft, guidance.skill_control_gamma
            )
            total = total + guidance.skill_weight * guidance.skill_control_weight * terms.skill_control
    terms.total = total
    return terms


def training_loss(
    model,
    obs,
    actions: torch.Tensor,
    targets: GuidanceTargets | None = None,
    action_dims: int | None = None,
    action_is_pad: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
    time: torch.Tensor | None = None,
) -> LossTerms:
    """One training objective evaluation of a pi0 / GuidedVLA model on a batch."""
    out = model(obs, actions, noise, time, guidance_losses=targets is not None and model.guidance.enabled)
    fm = flow_matching_loss(out.loss, action_dims, action_is_pad)
    return guidance_loss(out, targets, model.guidance, model.key_layout(), fm)
