"""pi0 in plain PyTorch, with GuidedVLA's guided heads and the capture/intervention seam.

Numerics follow notes/pi0-reference.md and reproduce fixtures/pi0_reference (lerobot 0.6.1 `PI0Pytorch`).
Because the prefix (images + language) never attends to the suffix (state + actions), the training forward is
computed exactly like inference: the PaliGemma LM runs over the prefix once, keeping its post-RoPE K/V per layer,
and the action expert runs over the suffix with those K/V prepended, one softmax over [prefix | suffix] keys.

Axes: B batch, V cameras, P prefix tokens, Q suffix tokens (1 state + A actions), A action horizon, D width,
N heads, H head dim, Td depth tokens.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from guidedvla.capture import SKILL, Capture, Intervention, KeyLayout, MixDepth, Record, Trace
from guidedvla.config import GuidanceConfig, Pi0Config
from guidedvla.model.attention import attend, attend_depth_heads_apart, attend_joint_and_depth
from guidedvla.model.da3 import DA3DepthEncoder
from guidedvla.model.depth import (
    DepthBranch,
    DepthKVProjector,
    TinyDepthNet,
    mix_with_noise,
    split_layer_features,
    stack_layer_features,
)
from guidedvla.model.gemma import (
    MASK_VALUE,
    GemmaForCausalLM,
    GemmaModel,
    embed_scale,
    gated_residual,
    lm_prefix_forward,
    norm,
    rope_tables,
)
from guidedvla.model.guidance import ControlAttention
from guidedvla.model.siglip import SiglipVisionTower
from guidedvla.model.tap import Tap
from guidedvla.observation import Observation

# --- pure helpers ----------------------------------------------------------------------------------------------


def create_sinusoidal_pos_embedding(
    time: torch.Tensor, dim: int, min_period: float, max_period: float
) -> torch.Tensor:
    """[B] -> [B, dim]: sin half then cos half, periods log-spaced in [min, max], computed in float64
    (openpi `create_sinusoidal_pos_embedding`)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=time.device)
    period = min_period * (max_period / min_period) ** fraction
    scaling = 1.0 / period * 2 * math.pi
    x = scaling[None, :] * time[:, None].to(torch.float64)
    return torch.cat([torch.sin(x), torch.cos(x)], dim=1).to(time.dtype)


def sample_time(batch_size: int) -> torch.Tensor:
    """t = Beta(1.5, 1) * 0.999 + 0.001, leaning towards t=1 (noise) (openpi `sample_time`)."""
    return torch.distributions.Beta(1.5, 1.0).sample((batch_size,)) * 0.999 + 0.001


def additive_mask(allowed: torch.Tensor) -> torch.Tensor:
    """bool [B, T, S] -> additive [B, 1, T, S] with 0 where allowed and MASK_VALUE elsewhere."""
    return torch.where(allowed[:, None], 0.0, MASK_VALUE).to(torch.float32)


def prefix_attention_mask(prefix_pad: torch.Tensor) -> torch.Tensor:
    """Prefix tokens attend bidirectionally among valid prefix tokens (ar flags all 0)."""
    return additive_mask(prefix_pad[:, None, :] & prefix_pad[:, :, None])


def suffix_attention_mask(prefix_pad: torch.Tensor, suffix_ar: torch.Tensor) -> torch.Tensor:
    """Rows of the suffix queries over [prefix | suffix] keys (big_vision make_attn_mask with c = cumsum(ar)):
    query i sees key j iff c[j] <= c[i] and both are valid. Suffix tokens are always valid."""
    B, P = prefix_pad.shape
    Q = suffix_ar.shape[0]
    device = prefix_pad.device
    pad = torch.cat([prefix_pad, torch.ones(B, Q, dtype=torch.bool, device=device)], dim=1)
    ar = torch.cat([torch.zeros(P, dtype=torch.long, device=device), suffix_ar.to(device).long()])
    c = torch.cumsum(ar, 0)
    allowed = (c[None, :] <= c[P:, None])[None] & pad[:, None, :]
    return additive_mask(allowed)


# --- containers whose only job is the state-dict path ------------------------------------------------------------


class _Projector(nn.Module):
    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim)


class _PaliGemmaModel(nn.Module):
    def __init__(self, cfg: Pi0Config):
        super().__init__()
        self.vision_tower = SiglipVisionTower(cfg.vision)
        self.multi_modal_projector = _Projector(cfg.vision.width, cfg.lm.width)
        self.language_model = GemmaModel(cfg.lm, cfg.vocab_size)


class _PaliGemma(nn.Module):
    def __init__(self, cfg: Pi0Config):
        super().__init__()
        self.model = _PaliGemmaModel(cfg)
        self.lm_head = nn.Linear(cfg.lm.width, cfg.vocab_size, bias=False)
        self.lm_head.weight = self.model.language_model.embed_tokens.weight  # tied, as in openpi


class PaliGemmaWithExpert(nn.Module):
    def __init__(self, cfg: Pi0Config):
        super().__init__()
        self.paligemma = _PaliGemma(cfg)
        # pi0.5: the expert's norms are adaptive (time-conditioned); the LM's stay plain
        self.gemma_expert = GemmaForCausalLM(cfg.expert, cfg.vocab_size, adaptive=cfg.family == "pi05")


@dataclasses.dataclass
class PrefixCache:
    """What the suffix needs from the prefix: per-layer post-RoPE K/V [B, G, P, H], validity, depth K/V. A
    compacted prefix also has `keys`: each joint key's index [P + Q] in the full layout (`KeyLayout`)."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    pad: torch.Tensor  # [B, P]
    depth_kv: list[tuple[torch.Tensor, torch.Tensor]] | None
    keys: torch.Tensor | None = None


@dataclasses.dataclass
class ForwardOutput:
    v_t: torch.Tensor  # [B, A, 32] predicted velocity
    suffix_out: torch.Tensor  # [B, Q, D] expert stream after its final norm
    loss: torch.Tensor | None  # [B, A, 32] per-element flow-matching loss
    object_probs: dict[int, torch.Tensor]  # guided layer -> object heads' probs [B, n_obj, Q, S] (with grad)
    skill_logits: torch.Tensor | None  # [B, K]
    record: Record | None


class Pi0Model(nn.Module):
    """pi0 (openpi / lerobot state-dict names), optionally with GuidedVLA guidance."""

    def __init__(
        self,
        config: Pi0Config,
        guidance: GuidanceConfig | None = None,
        depth_encoder: nn.Module | None = None,
    ):
        super().__init__()
        self.config = config
        self.guidance = guidance if guidance is not None else GuidanceConfig(variant="pi0")
        self.attn_impl = "sdpa"  # or "eager": every softmax explicit, as the reference computes it
        # sample_actions leaves out the prefix tokens no row attends (`encode_prefix(compact=True)`); False: the
        # whole key layout, as before (benchmarks/bench_eval.py measures both)
        self.compact_prefix = True
        # training-time corruption of the depth features (the depth sweep's fine-tuning: fresh noise per batch)
        self.depth_noise: Callable[[torch.Tensor], torch.Tensor] | None = None
        we = config.expert.width
        self.paligemma_with_expert = PaliGemmaWithExpert(config)
        self.action_in_proj = nn.Linear(config.action_dim, we)
        self.action_out_proj = nn.Linear(we, config.action_dim)
        if config.family == "pi05":
            # the time MLP gives the adaRMS condition; the state is text in the prompt
            self.time_mlp_in = nn.Linear(we, we)
            self.time_mlp_out = nn.Linear(we, we)
        else:
            self.state_proj = nn.Linear(config.action_dim, we)
            self.action_time_mlp_in = nn.Linear(2 * we, we)
            self.action_time_mlp_out = nn.Linear(we, we)
        if self.guidance.enabled:
            self._add_guidance(depth_encoder)

    # --- construction --------------------------------------------------------------------------------------

    @property
    def guided_layers(self) -> tuple[int, ...]:
        return self.guidance.layers(self.config.expert.depth)

    @property
    def expert_layers(self) -> nn.ModuleList:
        return self.paligemma_with_expert.gemma_expert.model.layers

    @property
    def control_layers(self) -> tuple[int, ...]:
        """The expert layers carrying a factor branch (the guided ones, or all with `control_layers="all"`)."""
        return self.guidance.control_layer_indices(self.config.expert.depth)

    @property
    def uses_da3(self) -> bool:
        return self.guidance.uses_depth and self.guidance.depth_source == "da3"

    def _add_guidance(self, depth_encoder: nn.Module | None) -> None:
        g, ex = self.guidance, self.config.expert
        for layer_idx in self.control_layers:
            layer = self.expert_layers[layer_idx]
            layer.self_attn = ControlAttention(layer.self_attn, ex, g.fusion, g.headwise_gate, g.branch_init)
        if g.uses_skill:
            self.skill_head = nn.Linear(ex.head_dim, g.skill_num_classes)
        if g.uses_depth and g.depth_source == "da3":
            # the official names: depth_module (frozen DA3 + its token merger), depth_token_proj (K/V projector)
            token_dim = g.depth_token_dim or ex.width
            if len(g.da3.feature_layers) != len(self.guided_layers):
                raise ValueError(
                    f"DA3 feeds one feature layer per guided layer: {len(g.da3.feature_layers)} feature layers "
                    f"for the guided layers {self.guided_layers}"
                )
            if depth_encoder is not None and not isinstance(depth_encoder, DA3DepthEncoder):
                raise ValueError(
                    f"depth_source 'da3' reads a DA3DepthEncoder, not {type(depth_encoder).__name__}"
                )
            self.depth_module = depth_encoder or DA3DepthEncoder(
                g.da3, token_dim, precision=g.depth_precision
            )
            self.depth_module.da3_model.requires_grad_(False).eval()
            self.depth_token_proj = DepthKVProjector(
                token_dim, len(self.guided_layers), ex.num_heads, ex.head_dim, bias=True
            )
        elif g.uses_depth:
            if depth_encoder is None:
                depth_encoder = TinyDepthNet(g.depth_feature_dim)
            self.depth_encoder = depth_encoder.requires_grad_(False).eval()  # frozen, like the paper's DA3
            self.depth_branch = DepthBranch(
                depth_encoder.feature_dim,
                g.depth_token_dim or ex.width,
                len(self.guided_layers),
                ex.num_heads,
                ex.head_dim,
                g.depth_grid,
            )

    @classmethod
    def from_pi0(
        cls, base: Pi0Model, guidance: GuidanceConfig, depth_encoder: nn.Module | None = None
    ) -> Pi0Model:
        """A GuidedVLA model whose main branch is `base` (weights copied); it samples base's actions exactly
        until its branch is trained, because the fusion starts at zero."""
        model = cls(base.config, None)
        model.load_state_dict(base.state_dict())
        model.guidance = guidance
        model.attn_impl, model.compact_prefix = base.attn_impl, base.compact_prefix
        if guidance.enabled:
            model._add_guidance(depth_encoder)
        return model

    def train(self, mode: bool = True) -> Pi0Model:
        super().train(mode)
        if hasattr(self, "depth_encoder"):
            self.depth_encoder.eval()  # stays frozen in eval mode
        if hasattr(self, "depth_module"):
            self.depth_module.da3_model.eval()
        return self

    @property
    def device(self) -> torch.device:
        """Where the weights are (`guidedvla.devices.place_model` moves them)."""
        return self.action_in_proj.weight.device

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype the LM and the action expert compute in (bfloat16 after `place_model(..., "bfloat16")`)."""
        return self.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight.dtype

    def key_layout(self) -> KeyLayout:
        cfg = self.config
        return KeyLayout(
            cfg.num_cameras, cfg.tokens_per_view, cfg.max_token_len, cfg.action_horizon, cfg.state_token
        )

    # --- prefix --------------------------------------------------------------------------------------------

    def embed_prefix(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """[camera 0 tokens, ..., camera V-1 tokens, language tokens] -> embeddings [B, P, D] and validity [B, P].
        Image tokens are SigLIP + projector with no scaling; language tokens are embed * sqrt(width). A camera
        masked for the whole batch is not encoded (its tokens are never attended). On the model's device."""
        obs = obs.to(self.device)
        cfg = self.config
        B, V = obs.images.shape[:2]
        if cfg.num_cameras != V:
            raise ValueError(f"observation has {V} cameras, the model expects {cfg.num_cameras}")
        pali = self.paligemma_with_expert.paligemma.model
        tokens, pads = [], []
        for v in range(V):
            present = obs.image_masks[:, v]
            if present.any():
                img = pali.multi_modal_projector.linear(pali.vision_tower(obs.images[:, v]))
            else:
                img = torch.zeros(
                    B, cfg.tokens_per_view, cfg.lm.width, dtype=self.compute_dtype, device=obs.images.device
                )
            tokens.append(img)
            pads.append(present[:, None].expand(B, cfg.tokens_per_view))
        lm = pali.language_model
        lang = lm.embed_tokens(obs.tokens)
        tokens.append(lang * embed_scale(cfg.lm.width, lang.dtype))
        pads.append(obs.token_masks)
        return torch.cat(tokens, dim=1), torch.cat(pads, dim=1)

    def encode_prefix(
        self, obs: Observation, intervene: Sequence[Intervention] = (), compact: bool = False
    ) -> PrefixCache:
        """Prefix K/V of every layer (computed once per observation) and the depth heads' K/V, on the model's
        device (the observation may be anywhere).

        compact: leave out the prefix tokens invalid in every row (a camera masked for the whole batch,
        language pad past the longest prompt). Equal up to float32 rounding: masked keys get probability
        exactly 0 and positions count valid tokens only. The cache's `keys` maps its key axis back to the full
        layout, so captures and clamps see the full layout's shapes (guidedvla.model.attention)."""
        obs = obs.to(self.device)
        embs, pad = self.embed_prefix(obs)
        positions = torch.cumsum(pad.long(), dim=1) - 1
        keys = None
        keep = pad.any(0)
        if compact and keep.any() and not keep.all():
            embs, pad, positions = embs[:, keep], pad[:, keep], positions[:, keep]
            P, Q = keep.numel(), self.key_layout().suffix_len
            keys = torch.cat([keep.nonzero()[:, 0], torch.arange(P, P + Q, device=keep.device)])
        kv = lm_prefix_forward(
            self.paligemma_with_expert.paligemma.model.language_model,
            self.config.lm,
            embs,
            prefix_attention_mask(pad),
            positions,
            eager=self.attn_impl == "eager",
        )
        return PrefixCache(kv=kv, pad=pad, depth_kv=self.depth_kv(obs, intervene), keys=keys)

    def depth_features(self, obs: Observation) -> torch.Tensor:
        """Frozen depth encoder on the primary camera (camera 0): [B, C, h, w]. DA3's per-layer features are
        stacked on the channel axis (`stack_layer_features`), so the noise mixing and its per-channel
        statistics work on them unchanged. On the model's device."""
        images = obs.images[:, 0].to(self.device)
        with torch.no_grad():
            if self.uses_da3:
                return stack_layer_features(self.depth_module.features(images))
            return self.depth_encoder.features(images)

    def depth_kv(self, obs: Observation, intervene: Sequence[Intervention] = ()):
        if not self.guidance.uses_depth:
            return None
        feats = self.depth_features(obs)
        if self.depth_noise is not None:
            feats = self.depth_noise(feats)
        mix = next((i for i in intervene if isinstance(i, MixDepth)), None)
        if mix is not None:
            feats = mix_with_noise(feats, mix.delta, mix.seed, mix.mean, mix.std)
        if self.uses_da3:
            tokens = self.depth_module.merge(split_layer_features(feats, len(self.guided_layers)))
            kv = [self.depth_token_proj(t, g) for g, t in enumerate(tokens)]
        else:
            kv = self.depth_branch(feats)
        # the depth pathway stays float32 (guidedvla.devices); its K/V meet the expert in the expert's dtype
        return [(k.to(self.compute_dtype), v.to(self.compute_dtype)) for k, v in kv]

    # --- suffix --------------------------------------------------------------------------------------------

    def embed_suffix(self, state: torch.Tensor, x_t: torch.Tensor, time: torch.Tensor):
        """The suffix tokens [B, Q, D], their ar flags [Q] and the time condition of the expert's norms.

        pi0: [state token, action tokens fused with the time embedding], condition None. pi0.5: the action
        tokens alone (action_in_proj), condition silu(time_mlp_out(silu(time_mlp_in(time embedding)))) [B, D]."""
        cfg = self.config
        action_emb = self.action_in_proj(x_t)
        time_emb = create_sinusoidal_pos_embedding(time, cfg.expert.width, cfg.min_period, cfg.max_period)
        time_emb = time_emb.to(action_emb.dtype)
        if cfg.family == "pi05":
            cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
            ar = torch.zeros(cfg.action_horizon, dtype=torch.bool, device=x_t.device)
            ar[0] = True  # the actions open one block after the prefix
            return action_emb, ar, cond
        state_emb = self.state_proj(state)[:, None]
        time_emb = time_emb[:, None].expand_as(action_emb)
        action_time = self.action_time_mlp_out(
            F.silu(self.action_time_mlp_in(torch.cat([action_emb, time_emb], -1)))
        )
        # the state token and the first action token open new blocks: prefix | state | actions
        ar = torch.zeros(1 + cfg.action_horizon, dtype=torch.bool, device=x_t.device)
        ar[:2] = True
        return torch.cat([state_emb, action_time], dim=1), ar, None

    def expert_forward(
        self,
        suffix: torch.Tensor,
        ar: torch.Tensor,
        cache: PrefixCache,
        tap: Tap,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The action expert over the suffix with the cached prefix K/V; returns its final-normed stream. `cond`:
        pi0.5's time condition of the adaptive norms (their gates scale the residual branches)."""
        cfg = self.config.expert
        B, Q, _ = suffix.shape
        mask = suffix_attention_mask(cache.pad, ar)
        positions = cache.pad.long().sum(-1, keepdim=True) + torch.arange(Q, device=suffix.device)[None]
        rope = rope_tables(positions, cfg.head_dim, cfg.rope_theta)  # the suffix is always valid
        x = suffix.to(self.compute_dtype)  # the projections into the expert stay float32, as in openpi
        for layer_idx, layer in enumerate(self.expert_layers):
            h, gate = norm(layer.input_layernorm, x, cond)
            x = gated_residual(x, self._expert_attention(layer_idx, layer, h, cache, mask, rope, tap), gate)
            h, gate = norm(layer.post_attention_layernorm, x, cond)
            x = gated_residual(x, layer.mlp(h), gate)
            x = tap.finish_residual(layer_idx, x)
        return norm(self.paligemma_with_expert.gemma_expert.model.norm, x, cond)[0]

    def _expert_attention(
        self, layer_idx, layer, h, cache: PrefixCache, mask, rope, tap: Tap
    ) -> torch.Tensor:
        """One expert layer's attention over [prefix | suffix] keys: the pretrained heads, plus in a guided layer
        the factor branch fused onto them."""
        cfg = self.config.expert
        scale, eager = cfg.head_dim**-0.5, self.attn_impl == "eager"
        all_heads = tuple(range(cfg.num_heads))
        k_pre, v_pre = cache.kv[layer_idx]
        attn = layer.self_attn
        control = isinstance(attn, ControlAttention)
        main = attn.origin if control else attn

        q, k, v, _ = main.qkv(h, rope)
        site = tap.site(layer_idx, "attn")
        k, v, keys = torch.cat([k_pre, k], 2), torch.cat([v_pre, v], 2), cache.keys
        heads_out = attend(q, k, v, mask, scale, site, all_heads, eager, keys=keys)
        if site is not None:
            heads_out = site.finish_heads(heads_out)
        out = main.out(heads_out)
        if not control or layer_idx in tap.control_off:
            return out

        branch = attn.object_branch
        bq, bk, bv, gate_logits = branch.qkv(h.detach() if self.guidance.detach_branch_input else h, rope)
        bk, bv = torch.cat([k_pre, bk], 2), torch.cat([v_pre, bv], 2)
        bsite = tap.site(layer_idx, "branch")
        if cache.depth_kv is None or layer_idx not in self.guided_layers:
            bheads = attend(bq, bk, bv, mask, scale, bsite, all_heads, eager, keys=keys)
        else:
            depth_kv = cache.depth_kv[self.guided_layers.index(layer_idx)]
            if self.guidance.variant == "mixture":
                bheads = attend_joint_and_depth(bq, bk, bv, depth_kv, mask, scale, bsite, eager, keys)
            else:
                depth_heads = self.guidance.heads("depth", cfg.num_heads)
                bheads = attend_depth_heads_apart(
                    bq, bk, bv, depth_kv, mask, scale, bsite, depth_heads, eager, keys
                )
        if bsite is not None:
            bheads = bsite.finish_heads(bheads)
        return attn.fuse(out, branch.out(attn.gate_heads(bheads, gate_logits)))

    # --- stages ----------------------------------------------------------------------------------------------

    def _tap(self, capture, intervene, training_losses: bool) -> Tap:
        g, N = self.guidance, self.config.expert.num_heads
        want_skill = hasattr(self, "skill_head") and (
            training_losses or (capture is not None and capture.skill)
        )
        return Tap(
            self.key_layout(),
            g,
            self.guided_layers,
            self.config.expert.depth,
            N,
            capture=capture,
            intervene=intervene,
            loss_object_heads=g.heads("object", N) if (training_losses and g.uses_object) else (),
            loss_skill_heads=g.heads("skill", N) if want_skill else (),
            control_layers=self.control_layers,
        )

    def _skill_logits(self, tap: Tap) -> torch.Tensor | None:
        feats = [s.skill_feature for s in tap.sites.values() if s.skill_feature is not None]
        if not feats:
            return None
        # paper eq. skill pooling: mean over guided layers of the (heads, action queries)-pooled outputs
        return self.skill_head(torch.stack(feats).mean(0).to(self.skill_head.weight.dtype))

    def forward(
        self,
        obs: Observation,
        actions: torch.Tensor,
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        capture: Capture | None = None,
        intervene: Sequence[Intervention] = (),
        guidance_losses: bool = False,
    ) -> ForwardOutput:
        """Training forward: x_t = t*noise + (1-t)*actions, target u = noise - actions (openpi: t=1 is noise).
        Inputs may be on any device; the outputs are on the model's. Noise and time are drawn on the CPU."""
        B = actions.shape[0]
        if noise is None:
            noise = torch.randn(actions.shape)
        if time is None:
            time = sample_time(B)
        obs, actions = obs.to(self.device), actions.to(self.device)
        noise, time = noise.to(self.device), time.to(self.device)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        u_t = noise - actions
        cache = self.encode_prefix(obs, intervene)
        tap = self._tap(capture, intervene, training_losses=guidance_losses)
        suffix, ar, cond = self.embed_suffix(obs.state, x_t, time)
        suffix_out = self.expert_forward(suffix, ar, cache, tap, cond)
        v_t = self.action_out_proj(suffix_out[:, -self.config.action_horizon :].float())
        skill_logits = self._skill_logits(tap)
        if tap.record is not None and skill_logits is not None:
            tap.record.put(SKILL, "logits", skill_logits.detach())
        object_probs = {s.layer: s.loss_probs for s in tap.sites.values() if s.loss_probs is not None}
        return ForwardOutput(
            v_t=v_t,
            suffix_out=suffix_out,
            loss=F.mse_loss(u_t, v_t, reduction="none"),
            object_probs=object_probs,
            skill_logits=skill_logits,
            record=tap.record,
        )

    def compute_loss(self, obs: Observation, actions: torch.Tensor, noise=None, time=None) -> torch.Tensor:
        """Per-element flow-matching loss [B, A, 32] (the reference's `PI0Pytorch.forward`)."""
        return self.forward(obs, actions, noise, time).loss

    @torch.no_grad()
    def sample_actions(
        self,
        obs: Observation,
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        capture: Capture | None = None,
        intervene: Sequence[Intervention] = (),
    ) -> torch.Tensor | tuple[torch.Tensor, Trace]:
        """Euler from t=1 (noise) to t=0 in `num_steps` steps with t_k = float32(1 + k*dt); the prefix K/V are
        computed once. With `capture`, returns (actions, Trace) with one Record per captured step.

        The observation may be on any device: the model moves it to its own, and returns the actions and the
        records on the observation's device in float32. Noise is drawn on the CPU (the same seeded noise on
        every device)."""
        obs.check_finite()
        home = obs.images.device
        obs = obs.to(self.device)
        cfg = self.config
        num_steps = num_steps or cfg.num_steps
        B = obs.batch_size
        if noise is None:
            noise = torch.randn(B, cfg.action_horizon, cfg.action_dim)
        cache = self.encode_prefix(obs, intervene, compact=self.compact_prefix)
        dt = -1.0 / num_steps
        x = noise.to(self.device, torch.float32)
        records = []
        for k in range(num_steps):
            time = torch.tensor(1.0 + k * dt, dtype=torch.float32, device=self.device).expand(B)
            record = capture is not None and capture.wants_step(k)
            v, rec = self.denoise_step(obs.state, cache, x, time, capture if record else None, intervene)
            if rec is not None:
                rec.time = float(time[0])
                records.append(rec)
            x = x + dt * v
        if capture is None:
            return x.to(home)
        return x.to(home), Trace([r.to(home) for r in records])

    def denoise_step(self, state, cache: PrefixCache, x_t, time, capture=None, intervene=()):
        """One velocity evaluation v(x_t, t) against the cached prefix; returns (v [B, A, 32], Record | None) on
        the model's device (`state`, `x_t` and `time` may be anywhere)."""
        state, x_t, time = (None if t is None else t.to(self.device) for t in (state, x_t, time))
        tap = self._tap(capture, intervene, training_losses=False)
        suffix, ar, cond = self.embed_suffix(state, x_t, time)
        suffix_out = self.expert_forward(suffix, ar, cache, tap, cond)
        v = self.action_out_proj(suffix_out[:, -self.config.action_horizon :].float())
        if tap.record is not None:
            logits = self._skill_logits(tap)
            if logits is not None:
                tap.record.put(SKILL, "logits", logits)
        return v, tap.record
