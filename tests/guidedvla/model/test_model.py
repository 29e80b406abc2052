"""The pi0 core: reference parity, openpi key names, and GuidedVLA's zero-init guarantee."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from guidedvla import reference
from guidedvla.config import GuidanceConfig, preset, third_quartile_layers
from guidedvla.model import Pi0Model
from tests.helpers import MINI, guided, perturb_weights, random_observation

F32_EPS = float(np.finfo(np.float32).eps)


def test_pi0_preset_has_the_openpi_state_dict(fixtures_dir):
    with torch.device("meta"):
        model = Pi0Model(preset("pi0"))
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    theirs = {}
    for line in (fixtures_dir / "pi0_full_keys.tsv").read_text().splitlines():
        key, shape, _ = line.split("\t")
        theirs[key] = json.loads(shape)
    assert ours == theirs


@pytest.mark.parametrize("attn_impl", ["sdpa", "eager"])
def test_reproduces_the_reference_pi0(fixtures_dir, attn_impl):
    diffs = reference.check(fixtures_dir / "pi0_reference", attn_impl=attn_impl)
    io = reference.load_fixture(fixtures_dir / "pi0_reference")[1]
    assert set(diffs) == {
        "loss",
        "sampled_actions",
        "attn_train",
        "attn_sample0",
        "suffix_out_train",
        "prefix_embs",
        "v_train",
    }
    assert diffs["attn_train"] <= 1e-5 and diffs["attn_sample0"] <= 1e-5
    assert diffs["prefix_embs"] <= 1e-5
    # loss, velocities and actions: within 16 float32 ulps of their largest magnitude
    for name in ("loss", "sampled_actions", "v_train", "suffix_out_train"):
        assert diffs[name] <= 16 * F32_EPS * float(io[name].abs().max()), (name, diffs[name])


def test_eager_attention_with_several_kv_heads_matches_sdpa():
    """GQA with 2 kv heads for 8 query heads: the eager path broadcasts k like the fused one."""
    kv2 = dataclasses.replace(
        MINI,
        lm=dataclasses.replace(MINI.lm, num_kv_heads=2),
        expert=dataclasses.replace(MINI.expert, num_kv_heads=2),
    )
    torch.manual_seed(0)
    model = Pi0Model.from_pi0(Pi0Model(kv2), GuidanceConfig(variant="all")).eval()
    perturb_weights(model)
    obs = random_observation(kv2)
    noise = torch.randn(2, kv2.action_horizon, 32, generator=torch.Generator().manual_seed(9))
    fused = model.sample_actions(obs, noise=noise)
    model.attn_impl = "eager"
    torch.testing.assert_close(model.sample_actions(obs, noise=noise), fused, atol=1e-5, rtol=1e-5)


def test_reference_check_is_not_tied_to_one_fixture(tmp_path):
    """check() rebuilds any size/camera count/batch from a fixture directory: write one for MINI (2 cameras,
    batch 3) from our eager path and compare the fused path against it."""
    import dataclasses

    cfg = dataclasses.replace(MINI, num_cameras=2)
    model = Pi0Model(cfg).eval()
    model.attn_impl = "eager"
    perturb_weights(model)
    obs = random_observation(cfg, batch=3)
    gen = torch.Generator().manual_seed(5)
    io = {
        "images": obs.images,
        "img_masks": obs.image_masks,
        "lang_tokens": obs.tokens,
        "lang_masks": obs.token_masks,
        "state": obs.state,
        "actions": torch.randn(3, cfg.action_horizon, 32, generator=gen),
        "noise": torch.randn(3, cfg.action_horizon, 32, generator=gen),
        "time": torch.tensor([0.2, 0.5, 0.9]),
        "sample_noise": torch.randn(3, cfg.action_horizon, 32, generator=gen),
    }
    io.update(reference.run(model, io))
    save_file({k: v.contiguous() for k, v in io.items()}, tmp_path / "io.safetensors")
    save_file(
        {k: v.clone().contiguous() for k, v in model.state_dict().items()}, tmp_path / "weights.safetensors"
    )
    lm, ex, vt = cfg.lm, cfg.expert, cfg.vision

    def gemma(g):
        return {
            "width": g.width,
            "depth": g.depth,
            "mlp_dim": g.mlp_dim,
            "num_heads": g.num_heads,
            "num_kv_heads": g.num_kv_heads,
            "head_dim": g.head_dim,
            "vocab_size": cfg.vocab_size,
        }

    (tmp_path / "config.json").write_text(
        json.dumps(
            {
                "paligemma_lm": gemma(lm),
                "action_expert": gemma(ex),
                "vision_tower": {
                    "hidden_size": vt.width,
                    "num_layers": vt.depth,
                    "num_heads": vt.num_heads,
                    "intermediate_size": vt.mlp_dim,
                    "patch_size": vt.patch_size,
                    "image_size": vt.image_size,
                },
                "num_cameras": 2,
                "max_token_len": cfg.max_token_len,
                "action_dim": 32,
                "action_horizon": cfg.action_horizon,
                "time_embedding": {"min_period": 4e-3, "max_period": 4.0},
            }
        )
    )
    diffs = reference.check(tmp_path)
    assert max(diffs.values()) < 1e-4 and diffs["prefix_embs"] == 0.0
    assert reference.check(tmp_path, attn_impl="eager")["sampled_actions"] == 0.0


def test_guided_layers_default_to_the_third_quartile():
    assert third_quartile_layers(18) == (9, 10, 11, 12)  # the public GuidedVLA default
    assert GuidanceConfig().layers(8) == (4, 5)


@pytest.mark.parametrize("variant", ["object", "skill", "depth", "all", "mixture"])
@pytest.mark.parametrize("fusion", ["zero_linear", "tanh_gate"])
def test_zero_init_branch_preserves_base_actions(variant, fusion):
    base = Pi0Model(MINI).eval()
    perturb_weights(base)
    obs, noise = random_observation(), torch.randn(2, MINI.action_horizon, 32)
    model = guided(variant, base, fusion=fusion)
    assert torch.equal(model.sample_actions(obs, noise=noise), base.sample_actions(obs, noise=noise))


def test_direct_add_fusion_does_change_the_base():
    """The ablation without a gate: the copied branch is added on top, so outputs move at step 0."""
    base = Pi0Model(MINI).eval()
    obs, noise = random_observation(), torch.randn(2, MINI.action_horizon, 32)
    model = guided("all", base, fusion="add")
    assert not torch.allclose(model.sample_actions(obs, noise=noise), base.sample_actions(obs, noise=noise))


def test_guided_model_has_the_public_guidedvla_names():
    keys = set(guided("all").state_dict())
    layer = "paligemma_with_expert.gemma_expert.model.layers.4.self_attn."
    for name in ("origin.q_proj.weight", "object_branch.q_proj.weight", "zero_conv.weight", "zero_conv.bias"):
        assert layer + name in keys
    assert "skill_head.weight" in keys and "depth_branch.kv.k_projectors.0.weight" in keys
    # head-wise gate: the branch q_proj carries one extra logit per head
    sd = guided("all").state_dict()
    assert sd[layer + "object_branch.q_proj.weight"].shape[0] == 8 * 16 + 8


def test_bf16_autocast_stays_close_to_float32():
    model = Pi0Model(MINI).eval()
    perturb_weights(model)
    obs = random_observation()
    actions = torch.randn(2, MINI.action_horizon, 32)
    noise, time = torch.randn_like(actions), torch.tensor([0.3, 0.7])
    with torch.no_grad():
        fp32 = model.compute_loss(obs, actions, noise, time).mean()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = model.compute_loss(obs, actions, noise, time).mean()
    assert torch.isfinite(bf16) and abs(float(bf16) - float(fp32)) < 0.05 * float(fp32)
