"""Import of checkpoints written by the public GuidedVLA code (the released `pi0_libero_object_depth_skill`).

An official checkpoint is a folder: `model.safetensors` (the trainer's `save_model`: no config, `lm_head` kept
and `embed_tokens` dropped) and `assets/<repo>/norm_stats.json` (openpi z-score stats). What the weights do not
say comes from the released config (notes/guidedvla-official.md), from an optional `config.json` beside the
weights holding the official `Pi0Config` fields (`guided_layer_indices`, `object_head_indices`, ...; top level or
under `model_config.fields`, as the reference fixture writes it) and from the arguments:

    layers with `self_attn.origin.*`      -> the factor branch's layers (`control_layers`: all, or the guided)
    rows of `object_branch.q_proj`        -> the head-wise gate (N*H + N rows) or none (N*H)
    `skill_head.weight` rows              -> skill classes
    `depth_token_proj.k_projectors.{g}`   -> depth groups (one per guided layer), depth-token width, bias
    `depth_module.da3_model...`           -> the Depth Anything 3 backbone's sizes

The model then computes what the official code computes: object and skill heads read the origin attention,
depth heads the branch, the branch fused by `zero_conv` in every layer that has one. The modules of DA3 that the
depth heads never read (its DPT head and camera encoder/decoder) are left out; every other key must map, or
the import stops with one sentence naming the keys. The token merger is loaded from the checkpoint: the
release commit 04be059e's `load_pytorch` left it at random init (a torch.compile wrapper hid its keys), a bug
fixed in later commits; we reproduce the fixed behaviour.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any

import torch

from guidedvla.config import OFFICIAL_GUIDANCE, GuidanceConfig, Pi0Config
from guidedvla.errors import UserError
from guidedvla.model.da3 import BACKBONE_PREFIX as DA3_PREFIX
from guidedvla.model.da3 import UNUSED_DEPTH_PREFIXES, da3_config_from_state

EXPERT_LAYERS = "paligemma_with_expert.gemma_expert.model.layers."
ORIGIN = re.compile(re.escape(EXPERT_LAYERS) + r"(\d+)\.self_attn\.origin\.")
DEPTH_K = re.compile(r"depth_token_proj\.k_projectors\.(\d+)\.weight")
TOKENIZER_NAMES = ("tokenizer.model", "paligemma_tokenizer.model")


def is_official(state: dict[str, torch.Tensor]) -> bool:
    """Whether a state dict is in the official GuidedVLA layout (expert layers with `self_attn.origin.*`)."""
    return any(ORIGIN.match(k) for k in state)


def official_hints(folder: Path) -> dict[str, Any]:
    """The official Pi0Config fields and head counts a `config.json` beside the weights states ({} without one).

    Reads `guided_layer_indices`, `object/depth/skill_head_indices`, `skill_num_classes`, `max_token_len`,
    `action_horizon`, `object_use_control`, `skill_use_control`, `depth_use_control` (top level or under
    `model_config.fields`), and the SigLIP and DA3 head counts (not in the weights) under `sizes`."""
    path = folder / "config.json"
    if not path.exists():
        return {}
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{path} is not valid JSON ({err}); fix or remove it") from None
    fields = cfg.get("model_config", {}).get("fields", cfg) if isinstance(cfg, dict) else {}
    hints = {k: fields[k] for k in (
        "guided_layer_indices", "object_head_indices", "depth_head_indices", "skill_head_indices",
        "skill_num_classes", "max_token_len", "action_horizon", "object_use_control", "skill_use_control",
        "depth_use_control", "use_object_loss", "use_skill_loss", "use_depth",
    ) if k in fields}
    sizes = cfg.get("sizes", {}) if isinstance(cfg, dict) else {}
    if "num_attention_heads" in sizes.get("siglip", {}):
        hints["vision_heads"] = int(sizes["siglip"]["num_attention_heads"])
    if "num_heads" in sizes.get("depth_anything_3", {}):
        hints["da3_heads"] = int(sizes["depth_anything_3"]["num_heads"])
    return hints


def _refuse(path: Path, keys: list[str], why: str) -> UserError:
    some = ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
    return UserError(f"official checkpoint {path} cannot be mapped: {why} ({some})")


def guidance_from_keys(
    state: dict[str, torch.Tensor],
    depth: int,
    num_heads: int,
    head_dim: int,
    path: Path,
    hints: dict[str, Any],
    image_size: int = 224,
) -> GuidanceConfig:
    """The GuidanceConfig of an official state dict (module docstring); `hints` as `official_hints`;
    `image_size`: of the camera-0 images the depth encoder reads (the depth-token grid follows from it)."""
    branch_layers = sorted({int(m.group(1)) for k in state if (m := ORIGIN.match(k))})
    groups = sorted({int(m.group(1)) for k in state if (m := DEPTH_K.match(k))})
    guided = hints.get("guided_layer_indices")
    if guided is None:
        count = len(groups) or len(OFFICIAL_GUIDANCE.guided_layers)
        if depth == 18 and count == len(OFFICIAL_GUIDANCE.guided_layers):
            guided = OFFICIAL_GUIDANCE.guided_layers  # the released config
        else:
            raise UserError(
                f"official checkpoint {path} has {depth} expert layers and {count} depth groups, so its guided "
                "layers are not the released ones; write them as guided_layer_indices in a config.json beside "
                "model.safetensors"
            )
    guided = tuple(int(i) for i in guided)
    if branch_layers == list(range(depth)):
        control = "all"
    elif branch_layers == sorted(guided):
        control = "guided"
    else:
        raise _refuse(
            path,
            [f"{EXPERT_LAYERS}{i}.self_attn.origin.*" for i in branch_layers],
            f"control branches in layers {branch_layers} are neither every layer nor the guided {list(guided)}",
        )
    q_key = f"{EXPERT_LAYERS}{branch_layers[0]}.self_attn.object_branch.q_proj.weight"
    if q_key not in state:
        raise _refuse(path, [q_key], "a layer with self_attn.origin has no control branch")
    q_rows = state[q_key].shape[0]
    if q_rows not in (num_heads * head_dim, num_heads * head_dim + num_heads):
        raise _refuse(
            path,
            [f"{EXPERT_LAYERS}{branch_layers[0]}.self_attn.object_branch.q_proj.weight"],
            f"the branch q_proj has {q_rows} rows, not {num_heads}x{head_dim} (+{num_heads} gate rows)",
        )
    has_depth, has_skill = bool(groups), "skill_head.weight" in state
    if has_depth and len(groups) != len(guided):
        raise _refuse(
            path, [f"depth_token_proj.k_projectors.{g}.weight" for g in groups],
            f"{len(groups)} depth groups for {len(guided)} guided layers",
        )
    if not hints.get("depth_use_control", True):
        raise UserError(
            f"official checkpoint {path}: depth_use_control=False (depth heads in the origin) is not supported"
        )
    # the weights show the skill head and the depth path; the object loss leaves no trace (the released config
    # and a config.json's use_object_loss say)
    factors = (bool(hints.get("use_object_loss", True)), has_skill, has_depth)
    variants = {(True, True, True): "all", (True, False, False): "object", (False, True, False): "skill",
                (False, False, True): "depth"}
    if factors not in variants:
        named = [f for f, on in zip(("object", "skill", "depth"), factors, strict=True) if on] or ["no factor"]
        raise UserError(
            f"official checkpoint {path} has the factors {' + '.join(named)} (skill_head: {has_skill}, "
            f"depth_token_proj: {has_depth}), which no GuidanceConfig variant holds; set use_object_loss in a "
            "config.json beside model.safetensors if the object loss was off"
        )
    fields: dict[str, Any] = {
        "variant": variants[factors],
        "guided_layers": guided,
        "control_layers": control,
        "headwise_gate": q_rows > num_heads * head_dim,
        "object_reads": "branch" if hints.get("object_use_control", False) else "origin",
        "skill_reads": "branch" if hints.get("skill_use_control", False) else "origin",
    }
    for ours, theirs in (("object_heads", "object_head_indices"), ("depth_heads", "depth_head_indices"),
                         ("skill_heads", "skill_head_indices")):
        if theirs in hints:
            fields[ours] = tuple(int(h) for h in hints[theirs])
    if has_skill:
        fields["skill_num_classes"] = int(state["skill_head.weight"].shape[0])
    if has_depth:
        k0 = state["depth_token_proj.k_projectors.0.weight"]
        if "depth_token_proj.k_projectors.0.bias" not in state:
            raise _refuse(path, ["depth_token_proj.k_projectors.0.bias"], "the depth projector has no bias")
        fields["depth_token_dim"] = int(k0.shape[1])
        da3 = da3_config_from_state(
            state, DA3_PREFIX, num_heads=hints.get("da3_heads"), source=f"official checkpoint {path}"
        )
        merge = state.get("depth_module.token_merging_model.merge.weight")
        if merge is None:
            raise _refuse(path, ["depth_module.token_merging_model.merge.weight"], "the depth path has no merger")
        fields["da3"] = da3
        fields["depth_grid"] = image_size // da3.patch_size // merge.shape[-1]  # 224 / 14 / 4 = 4
    else:
        fields.update(depth_source="tiny", da3=None)
    try:
        return dataclasses.replace(OFFICIAL_GUIDANCE, **fields)
    except ValueError as err:
        raise UserError(f"official checkpoint {path} (with its config.json) does not fit: {err}") from None


def drop_unused(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The state dict without the DA3 modules the depth heads never read."""
    return {k: v for k, v in state.items() if not k.startswith(UNUSED_DEPTH_PREFIXES)}


def find_tokenizer(folder: Path, tokenizer: str | Path | None) -> Path | None:
    """The SentencePiece tokenizer: the given path, else a `tokenizer.model` beside the weights, else None."""
    if tokenizer is not None:
        return Path(tokenizer).expanduser()
    return next((folder / n for n in TOKENIZER_NAMES if (folder / n).exists()), None)


def base_config(config: Pi0Config, hints: dict[str, Any]) -> Pi0Config:
    """Pi0Config with the token length and horizon the official config states (defaults 48 and 50)."""
    return dataclasses.replace(
        config,
        max_token_len=int(hints.get("max_token_len", config.max_token_len)),
        action_horizon=int(hints.get("action_horizon", config.action_horizon)),
    )
