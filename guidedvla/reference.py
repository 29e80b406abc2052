"""Parity with the reference pi0 (lerobot 0.6.1 / openpi PyTorch) on stored test vectors.

`check(fixture_dir)` rebuilds the model from any directory in the format of `fixtures/pi0_reference`
(config.json with the dimensions, weights.safetensors with openpi key names, io.safetensors with inputs and
outputs), runs it on the stored inputs and returns the max abs difference of every stored output. Nothing about a
particular fixture (sizes, cameras, batch, masks) is assumed.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from guidedvla.capture import Capture
from guidedvla.config import GemmaConfig, Pi0Config, SiglipConfig
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation


def config_from_fixture(cfg: dict) -> Pi0Config:
    def gemma(d: dict) -> GemmaConfig:
        return GemmaConfig(
            width=d["width"],
            depth=d["depth"],
            mlp_dim=d["mlp_dim"],
            num_heads=d["num_heads"],
            num_kv_heads=d["num_kv_heads"],
            head_dim=d["head_dim"],
            rms_eps=d.get("rms_norm_eps", 1e-6),
            rope_theta=d.get("rope_theta", 10000.0),
        )

    vt = cfg["vision_tower"]
    return Pi0Config(
        lm=gemma(cfg["paligemma_lm"]),
        expert=gemma(cfg["action_expert"]),
        vision=SiglipConfig(
            width=vt["hidden_size"],
            depth=vt["num_layers"],
            mlp_dim=vt["intermediate_size"],
            num_heads=vt["num_heads"],
            patch_size=vt["patch_size"],
            image_size=vt["image_size"],
            layer_norm_eps=vt.get("layer_norm_eps", 1e-6),
        ),
        vocab_size=cfg["paligemma_lm"]["vocab_size"],
        num_cameras=cfg["num_cameras"],
        max_token_len=cfg["max_token_len"],
        action_dim=cfg["action_dim"],
        action_horizon=cfg["action_horizon"],
        num_steps=cfg.get("num_inference_steps", 10),
        min_period=cfg["time_embedding"]["min_period"],
        max_period=cfg["time_embedding"]["max_period"],
    )


def load_fixture(fixture_dir: str | Path) -> tuple[Pi0Model, dict[str, torch.Tensor]]:
    root = Path(fixture_dir)
    cfg = config_from_fixture(json.loads((root / "config.json").read_text()))
    model = Pi0Model(cfg)
    model.load_state_dict(load_file(root / "weights.safetensors"), strict=True)
    # .clone(): tensors from load_file can be unaligned, which changes GEMM rounding (fixture numerics_notes)
    io = {k: v.clone() for k, v in load_file(root / "io.safetensors").items()}
    return model.eval(), io


@torch.no_grad()
def run(model: Pi0Model, io: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our outputs for every output the fixture stores."""
    obs = Observation(
        images=io["images"],
        image_masks=io["img_masks"],
        tokens=io["lang_tokens"],
        token_masks=io["lang_masks"],
        state=io["state"],
    )
    every = Capture(layers=range(model.config.expert.depth), heads="all", path="attn", skill=False)
    out = model.forward(obs, io["actions"], io["noise"], io["time"], capture=every)
    actions, trace = model.sample_actions(obs, noise=io["sample_noise"], capture=every)
    return {
        "loss": out.loss,
        "v_train": out.v_t,
        "suffix_out_train": out.suffix_out,
        "attn_train": out.record.stack("pattern", "attn")[0],
        "sampled_actions": actions,
        "attn_sample0": trace.first.stack("pattern", "attn")[0],
        "prefix_embs": model.embed_prefix(obs)[0],
    }


def check(fixture_dir: str | Path, attn_impl: str = "sdpa") -> dict[str, float]:
    """Max abs difference between our outputs and every output stored in the fixture."""
    model, io = load_fixture(fixture_dir)
    model.attn_impl = attn_impl
    ours = run(model, io)
    return {k: float((ours[k].float() - io[k].float()).abs().max()) for k in ours if k in io}
