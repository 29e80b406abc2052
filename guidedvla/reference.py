"""Parity with the reference implementations on stored test vectors.

`check(fixture_dir)` accepts a directory in either reference format, runs our model on its stored inputs and
returns the max abs difference of every stored output:
  pi0 (lerobot 0.6.1 / openpi PyTorch), `fixtures/pi0_reference`: config.json with the dimensions,
    weights.safetensors with openpi key names, io.safetensors with inputs and outputs;
  the official GuidedVLA code, `fixtures/guidedvla_official_a`: an official checkpoint folder (model.safetensors,
    config.json with the official Pi0Config fields and sizes) with inputs.safetensors, outputs.safetensors and
    scalars.json; the model is loaded by the importer (`guidedvla.checkpoint.import_official`), so the check
    also covers the config inference.
Nothing about a particular fixture (sizes, cameras, batch, masks, layers) is assumed.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from guidedvla.capture import Capture
from guidedvla.config import GemmaConfig, Pi0Config, SiglipConfig
from guidedvla.model import Pi0Model
from guidedvla.model.pi0 import create_sinusoidal_pos_embedding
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
        family="pi05" if cfg["action_expert"].get("use_adarms") else "pi0",
    )


def load_fixture(fixture_dir: str | Path) -> tuple[Pi0Model, dict[str, torch.Tensor]]:
    root = Path(fixture_dir)
    cfg = config_from_fixture(json.loads((root / "config.json").read_text()))
    model = Pi0Model(cfg)
    model.load_state_dict(load_file(root / "weights.safetensors"), strict=True)
    # .clone(): tensors from load_file can be unaligned, which changes GEMM rounding (fixture numerics_notes)
    io = {k: v.clone() for k, v in load_file(root / "io.safetensors").items()}
    return model.eval(), io


def fixture_observation(io: dict[str, torch.Tensor]) -> Observation:
    """The model input a pi0 / pi0.5 reference fixture stores (pi0.5 reads `state` only through the prompt)."""
    return Observation(
        images=io["images"],
        image_masks=io["img_masks"],
        tokens=io["lang_tokens"],
        token_masks=io["lang_masks"],
        state=io["state"],
    )


@torch.no_grad()
def run(model: Pi0Model, io: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our outputs for every output the fixture stores."""
    obs = fixture_observation(io)
    every = Capture(layers=range(model.config.expert.depth), heads="all", path="attn", skill=False)
    out = model.forward(obs, io["actions"], io["noise"], io["time"], capture=every)
    actions, trace = model.sample_actions(obs, noise=io["sample_noise"], capture=every)
    result = {
        "loss": out.loss,
        "v_train": out.v_t,
        "suffix_out_train": out.suffix_out,
        "attn_train": out.record.stack("pattern", "attn")[0],
        "sampled_actions": actions,
        "attn_sample0": trace.first.stack("pattern", "attn")[0],
        "prefix_embs": model.embed_prefix(obs)[0],
    }
    if model.config.family == "pi05":
        result |= pi05_time_conditioning(model, io)
    return result


def pi05_time_conditioning(model: Pi0Model, io: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """pi0.5's time path, as the pi05 fixture stores it: the sinusoidal embedding, the adaRMS condition and every
    expert norm's modulation [scale | shift | gate] (layer norms in order, then the final norm), the action
    tokens, and per Euler step its time, condition and velocity."""
    cfg = model.config
    time_emb = create_sinusoidal_pos_embedding(io["time"], cfg.expert.width, cfg.min_period, cfg.max_period)
    _, _, cond = model.embed_suffix(None, io["actions"], io["time"])
    expert = model.paligemma_with_expert.gemma_expert.model
    norms = [n for layer in expert.layers for n in (layer.input_layernorm, layer.post_attention_layernorm)]
    t = io["time"][:, None, None]
    x_t = t * io["noise"] + (1 - t) * io["actions"]
    out = {
        "time_emb_train": time_emb,
        "adarms_cond_train": cond,
        "adarms_mod_train": torch.stack([n.dense(cond) for n in [*norms, expert.norm]]),
        "action_emb_train": model.action_in_proj(x_t),
    }
    obs = fixture_observation(io)
    cache = model.encode_prefix(obs)
    steps = io["v_sample"].shape[0] if "v_sample" in io else cfg.num_steps
    x, dt, times, conds, velocities = io["sample_noise"], -1.0 / steps, [], [], []
    for k in range(steps):
        time = torch.tensor(1.0 + k * dt, dtype=torch.float32).expand(obs.batch_size)
        v, _ = model.denoise_step(obs.state, cache, x, time)
        times.append(time[0])
        conds.append(model.embed_suffix(None, x, time)[2])
        velocities.append(v)
        x = x + dt * v
    return out | {
        "sample_times": torch.stack(times),
        "adarms_cond_sample": torch.stack(conds),
        "v_sample": torch.stack(velocities),
    }


def is_official_fixture(root: Path) -> bool:
    return (root / "outputs.safetensors").exists() and (root / "model.safetensors").exists()


def load_official_fixture(root: str | Path):
    """(model, inputs, outputs, scalars) of a fixture written by the official GuidedVLA code."""
    from guidedvla.checkpoint import import_official

    root = Path(root)
    model, _ = import_official(root)
    # .clone(): tensors from load_file can be unaligned, which changes GEMM rounding
    inputs = {k: v.clone() for k, v in load_file(root / "inputs.safetensors").items()}
    outputs = {k: v.clone() for k, v in load_file(root / "outputs.safetensors").items()}
    return model.eval(), inputs, outputs, json.loads((root / "scalars.json").read_text())


@torch.no_grad()
def run_official(
    model: Pi0Model, inputs: dict[str, torch.Tensor], num_steps: int | None = None
) -> dict[str, torch.Tensor]:
    """Our values of every output the official fixture stores (its README names them), same axes; sampling
    with `num_steps` Euler steps (default: the config's)."""
    from guidedvla.losses import object_grounding_loss, object_key_mask, skill_kl_loss
    from guidedvla.model.depth import split_layer_features

    obs = Observation(
        images=inputs["images"],
        image_masks=inputs["image_masks"],
        tokens=inputs["tokenized_prompt"],
        token_masks=inputs["tokenized_prompt_mask"],
        state=inputs["state"],
    )
    g, layers = model.guidance, list(model.guided_layers)
    N = model.config.expert.num_heads
    obj, skill, depth = (g.heads(k, N) for k in ("object", "skill", "depth"))
    q0 = model.key_layout().actions.start - model.key_layout().prefix_len
    every = Capture(layers=layers, heads="all", path="auto", head_outputs=True)
    out = model.forward(
        obs, inputs["actions"], inputs["noise"], inputs["time"], capture=every, guidance_losses=True
    )
    layout = model.key_layout()
    key_mask = object_key_mask(inputs["object_maps"], inputs["object_masks"], layout.num_keys)
    per_layer = torch.stack([object_grounding_loss(out.object_probs[i], key_mask, layout) for i in layers])

    def heads_of(rec, kind: str, field: str, heads) -> torch.Tensor:  # [L, B, n, ...] for `heads`
        rows = []
        for i in layers:
            name = f"expert.{i}.{kind}"
            have = rec.heads[f"{name}.{field}"]
            rows.append(rec.get(name, field)[:, [have.index(h) for h in heads]])
        return torch.stack(rows)

    result = {
        "v_train": out.v_t,
        "loss_main": out.loss.mean(),
        "object_loss_per_layer": per_layer,
        "loss_object": per_layer.mean(),
        "skill_logits": out.skill_logits,
        "loss_skill": skill_kl_loss(out.skill_logits, inputs["skill_soft"]),
        "skill_features_pooled": heads_of(out.record, g.reads("skill"), "head_out", skill)[:, :, :, q0:].mean(
            (2, 3)
        ),
        "origin_probs_train": heads_of(out.record, g.reads("object"), "pattern", obj),
        "depth_probs_train": heads_of(out.record, "branch", "depth_pattern", depth),
        "depth_out_train": heads_of(out.record, "branch", "head_out", depth),
        "prefix_embs": model.embed_prefix(obs)[0],
        "prefix_pad_masks": model.embed_prefix(obs)[1],
    }
    infer = model.forward(
        obs,
        torch.zeros_like(inputs["actions"]),
        torch.zeros_like(inputs["noise"]),
        torch.full_like(inputs["time"], SKILL_INFER_TIME),
        capture=Capture(layers=layers, heads="skill", path="auto", patterns=False, depth_patterns=False),
    )
    result["skill_logits_infer"] = infer.skill_logits
    first = Capture(layers=layers, heads="all", path="auto", head_outputs=True, steps="first")
    steps = num_steps or model.config.num_steps
    cache = model.encode_prefix(obs)
    x, dt, velocities = inputs["sample_noise"], -1.0 / steps, []
    for k in range(steps):
        time = torch.tensor(1.0 + k * dt, dtype=torch.float32).expand(obs.batch_size)
        v, rec = model.denoise_step(obs.state, cache, x, time, first if k == 0 else None)
        if k == 0:
            result["origin_probs_sample0"] = heads_of(rec, g.reads("object"), "pattern", obj)
            result["depth_probs_sample0"] = heads_of(rec, "branch", "depth_pattern", depth)
            result["depth_out_sample0"] = heads_of(rec, "branch", "head_out", depth)
        velocities.append(v)
        x = x + dt * v
    result["v_sample_steps"] = torch.stack(velocities)
    result["sampled_actions"] = x
    if model.uses_da3:
        feats = model.depth_module.features(obs.images[:, 0])
        result["da3_features"] = torch.stack(feats)
        tokens = model.depth_module.merge(split_layer_features(model.depth_features(obs), len(layers)))
        result["depth_tokens_merged"] = torch.stack(tokens)
        kv = model.depth_kv(obs)
        result["depth_k"] = torch.stack([k for k, _ in kv])
        result["depth_v"] = torch.stack([v for _, v in kv])
    return result


SKILL_INFER_TIME = 0.001  # the official compute_skill_logits_for_infer: t = 0.001, x_t = 0


def check(fixture_dir: str | Path, attn_impl: str = "sdpa") -> dict[str, float]:
    """Max abs difference between our outputs and every output stored in the fixture (for the official
    fixture its scalars too: loss_main, loss_object, loss_skill)."""
    root = Path(fixture_dir)
    if is_official_fixture(root):
        model, inputs, outputs, scalars = load_official_fixture(root)
        model.attn_impl = attn_impl
        steps = outputs["v_sample_steps"].shape[0] if "v_sample_steps" in outputs else None
        ours = run_official(model, inputs, steps)
        stored = dict(outputs) | {k: torch.tensor(v) for k, v in scalars.items() if isinstance(v, float)}
        # a camera masked in the whole batch is not encoded (its tokens are never attended; the official code
        # runs SigLIP on its pixels anyway): prefix embeddings compare on the valid tokens
        valid = stored["prefix_pad_masks"][..., None]
        ours["prefix_embs"], stored["prefix_embs"] = ours["prefix_embs"] * valid, stored["prefix_embs"] * valid
        return {
            k: float((ours[k].float() - stored[k].float()).abs().max()) for k in ours if k in stored
        }
    model, io = load_fixture(fixture_dir)
    model.attn_impl = attn_impl
    ours = run(model, io)
    stored = dict(io)
    # as above: a camera masked in the whole batch is not encoded, so prefix embeddings compare on valid tokens
    valid = model.embed_prefix(fixture_observation(io))[1][..., None]
    ours["prefix_embs"], stored["prefix_embs"] = ours["prefix_embs"] * valid, stored["prefix_embs"] * valid
    return {k: float((ours[k].float() - stored[k].float()).abs().max()) for k in ours if k in stored}
