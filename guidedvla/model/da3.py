"""Depth Anything 3 (DA3) as the official GuidedVLA depth encoder: the DinoV2-style ViT backbone of DA3 and the
`depth_module` container around it (ImageNet normalisation, the frozen backbone, one shared strided-conv token
merger).

Facts from depth-anything-3 0.1.1 (`model/dinov2/vision_transformer.py`, `layers/*`, `configs/da3-small.yaml`,
`api.py`) and GuidedVLA `models_pytorch/depth/{model,token_merging}.py` (04be059e); code written fresh:

- GuidedVLA reads `output.aux["feat_layer_{5,7,9,11}"]`: the residual stream after those blocks, through the
  backbone's final LayerNorm, class/camera token dropped: [B, P, C] with C = embed_dim, patch p = row * w + col.
  `cat_token` (local stream concatenated to the global one) only shapes the DPT head's inputs, which GuidedVLA
  never reads, so it does not appear here.
- Block `alt_start` overwrites token 0 (the class token) with the reference camera token. From there, odd blocks
  are "global" (attention across all views of a sample), even ones "local" (within a view). GuidedVLA passes one
  view (camera 0) per sample, so a global block attends the same 1 + P tokens as a local one; what still differs
  is RoPE: local blocks rotate patch (y, x) by (row + 1, col + 1), global ones by (1, 1) for every patch; token 0
  sits at (0, 0) in both.
- qk-norm (LayerNorm over the head dim) from `qknorm_start`, 2D RoPE (frequency 100, first half of the head dim
  rotated by row, second half by column) from `rope_start`.
- `DepthAnything3.forward` runs the network under `torch.no_grad()` and `torch.autocast(image.device.type,
  bfloat16 if torch.cuda.is_bf16_supported() else float16)`: float16 on a machine without a bf16 CUDA GPU, also
  for CPU tensors. The token merger runs outside that region.

Axes: B batch, T tokens (1 + P), P patches (h * w), C embed dim, N heads, H head dim.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import get_args

import torch
import torch.nn.functional as F
from torch import nn

from guidedvla.config import DA3Config, DepthPrecision
from guidedvla.errors import UserError

DEPTH_MODULE_PREFIX = "depth_module."
# where the official checkpoint keeps the ViT: DepthEncoder.da3_model (DepthAnything3) .model (DepthAnything3Net)
# .backbone (DinoV2) .pretrained (DinoVisionTransformer)
BACKBONE_PATH = ("da3_model", "model", "backbone", "pretrained")
BACKBONE_PREFIX = DEPTH_MODULE_PREFIX + ".".join(BACKBONE_PATH) + "."
# DA3 modules an official checkpoint carries that GuidedVLA never reads: the DualDPT depth head, the camera
# encoder (used only with given extrinsics) and the camera decoder; an importer skips exactly these
UNUSED_DEPTH_PREFIXES = tuple(
    DEPTH_MODULE_PREFIX + "da3_model.model." + name + "." for name in ("head", "cam_enc", "cam_dec")
)
# ImageNet statistics of the official DepthEncoder (its img_mean / img_std buffers)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# how the frozen backbone runs (config.DepthPrecision): "official" follows DepthAnything3.forward (bf16 autocast
# where torch.cuda.is_bf16_supported(), else fp16 autocast, on the images' device), the others force one choice
PRECISIONS = get_args(DepthPrecision)

_BLOCK_LN_EPS = 1e-6  # dinov2 Block norm1/norm2; qk-norm and the final norm use nn.LayerNorm's 1e-5
_POS_INTERPOLATE_OFFSET = 0.1  # dinov2's interpolate_offset: bicubic scale (grid + 0.1) / pos_grid


def da3_config_from_state(
    tensors: Mapping[str, torch.Tensor],
    prefix: str = BACKBONE_PREFIX,
    num_heads: int | None = None,
    source: str = "the checkpoint",
) -> DA3Config:
    """The config whose backbone has exactly the shapes under `prefix`.

    Shapes give the widths, the block count, the patch and pos-embed grids, whether camera tokens, qk-norm
    and layer scale exist, and the head dim wherever qk-norm is on (its LayerNorm is over the head dim).
    `num_heads` must then agree; without qk-norm it defaults to embed_dim // 64 (DinoV2's 64-d heads).
    What shapes cannot show (alt_start, rope_start, RoPE frequency, feature layers) is DA3-Small's."""

    def shape(name: str) -> tuple[int, ...]:
        if prefix + name not in tensors:
            raise UserError(f"{source} lacks the DA3 backbone tensor {prefix + name}.")
        return tuple(tensors[prefix + name].shape)

    embed_dim, _, patch_size, _ = shape("patch_embed.proj.weight")
    depth = 0
    while prefix + f"blocks.{depth}.norm1.weight" in tensors:
        depth += 1
    qk_blocks = [i for i in range(depth) if prefix + f"blocks.{i}.attn.q_norm.weight" in tensors]
    if qk_blocks:
        head_dim = shape(f"blocks.{qk_blocks[0]}.attn.q_norm.weight")[0]
        if num_heads is not None and num_heads * head_dim != embed_dim:
            raise UserError(
                f"num_heads {num_heads} disagrees with the DA3 head dim {head_dim} (width {embed_dim}) "
                f"in {source}; pass {embed_dim // head_dim} or leave it out."
            )
        num_heads = embed_dim // head_dim
    elif num_heads is None:
        if embed_dim % 64:
            raise UserError(
                f"the DA3 backbone in {source} (width {embed_dim}, not a multiple of 64) has no qk-norm "
                "to read the head dim from; pass num_heads."
            )
        num_heads = embed_dim // 64
    pos_tokens = shape("pos_embed")[1] - 1
    pos_grid = round(pos_tokens**0.5)
    small = DA3Config.small()
    has_camera = prefix + "camera_token" in tensors
    fields = dict(
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        mlp_ratio=shape("blocks.0.mlp.fc1.weight")[0] / embed_dim,
        patch_size=patch_size,
        pos_img_size=pos_grid * patch_size,
        camera_tokens=shape("camera_token")[1] if has_camera else 0,
        feature_layers=small.feature_layers,
        alt_start=small.alt_start if has_camera else None,
        qknorm_start=qk_blocks[0] if qk_blocks else None,
        rope_start=small.rope_start,
        rope_frequency=small.rope_frequency,
        layer_scale=prefix + "blocks.0.ls1.gamma" in tensors,
    )
    try:
        return DA3Config(**fields)
    except ValueError as e:  # e.g. fewer blocks than DA3-Small's feature layers need
        raise UserError(f"the DA3 backbone in {source} does not fit GuidedVLA: {e}.") from None


def _rope_angles(positions: torch.Tensor, head_dim: int, frequency: float) -> torch.Tensor:
    """Per-token RoPE angles [T, H] for (row, col) `positions` [T, 2]: the first H/2 features turn with the row,
    the rest with the column, each half with frequencies 1 / frequency^(2k / (H/2)) repeated twice (DA3's
    RotaryPositionEmbedding2D)."""
    half = head_dim // 2
    inv_freq = 1.0 / (frequency ** (torch.arange(0, half, 2, device=positions.device).float() / half))
    per_axis = positions.float()[..., None] * inv_freq  # [T, 2, half / 2]
    return torch.cat((per_axis, per_axis), dim=-1).flatten(-2)  # [T, H]


def _rotate_halves(x: torch.Tensor) -> torch.Tensor:
    """Within each RoPE half (row part, column part) of the head dim, (a, b) -> (-b, a)."""
    q = x.shape[-1] // 4
    parts = x.unflatten(-1, (2, 2, q))
    return torch.stack((-parts[..., 1, :], parts[..., 0, :]), dim=-2).flatten(-3)


def _apply_rope(x: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    # DA3 casts the float32 angles to the tokens' dtype before cos/sin, so under autocast they are fp16/bf16
    angles = angles.to(x.dtype)
    return x * angles.cos() + _rotate_halves(x) * angles.sin()


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class DA3Attention(nn.Module):
    def __init__(self, cfg: DA3Config, qk_norm: bool):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.qkv = nn.Linear(cfg.embed_dim, 3 * cfg.embed_dim)
        if qk_norm:
            self.q_norm = nn.LayerNorm(cfg.head_dim)
            self.k_norm = nn.LayerNorm(cfg.head_dim)
        self.qk_norm = qk_norm
        self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, x: torch.Tensor, angles: torch.Tensor | None) -> torch.Tensor:
        B, T, C = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)  # 3 x [B, N, T, H]
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        if angles is not None:
            q, k = _apply_rope(q, angles), _apply_rope(k, angles)
        out = F.scaled_dot_product_attention(q, k, v)  # DA3's fused path: no mask, scale H^-1/2
        return self.proj(out.transpose(1, 2).reshape(B, T, C))


class DA3Mlp(nn.Module):
    def __init__(self, cfg: DA3Config):
        super().__init__()
        self.fc1 = nn.Linear(cfg.embed_dim, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, cfg.embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class DA3Block(nn.Module):
    def __init__(self, cfg: DA3Config, qk_norm: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.embed_dim, eps=_BLOCK_LN_EPS)
        self.attn = DA3Attention(cfg, qk_norm)
        self.ls1 = LayerScale(cfg.embed_dim) if cfg.layer_scale else nn.Identity()
        self.norm2 = nn.LayerNorm(cfg.embed_dim, eps=_BLOCK_LN_EPS)
        self.mlp = DA3Mlp(cfg)
        self.ls2 = LayerScale(cfg.embed_dim) if cfg.layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor, angles: torch.Tensor | None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), angles))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DA3Backbone(nn.Module):
    """DA3's DinoV2 ViT for one view per sample; `forward(images)` gives the features GuidedVLA reads.

    State-dict names are the official ones below `depth_module.da3_model.model.backbone.pretrained.`."""

    def __init__(self, cfg: DA3Config):
        super().__init__()
        self.cfg = cfg
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, cfg.embed_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))
        if cfg.alt_start is not None:
            self.camera_token = nn.Parameter(torch.zeros(1, cfg.camera_tokens, cfg.embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, cfg.embed_dim))
        self.blocks = nn.ModuleList(
            DA3Block(cfg, qk_norm=cfg.qknorm_start is not None and i >= cfg.qknorm_start)
            for i in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.embed_dim)

    def pos_embed_for(self, h: int, w: int) -> torch.Tensor:
        """pos_embed [1, T, C] for an h x w patch grid: as stored on its own grid, else the patch part resized
        bicubically with DinoV2's scale factors (grid + 0.1) / pos_grid."""
        g = self.cfg.pos_grid
        if h == w == g:
            return self.pos_embed
        cls_pos, patch_pos = self.pos_embed[:, :1].float(), self.pos_embed[:, 1:].float()
        grid = patch_pos.reshape(1, g, g, -1).permute(0, 3, 1, 2)
        scale = ((h + _POS_INTERPOLATE_OFFSET) / g, (w + _POS_INTERPOLATE_OFFSET) / g)
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        if grid.shape[-2:] != (h, w):
            raise ValueError(f"pos_embed resized to {tuple(grid.shape[-2:])}, expected {(h, w)}")
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat((cls_pos, patch_pos), dim=1).to(self.pos_embed.dtype)

    def rope_positions(self, h: int, w: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(local, global) token positions [T, 2]: token 0 at (0, 0); patches at (row + 1, col + 1) in local
        blocks and all at (1, 1) in global ones (DA3's pos / pos_nodiff)."""
        patches = torch.cartesian_prod(torch.arange(h, device=device), torch.arange(w, device=device)) + 1
        origin = torch.zeros(1, 2, dtype=patches.dtype, device=device)
        return torch.cat((origin, patches)), torch.cat((origin, torch.ones_like(patches)))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images [B, 3, H, W], ImageNet-normalised, H and W multiples of the patch size -> for each of
        `cfg.feature_layers`, the final-normed block output without token 0: [B, P, C], p = row * w + col."""
        cfg = self.cfg
        B, _, H, W = images.shape
        if H % cfg.patch_size or W % cfg.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the DA3 patch size {cfg.patch_size}")
        h, w = H // cfg.patch_size, W // cfg.patch_size
        patches = self.patch_embed.proj(images).flatten(2).transpose(1, 2)  # [B, P, C]
        x = torch.cat((self.cls_token.expand(B, -1, -1), patches), dim=1)
        x = x + self.pos_embed_for(h, w)
        if cfg.rope_start is not None:
            local_pos, global_pos = self.rope_positions(h, w, images.device)
            local_angles = _rope_angles(local_pos, cfg.head_dim, cfg.rope_frequency)
            global_angles = _rope_angles(global_pos, cfg.head_dim, cfg.rope_frequency)
        features = []
        for i, block in enumerate(self.blocks[: max(cfg.feature_layers) + 1]):
            alternating = cfg.alt_start is not None and i >= cfg.alt_start
            if alternating and i == cfg.alt_start:
                # the class token becomes the reference-view camera token (view 0 is the reference)
                x = torch.cat((self.camera_token[:, :1].expand(B, -1, -1), x[:, 1:]), dim=1)
            angles = None
            if cfg.rope_start is not None and i >= cfg.rope_start:
                angles = global_angles if alternating and i % 2 == 1 else local_angles
            x = block(x, angles)
            if i in cfg.feature_layers:
                features.append(self.norm(x)[:, 1:])
        return features


class StridedTokenMerging(nn.Module):
    """GuidedVLA's TokenMerging2D: LayerNorm over C, then a size x size strided Conv2d on the square patch grid:
    [B, g*g, C] -> [B, (g/size)^2, out_dim], merged token = row * (g / size) + col."""

    def __init__(self, in_dim: int, out_dim: int, size: int):
        super().__init__()
        self.merge = nn.Conv2d(in_dim, out_dim, kernel_size=size, stride=size)
        self.norm = nn.LayerNorm(in_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.norm(features)
        B, P, C = x.shape
        g = int(P**0.5)
        if g * g != P:
            raise ValueError(f"token merging needs a square patch grid, got {P} patches")
        x = x.view(B, g, g, C).permute(0, 3, 1, 2)  # [B, C, g, g]
        return self.merge(x).flatten(2).transpose(1, 2)


class DA3DepthEncoder(nn.Module):
    """The official `depth_module`: camera-0 images in [-1, 1] -> DA3 features of `cfg.feature_layers` (frozen,
    no grad, `precision`) -> one shared StridedTokenMerging per layer's features.

    Submodules and buffers carry the official names, so `depth_module.` + `state_dict()` keys are the official
    checkpoint's keys minus UNUSED_DEPTH_PREFIXES."""

    def __init__(self, cfg: DA3Config, out_dim: int, merge_size: int = 4, precision: str = "official"):
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r} is not one of {PRECISIONS}")
        self.precision = precision
        # empty containers: they only reproduce the official path da3_model.model.backbone.pretrained
        holder: nn.Module = self
        for name in BACKBONE_PATH[:-1]:
            holder.add_module(name, nn.Module())
            holder = getattr(holder, name)
        holder.add_module(BACKBONE_PATH[-1], DA3Backbone(cfg).requires_grad_(False))
        self.token_merging_model = StridedTokenMerging(cfg.embed_dim, out_dim, merge_size)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1))
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(3, 1, 1))

    @property
    def backbone(self) -> DA3Backbone:
        return self.da3_model.model.backbone.pretrained

    def autocast_dtype(self) -> torch.dtype | None:
        """The dtype the backbone runs under autocast, None for plain float32."""
        if self.precision == "official":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return {"float16_autocast": torch.float16, "bfloat16_autocast": torch.bfloat16}.get(self.precision)

    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images [B, 3, H, W] in [-1, 1] (camera 0; the official pipeline has resized them to 224) -> per
        feature layer [B, P, C] float32, no grad."""
        x = ((images + 1.0) * 0.5 - self.img_mean) / self.img_std
        dtype = self.autocast_dtype()
        with torch.no_grad(), torch.autocast(images.device.type, dtype=dtype, enabled=dtype is not None):
            return self.backbone(x)

    def merge(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Per layer [B, P, C] -> [B, P / size^2, out_dim] depth tokens (the merger is trainable)."""
        return [self.token_merging_model(f) for f in features]
