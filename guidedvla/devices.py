"""Where and in what precision a model runs: `--device auto|cpu|cuda[:N]` and `--dtype float32|bfloat16`.

`place_model` is the one place a model is moved. bfloat16 follows openpi's serving of pi0 on GPU
(`PaliGemmaWithExpertModel.to_bfloat16_for_selected_params`): the PaliGemma LM, the vision tower and the action
expert hold bfloat16 weights and run their matmuls in bfloat16, except the SigLIP patch and position embeddings
and every Gemma norm (input_layernorm, post_attention_layernorm, the final norm), which stay float32; the
projections outside the two streams (state, action and time in/out, the skill head, the depth pathway) stay
float32, so the actions are integrated in float32. The model takes its inputs on any device and returns
`sample_actions`' actions and captures on the observation's device in float32 (`Pi0Model.sample_actions`).
"""

from __future__ import annotations

import torch
from torch import nn

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}

# parameter-name fragments openpi keeps in float32 when it serves pi0 in bfloat16
KEEP_FLOAT32 = (
    "vision_tower.vision_model.embeddings.patch_embedding",
    "vision_tower.vision_model.embeddings.position_embedding",
    "input_layernorm",
    "post_attention_layernorm",
    "model.norm",
)


def resolve_device(name: str | torch.device | None) -> torch.device:
    """`auto` (or None): cuda if torch sees one, else cpu; any other name as torch spells it."""
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def resolve_dtype(name: str | torch.dtype | None) -> torch.dtype:
    """float32 (None) or bfloat16, by name or as a torch dtype."""
    if name is None:
        return torch.float32
    if isinstance(name, torch.dtype):
        return name
    return DTYPES[name]


def place_model(model: nn.Module, device=None, dtype=None) -> nn.Module:
    """Move `model` (a Pi0Model) to `device` in `dtype` (module doc: what bfloat16 casts), in place; returns it."""
    device, dtype = resolve_device(device), resolve_dtype(dtype)
    if device.type == "cuda" and dtype == torch.float32:  # float32 means float32: no TF32 matmuls or convs
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    model.to(device=device, dtype=torch.float32)
    if dtype != torch.float32:
        streams = model.paligemma_with_expert
        streams.to(dtype)
        for name, param in streams.named_parameters():
            if any(part in name for part in KEEP_FLOAT32):
                param.data = param.data.float()
    return model


def model_device(model: nn.Module) -> torch.device:
    """The device of the model's weights (cpu for a model without any)."""
    param = next(model.parameters(), None)
    return torch.device("cpu") if param is None else param.device
