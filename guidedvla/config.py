"""Configuration: model sizes (presets `tiny` ... `pi0`) and GuidedVLA guidance (layers, head sets, weights, variant).

Frozen dataclasses validated in `__post_init__`; everything derivable (tokens per view, guided layers) is derived,
not stored twice. Sizes follow openpi `models/gemma.py: get_config` and the So400m/14 SigLIP tower
(notes/pi0-reference.md §1).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Literal, get_args

HEAD_GROUPS = ("object", "skill", "depth", "free")
Family = Literal["pi0", "pi05"]
Variant = Literal["pi0", "object", "skill", "depth", "all", "mixture"]
Fusion = Literal["zero_linear", "tanh_gate", "add"]
Reads = Literal["branch", "origin"]  # which attention of a guided layer a factor reads and supervises
ControlLayers = Literal["guided", "all"]  # which expert layers carry the factor (control) branch
BranchInit = Literal["copy", "random"]
DepthSource = Literal["tiny", "da3"]
# "official": as DepthAnything3.forward, bf16 autocast on a bf16 CUDA GPU, else fp16 autocast (also on a CPU)
DepthPrecision = Literal["official", "float16_autocast", "bfloat16_autocast", "float32"]
ObjectLoss = Literal["nll", "clamped", "gaussian_kl"]
OBJECT_LOSSES: tuple[str, ...] = get_args(ObjectLoss)


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma stream (the PaliGemma LM or the action expert)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    rms_eps: float = 1e-6
    rope_theta: float = 10000.0

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"num_heads={self.num_heads} is not a multiple of num_kv_heads={self.num_kv_heads}"
            )


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    """SigLIP vision tower (pre-LN ViT, learned absolute positions, no class token, no pooling head)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int = 14
    image_size: int = 224
    layer_norm_eps: float = 1e-6

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size={self.image_size} is not a multiple of patch_size={self.patch_size}"
            )
        if self.width % self.num_heads:
            raise ValueError(f"vision width={self.width} is not a multiple of num_heads={self.num_heads}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def tokens_per_view(self) -> int:
        return self.grid**2


@dataclasses.dataclass(frozen=True)
class Pi0Config:
    """pi0: PaliGemma (SigLIP + Gemma LM) prefix stream and an action-expert suffix stream sharing one softmax per
    layer. The prefix is [camera 0 patches, ..., camera V-1 patches, language]; the suffix [state, action_0..H-1]."""

    lm: GemmaConfig
    expert: GemmaConfig
    vision: SiglipConfig
    vocab_size: int = 257152
    num_cameras: int = 3
    max_token_len: int = 48
    action_dim: int = 32
    action_horizon: int = 50
    num_steps: int = 10
    min_period: float = 4e-3
    max_period: float = 4.0
    # "pi0": a state token and the time fused into the action tokens (action_time_mlp); "pi05": no state token
    # (the state reaches the model as discretised text in the prompt), the time conditions the expert's
    # adaptive RMSNorms (time_mlp, adaRMS with gated residuals)
    family: Family = "pi0"

    def __post_init__(self):
        if self.family not in get_args(Family):
            raise ValueError(f"unknown model family {self.family!r}; expected one of {get_args(Family)}")
        lm, ex = self.lm, self.expert
        # The streams share one attention per layer (openpi gemma.py asserts equal depth and head geometry).
        if (lm.depth, lm.num_heads, lm.num_kv_heads, lm.head_dim) != (
            ex.depth,
            ex.num_heads,
            ex.num_kv_heads,
            ex.head_dim,
        ):
            raise ValueError("LM and expert must share depth, num_heads, num_kv_heads and head_dim")
        if ex.width % 2:
            raise ValueError("expert width must be even (sin/cos time embedding)")

    @property
    def tokens_per_view(self) -> int:
        return self.vision.tokens_per_view

    @property
    def state_token(self) -> bool:
        """Whether the suffix starts with a state token (pi0) or holds the actions only (pi05)."""
        return self.family == "pi0"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pi0Config:
        d = dict(d)
        return cls(
            lm=GemmaConfig(**d.pop("lm")),
            expert=GemmaConfig(**d.pop("expert")),
            vision=SiglipConfig(**d.pop("vision")),
            **d,
        )


def third_quartile_layers(depth: int) -> tuple[int, ...]:
    """The paper's default guided layers: the third quartile of expert layers (18 layers -> 9..12)."""
    start, stop = depth // 2, (3 * depth) // 4
    return tuple(range(start, max(stop, start + 1)))


@dataclasses.dataclass(frozen=True)
class GuidanceConfig:
    """GuidedVLA's guided heads in the action expert (paper Algorithm 1 and appendix).

    variant: "pi0" (no guidance), single factor ("object", "skill", "depth"), "all" (GuidedVLA) or "mixture"
      (the paper's control: all objectives on all heads, no specialisation).
    guided_layers: None -> third quartile of expert layers.
    fusion: how the factor branch joins the pretrained attention: "zero_linear" (ControlNet zero-init linear,
      the paper's), "tanh_gate" (scalar tanh gate, zero-init) or "add" (direct sum, the ablation without a gate).
    object_loss: "nll" (paper eq. grounding_loss), "clamped" (smooth-L1 to target mass alpha, beta=0.05) or
      "gaussian_kl" (the paper's rejected alternative: KL to a 2D Gaussian of std object_sigma patches at each
      view's mask centroid; the paper does not give its std).
    skill_control_gamma: if set, adds the soft-accuracy control loss (target gamma, beta=0.02) with weight
      skill_control_weight (paper appendix, factor-quality ablation).

    Where the factors live (the public GuidedVLA code's switches; `OFFICIAL` is its released config):
    object_reads / skill_reads: "branch" (this project's variants: the factor branch's heads are supervised) or
      "origin" (the official `object_use_control=False` / `skill_use_control=False`: the pretrained attention's
      heads are supervised). Depth heads are always in the branch (official `depth_use_control=True`).
    control_layers: "guided" (a branch only in the guided layers) or "all" (every expert layer carries one, as
      the official `enable_control_attention` with no layer list); depth enters only in the guided layers.
    branch_init: "copy" (the branch starts as a copy of the pretrained attention, gate logits 0) or "random"
      (the official: N(0, 0.02^2) projections, gate rows included). The zero_linear fusion starts at 0 either way.
    depth_source: "tiny" (one TinyDepthNet feature map, a pooled merger per guided layer, projector without
      bias) or "da3" (Depth Anything 3 features of `da3.out_layers`, one per guided layer, one shared
      TokenMerging2D conv, projector with bias: the official depth path).
    depth_token_dim: width of the merged depth tokens (None: the expert width; official 1024).
    detach_branch_input: the factor branch reads its layer's input detached, so the object and skill losses train
      the branch (its projections, gate, fusion), the skill classifier and the depth projections, never the
      shared expert below it (a demo knob: strong guidance without moving the flow-matching path).
    depth_precision: how the DA3 encoder runs: "official" (as the public code: bf16 autocast where a bf16 CUDA
      GPU is present, else fp16 autocast, also on a CPU), "float16_autocast", "bfloat16_autocast" or "float32"
      (features within ~3e-3 of fp16, 4.5x faster on a CPU).
    """

    variant: Variant = "all"
    guided_layers: tuple[int, ...] | None = None
    object_heads: tuple[int, ...] = (0, 1)
    depth_heads: tuple[int, ...] = (4, 5)
    skill_heads: tuple[int, ...] = (6, 7)
    skill_num_classes: int = 4
    object_weight: float = 0.001
    skill_weight: float = 0.001
    fusion: Fusion = "zero_linear"
    headwise_gate: bool = True
    object_loss: ObjectLoss = "nll"
    object_alpha: float = 1.0
    object_sigma: float = 1.0
    object_eps: float = 1e-6
    skill_control_gamma: float | None = None
    skill_control_weight: float = 1.0
    depth_grid: int = 4
    depth_feature_dim: int = 64
    object_reads: Reads = "branch"
    skill_reads: Reads = "branch"
    control_layers: ControlLayers = "guided"
    branch_init: BranchInit = "copy"
    detach_branch_input: bool = False
    depth_source: DepthSource = "tiny"
    depth_token_dim: int | None = None
    depth_precision: DepthPrecision = "official"
    da3: DA3Config | None = None

    def __post_init__(self):
        if self.detach_branch_input and "origin" in (self.object_reads, self.skill_reads):
            raise ValueError(
                "detach_branch_input keeps the guidance losses in the branch; with object or skill read from the "
                "origin heads they would still train the shared expert"
            )
        sets = [set(self.object_heads), set(self.depth_heads), set(self.skill_heads)]
        if self.variant != "mixture" and any(a & b for i, a in enumerate(sets) for b in sets[i + 1 :]):
            raise ValueError("object, depth and skill head sets must be disjoint")
        if self.object_loss not in OBJECT_LOSSES:
            raise ValueError(f"unknown object_loss {self.object_loss!r}; expected one of {OBJECT_LOSSES}")
        if not self.object_sigma > 0:
            raise ValueError(f"object_sigma must be > 0 (patches), got {self.object_sigma}")
        for name, allowed in (
            ("object_reads", Reads),
            ("skill_reads", Reads),
            ("control_layers", ControlLayers),
            ("branch_init", BranchInit),
            ("depth_source", DepthSource),
            ("depth_precision", DepthPrecision),
        ):
            if getattr(self, name) not in get_args(allowed):
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; expected one of {get_args(allowed)}")
        if self.variant == "mixture" and "origin" in (self.object_reads, self.skill_reads):
            raise ValueError("the mixture control puts every factor on the branch; object/skill_reads must be 'branch'")
        if isinstance(self.da3, dict):
            object.__setattr__(self, "da3", DA3Config(**self.da3))
        if self.depth_source == "da3" and self.da3 is None:
            raise ValueError("depth_source 'da3' needs a da3 config (DA3Config.small() for Depth Anything 3 Small)")
        if self.depth_source == "da3" and self.guided_layers is not None and len(self.da3.feature_layers) != len(
            self.guided_layers
        ):
            raise ValueError(
                f"DA3 feeds one feature layer per guided layer: {len(self.da3.feature_layers)} feature layers "
                f"{self.da3.feature_layers} for {len(self.guided_layers)} guided layers {self.guided_layers}"
            )
        if self.guided_layers is not None:
            object.__setattr__(self, "guided_layers", tuple(self.guided_layers))
        for f in ("object_heads", "depth_heads", "skill_heads"):
            object.__setattr__(self, f, tuple(getattr(self, f)))

    @property
    def enabled(self) -> bool:
        return self.variant != "pi0"

    @property
    def uses_object(self) -> bool:
        return self.variant in ("object", "all", "mixture")

    @property
    def uses_skill(self) -> bool:
        return self.variant in ("skill", "all", "mixture")

    @property
    def uses_depth(self) -> bool:
        return self.variant in ("depth", "all", "mixture")

    def layers(self, depth: int) -> tuple[int, ...]:
        if not self.enabled:
            return ()
        layers = self.guided_layers if self.guided_layers is not None else third_quartile_layers(depth)
        bad = [i for i in layers if not 0 <= i < depth]
        if bad:
            raise ValueError(f"guided layers {bad} are outside the expert's {depth} layers")
        return tuple(layers)

    def control_layer_indices(self, depth: int) -> tuple[int, ...]:
        """The expert layers that carry a factor branch."""
        if not self.enabled:
            return ()
        return tuple(range(depth)) if self.control_layers == "all" else self.layers(depth)

    def reads(self, group: str) -> Literal["attn", "branch"]:
        """The place kind of a guided layer where a head group's factor lives: "attn" (the pretrained, origin
        attention) or "branch". Free heads are read where the object factor is (the heads beside it)."""
        if group not in HEAD_GROUPS:
            raise ValueError(f"unknown head group {group!r}; expected one of {HEAD_GROUPS}")
        where = {"object": self.object_reads, "skill": self.skill_reads, "depth": "branch"}
        kind = where.get(group, self.object_reads)
        return "attn" if kind == "origin" else "branch"

    def head_reads(self, num_heads: int) -> tuple[Literal["attn", "branch"], ...]:
        """Per head of a guided layer, the place kind its factor lives in (`reads` of its group)."""
        # a group whose factor the variant does not use is free heads (an object-only model's heads 4, 5)
        active = [g for g in ("object", "skill", "depth") if getattr(self, f"uses_{g}")]
        out = []
        for h in range(num_heads):
            group = next((g for g in active if h in getattr(self, f"{g}_heads")), "free")
            out.append(self.reads("object" if self.variant == "mixture" else group))
        return tuple(out)

    def heads(self, group: str, num_heads: int) -> tuple[int, ...]:
        """Head indices of a group. In the mixture control every factor uses every head."""
        if group not in HEAD_GROUPS:
            raise ValueError(f"unknown head group {group!r}; expected one of {HEAD_GROUPS}")
        if self.variant == "mixture" and group != "free":
            return tuple(range(num_heads))
        if group == "free":
            used = set(self.object_heads) | set(self.depth_heads) | set(self.skill_heads)
            return tuple(h for h in range(num_heads) if h not in used)
        return getattr(self, f"{group}_heads")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GuidanceConfig:
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class DA3Config:
    """Sizes and topology of the DA3 ViT backbone; `small()` is the released DA3-Small (`vits`).

    A `*_start` of None disables that feature (DA3's -1)."""

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_img_size: int = 518  # pos_embed covers (518 // 14)^2 patches, interpolated to the input grid
    camera_tokens: int = 2  # reference-view and source-view camera tokens; one view uses the first
    # blocks whose outputs GuidedVLA reads (DA3-Small's out_layers)
    feature_layers: tuple[int, ...] = (5, 7, 9, 11)
    alt_start: int | None = 4
    qknorm_start: int | None = 4
    rope_start: int | None = 4
    rope_frequency: float = 100.0
    layer_scale: bool = True

    def __post_init__(self):
        object.__setattr__(self, "feature_layers", tuple(self.feature_layers))  # a list from JSON
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.rope_start is not None and self.head_dim % 4:
            raise ValueError(f"2D RoPE needs a head dim divisible by 4, got {self.head_dim}")
        if not self.feature_layers or not all(0 <= i < self.depth for i in self.feature_layers):
            raise ValueError(f"feature_layers {self.feature_layers} must be blocks of 0..{self.depth - 1}")
        if self.alt_start is not None and self.camera_tokens < 1:
            raise ValueError("alternating attention needs at least one camera token")

    @classmethod
    def small(cls) -> DA3Config:
        return cls()

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def mlp_dim(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    @property
    def pos_grid(self) -> int:
        return self.pos_img_size // self.patch_size


# The released GuidedVLA config `pi0_libero_object_depth_skill` (notes/guidedvla-official.md) on pi0 sizes.
OFFICIAL_GUIDANCE = GuidanceConfig(
    variant="all",
    guided_layers=(9, 10, 11, 12),
    object_heads=(0, 1),
    depth_heads=(4, 5),
    skill_heads=(6, 7),
    skill_num_classes=4,
    object_weight=0.001,
    skill_weight=0.001,
    fusion="zero_linear",
    headwise_gate=True,
    object_reads="origin",
    skill_reads="origin",
    control_layers="all",
    branch_init="random",
    depth_source="da3",
    depth_token_dim=1024,
    depth_grid=4,
    depth_precision="official",
    da3=DA3Config(),
)


PRESETS: dict[str, Pi0Config] = {
    # Trains on a 2-core CPU: 112 px images with patch 14 give 64 tokens per view (an 8x8 grid that object masks
    # map onto exactly); ViT 128x4, LM 128x4, expert 64x4 are the sizes measured at ~280 ms per fwd+bwd step at
    # batch 16 with 2 cameras (notes/cpu-training.md). 8 heads of 16 with 1 KV head keep pi0's head geometry, so
    # the default head sets {0,1}/{4,5}/{6,7} apply unchanged. 3 camera slots as pi0; the suite fills 2.
    "tiny": Pi0Config(
        lm=GemmaConfig(width=128, depth=4, mlp_dim=256, head_dim=16),
        expert=GemmaConfig(width=64, depth=4, mlp_dim=128, head_dim=16),
        vision=SiglipConfig(width=128, depth=4, mlp_dim=256, num_heads=4, patch_size=14, image_size=112),
        vocab_size=512,
        num_cameras=3,
        max_token_len=16,
    ),
    # A mid size for benchmarks (LM width 512, 8 layers).
    "small": Pi0Config(
        lm=GemmaConfig(width=512, depth=8, mlp_dim=2048, head_dim=64),
        expert=GemmaConfig(width=256, depth=8, mlp_dim=1024, head_dim=64),
        vision=SiglipConfig(width=384, depth=6, mlp_dim=1536, num_heads=6, patch_size=14, image_size=224),
        vocab_size=1024,
        num_cameras=3,
        max_token_len=48,
    ),
    # pi0: gemma_2b + gemma_300m + SigLIP So400m/14 at 224, 3 cameras, 48 tokens (openpi Pi0Config).
    "pi0": Pi0Config(
        lm=GemmaConfig(width=2048, depth=18, mlp_dim=16384, head_dim=256),
        expert=GemmaConfig(width=1024, depth=18, mlp_dim=4096, head_dim=256),
        vision=SiglipConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16, patch_size=14, image_size=224),
        vocab_size=257152,
        num_cameras=3,
        max_token_len=48,
    ),
}


# pi0.5: the same sizes, the pi05 family (adaptive expert norms, no state token) and openpi's 200 prompt tokens;
# "tiny05" trains here like "tiny", with room in the prompt for the discretised state
PRESETS["pi05"] = dataclasses.replace(PRESETS["pi0"], family="pi05", max_token_len=200)
PRESETS["tiny05"] = dataclasses.replace(PRESETS["tiny"], family="pi05", max_token_len=48)


# `guidedvla eval --intervene`: what destroys each factor, run closed loop as a positive control beside the model
INTERVENTIONS = {
    "zero:object": "the object heads' outputs zeroed (ScaleHeads) in the guided layers",
    "zero:skill": "the skill heads' outputs zeroed",
    "zero:depth": "the depth heads' outputs zeroed",
    "depth-noise:D": "the depth features replaced by D*f + (1-D)*noise (MixDepth; D in [0, 1], 0: noise alone)",
    "branch-off": "the factor branch switched off (ControlOff): the pretrained attention alone",
}



def preset(name: str) -> Pi0Config:
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def dumps(model: Pi0Config, guidance: GuidanceConfig | None) -> str:
    return json.dumps(
        {"model": model.to_dict(), "guidance": None if guidance is None else guidance.to_dict()}
    )


def loads(text: str) -> tuple[Pi0Config, GuidanceConfig | None]:
    d = json.loads(text)
    g = d.get("guidance")
    return Pi0Config.from_dict(d["model"]), (None if g is None else GuidanceConfig.from_dict(g))
