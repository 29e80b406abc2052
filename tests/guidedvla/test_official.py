"""Official GuidedVLA checkpoints: parity with the official code's fixture, the importer's config inference on the
full released key list, and one-sentence refusals."""

import json
import re
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from guidedvla import reference
from guidedvla.capture import Capture, ClampObjectMass
from guidedvla.checkpoint import _fill_tied, load_checkpoint, official_config, save_checkpoint
from guidedvla.config import OFFICIAL_GUIDANCE, GuidanceConfig, preset
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation
from guidedvla.official import UNUSED_DEPTH_PREFIXES, drop_unused

OFFICIAL = "guidedvla_official_a"
F32_EPS = float(np.finfo(np.float32).eps)


@pytest.mark.parametrize("attn_impl", ["sdpa", "eager"])
def test_reproduces_every_output_of_the_official_guidedvla_code(fixtures_dir, attn_impl):
    official_diffs = reference.check(fixtures_dir / OFFICIAL, attn_impl=attn_impl)
    outputs = load_file(fixtures_dir / OFFICIAL / "outputs.safetensors")
    scalars = json.loads((fixtures_dir / OFFICIAL / "scalars.json").read_text())
    stored = set(outputs) | {k for k, v in scalars.items() if isinstance(v, float)}
    # every stored tensor is compared except the README's diagnostic (DA3 without autocast: test_da3 covers it)
    assert stored - set(official_diffs) == {"da3_features_fp32_noautocast", "loss_total_with_official_weights"}
    for name in ("origin_probs_train", "origin_probs_sample0", "depth_probs_train", "depth_probs_sample0"):
        assert official_diffs[name] <= 1e-5, (name, official_diffs[name])
    # everything else within 16 float32 ulps of the largest magnitude stored
    for name, diff in official_diffs.items():
        if "probs" in name or name == "prefix_pad_masks":
            continue
        scale = float(outputs[name].abs().max()) if name in outputs else abs(scalars[name])
        assert diff <= 16 * F32_EPS * max(scale, 1.0), (name, diff)
    assert official_diffs["prefix_pad_masks"] == 0.0


def meta_state(tsv) -> dict[str, torch.Tensor]:
    state = {}
    for line in tsv.read_text().splitlines()[1:]:
        key, shape, dtype = line.split("\t")
        dims = [int(d) for d in shape.split("x")] if shape else []
        state[key] = torch.empty(dims, device="meta", dtype=getattr(torch, dtype))
    return state


def test_the_full_size_released_key_list_infers_the_released_config_and_maps_one_to_one(fixtures_dir):
    """All 1,346 keys of the released pi0_libero_object_depth_skill checkpoint at pi0 size, on the meta
    device: the inferred config is the released one and every kept key is one of the model's."""
    state = meta_state(fixtures_dir / OFFICIAL / "full_size_state_dict_keys.tsv")
    assert len(state) == 1346
    kept = drop_unused(state)
    _fill_tied(kept)
    config, guidance = official_config(kept, fixtures_dir / OFFICIAL)
    assert config == preset("pi0")
    assert guidance == OFFICIAL_GUIDANCE
    with torch.device("meta"):
        model = Pi0Model(config, guidance)
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in kept.items()}
    # the two names we add: the tied embedding the file drops, and the expert's unused lm_head
    assert ours == theirs
    dropped = set(state) - set(kept)
    assert dropped and all(k.startswith(UNUSED_DEPTH_PREFIXES) for k in dropped)


def copy_fixture_folder(fixtures_dir, tmp_path):
    folder = tmp_path / "official"
    folder.mkdir()
    for name in ("model.safetensors", "config.json"):
        shutil.copy(fixtures_dir / OFFICIAL / name, folder / name)
    return folder


def test_load_checkpoint_opens_the_official_fixture_folder_with_its_official_semantics(fixtures_dir):
    model, extras = load_checkpoint(fixtures_dir / OFFICIAL)
    sizes = json.loads((fixtures_dir / OFFICIAL / "config.json").read_text())["sizes"]
    for ours, theirs in ((model.config.lm, sizes["paligemma_lm"]), (model.config.expert, sizes["action_expert"])):
        assert (ours.width, ours.depth, ours.mlp_dim, ours.num_heads, ours.num_kv_heads, ours.head_dim) == tuple(
            theirs[k] for k in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
        )
    vision = sizes["siglip"]
    assert (model.config.vision.width, model.config.vision.depth, model.config.vision.mlp_dim,
            model.config.vision.num_heads, model.config.vision.image_size) == (
        vision["hidden_size"], vision["num_hidden_layers"], vision["intermediate_size"],
        vision["num_attention_heads"], vision["image_size"])
    assert model.config.vocab_size == sizes["paligemma_lm"]["vocab_size"] and model.config.max_token_len == 48
    g = model.guidance
    assert model.guided_layers == (2, 3, 4, 5) and model.control_layers == tuple(range(6))
    assert (g.object_reads, g.skill_reads, g.depth_source, g.skill_num_classes) == ("origin", "origin", "da3", 4)
    assert g.da3.embed_dim == 40 and g.da3.num_heads == 2 and g.depth_token_dim == 64
    assert extras["guidedvla.source"] == "official" and "processor" not in extras  # no tokenizer, no stats


def test_an_official_checkpoint_with_a_key_that_maps_nowhere_is_refused_naming_it(fixtures_dir, tmp_path):
    folder = copy_fixture_folder(fixtures_dir, tmp_path)
    state = load_file(folder / "model.safetensors")
    state["depth_token_proj.extra_gate.weight"] = torch.zeros(3)
    save_file(state, folder / "model.safetensors")
    with pytest.raises(UserError, match=r"depth_token_proj\.extra_gate\.weight"):
        load_checkpoint(folder)


def test_guided_layers_of_a_non_released_depth_must_be_stated(fixtures_dir, tmp_path):
    folder = copy_fixture_folder(fixtures_dir, tmp_path)
    (folder / "config.json").write_text(json.dumps({"sizes": json.loads(
        (fixtures_dir / OFFICIAL / "config.json").read_text())["sizes"]}))
    with pytest.raises(UserError, match="guided_layer_indices in a config.json"):
        load_checkpoint(folder)


def fixture_observation(fixtures_dir) -> Observation:
    inputs = {k: v.clone() for k, v in load_file(fixtures_dir / OFFICIAL / "inputs.safetensors").items()}
    return Observation(
        inputs["images"], inputs["image_masks"], inputs["tokenized_prompt"], inputs["tokenized_prompt_mask"],
        inputs["state"],
    ), inputs


def test_object_heads_are_captured_and_clamped_where_the_official_loss_reads_them(fixtures_dir):
    """Official config: object and skill heads live in the origin attention (expert.l.attn), depth heads in
    the branch; a capture with path "auto" and a clamp of the "object" heads touch exactly those."""
    model, _ = load_checkpoint(fixtures_dir / OFFICIAL)
    obs, inputs = fixture_observation(fixtures_dir)
    noise = inputs["sample_noise"]
    capture = Capture(heads="all", path="auto", head_outputs=True)
    _, trace = model.sample_actions(obs, noise=noise, capture=capture)
    rec = trace.first
    assert rec.heads["expert.2.attn.pattern"] == (0, 1, 2, 3, 6, 7)
    assert rec.heads["expert.2.branch.depth_pattern"] == (4, 5)
    # "auto" joins each layer's heads from both places, in head order
    head_out, layers, heads = rec.stack("head_out")
    assert layers == [2, 3, 4, 5] and heads == tuple(range(8)) and head_out.shape[:3] == (4, 2, 8)
    assert torch.equal(head_out[0, :, 4:6], rec.get("expert.2.branch", "head_out"))
    clamp = ClampObjectMass(1.0, inputs["object_maps"])
    _, clamped = model.sample_actions(obs, noise=noise, capture=Capture(heads="object"), intervene=[clamp])
    probs = clamped.first.get("expert.2.attn", "pattern")  # [B, 2, Q, S]
    image = probs[:, :, 1:, : inputs["object_maps"].shape[1] * inputs["object_maps"].shape[2]]
    mass = (image * inputs["object_maps"].reshape(2, 1, 1, -1)).sum(-1)
    assert torch.allclose(mass, torch.ones_like(mass), atol=1e-5)


def test_an_imported_official_model_saved_in_our_format_reloads_to_the_same_actions(fixtures_dir, tmp_path):
    model, extras = load_checkpoint(fixtures_dir / OFFICIAL)
    obs, inputs = fixture_observation(fixtures_dir)
    before = model.sample_actions(obs, noise=inputs["sample_noise"])
    save_checkpoint(tmp_path / "ours.safetensors", model, extras)
    again, again_extras = load_checkpoint(tmp_path / "ours.safetensors")
    assert again.guidance == model.guidance and again_extras == extras
    assert torch.equal(again.sample_actions(obs, noise=inputs["sample_noise"]), before)


@pytest.mark.parametrize("variant", ["object", "skill", "depth", "all", "mixture"])
def test_the_project_variants_keep_every_factor_on_the_guided_layers_branch(variant):
    g = GuidanceConfig(variant=variant)
    assert g.head_reads(8) == ("branch",) * 8
    assert (g.control_layers, g.branch_init, g.depth_source) == ("guided", "copy", "tiny")
    assert g.control_layer_indices(8) == g.layers(8)


def test_heads_of_a_factor_the_variant_does_not_use_are_free_heads_where_they_are_read():
    """An official object-only model: heads 4, 5 are ordinary heads, read in the origin like the other free
    heads (not in the branch, where a depth model's depth heads would be)."""
    from guidedvla.train import OFFICIAL_SEMANTICS

    assert GuidanceConfig(variant="object", **OFFICIAL_SEMANTICS).head_reads(8) == ("attn",) * 8
    assert GuidanceConfig(variant="depth", **OFFICIAL_SEMANTICS).head_reads(8)[4:6] == ("branch", "branch")


def test_da3_needs_one_feature_layer_per_guided_layer():
    from guidedvla.config import DA3Config

    with pytest.raises(ValueError, match="one feature layer per guided layer"):
        GuidanceConfig(depth_source="da3", da3=DA3Config(), guided_layers=(1, 2))


def test_official_weights_under_another_file_name_load_from_that_file(fixtures_dir, tmp_path):
    shutil.copy(fixtures_dir / OFFICIAL / "model.safetensors", tmp_path / "step_30000.safetensors")
    shutil.copy(fixtures_dir / OFFICIAL / "config.json", tmp_path / "config.json")
    model, extras = load_checkpoint(tmp_path / "step_30000.safetensors")
    assert model.guided_layers == (2, 3, 4, 5) and extras["guidedvla.source"] == "official"


def test_a_tokenizer_without_norm_stats_opens_for_inspection_and_the_data_commands_say_what_is_missing(
    fixtures_dir, tmp_path
):
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import processor_for
    from tests.helpers import sentencepiece_model

    folder = copy_fixture_folder(fixtures_dir, tmp_path)
    (tmp_path / "tokenizer.model").write_bytes(sentencepiece_model(200))
    model, extras = load_checkpoint(folder, tokenizer=tmp_path / "tokenizer.model")
    assert "processor" not in extras and "assets" in extras["guidedvla.missing"]
    dataset = LeRobotV3Dataset(fixtures_dir / "lerobot_v3" / "sample_a")
    with pytest.raises(UserError, match=r"cannot read data: .*assets"):
        processor_for(model.config, extras, dataset)


def test_an_official_checkpoint_whose_factors_no_variant_holds_is_refused(fixtures_dir, tmp_path):
    folder = copy_fixture_folder(fixtures_dir, tmp_path)
    state = load_file(folder / "model.safetensors")
    save_file({k: v for k, v in state.items() if not k.startswith("skill_head.")}, folder / "model.safetensors")
    with pytest.raises(UserError, match=r"object \+ depth .*no GuidanceConfig variant"):
        load_checkpoint(folder)


def test_a_layer_with_the_origin_but_no_branch_is_refused_naming_the_key(fixtures_dir, tmp_path):
    folder = copy_fixture_folder(fixtures_dir, tmp_path)
    state = load_file(folder / "model.safetensors")
    key = "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.object_branch.q_proj.weight"
    del state[key]
    save_file(state, folder / "model.safetensors")
    with pytest.raises(UserError, match=re.escape(key)):
        load_checkpoint(folder)


def test_official_semantics_put_the_object_and_skill_gradients_on_the_origin_heads():
    """object_reads/skill_reads "origin": the object loss's probabilities and the skill features come from the
    pretrained attention, so their gradients reach origin q_proj and never the branch's."""
    from guidedvla.losses import object_grounding_loss, object_key_mask
    from guidedvla.train import OFFICIAL_SEMANTICS
    from tests.helpers import MINI, perturb_weights, random_observation

    model = Pi0Model.from_pi0(Pi0Model(MINI), GuidanceConfig(variant="all", **OFFICIAL_SEMANTICS))
    perturb_weights(model)
    assert model.control_layers == tuple(range(MINI.expert.depth))
    obs = random_observation(MINI)
    layout = model.key_layout()
    maps = torch.zeros(2, MINI.num_cameras, MINI.tokens_per_view)
    maps[:, 0, :4] = 1
    out = model.forward(obs, torch.randn(2, MINI.action_horizon, 32), guidance_losses=True)
    # the last guided layer's branch feeds only later layers: neither loss may reach it
    layer = model.guided_layers[-1]
    attn = model.expert_layers[layer].self_attn
    for loss in (
        object_grounding_loss(out.object_probs[layer], object_key_mask(maps, torch.ones(2, 3), layout.num_keys),
                              layout),
        out.skill_logits.sum(),
    ):
        model.zero_grad()
        loss.backward(retain_graph=True)
        assert attn.origin.q_proj.weight.grad.abs().sum() > 0
        branch = attn.object_branch.q_proj.weight.grad
        assert branch is None or branch.abs().sum() == 0


def test_the_depth_noise_mixing_works_on_the_da3_features_of_every_depth_layer(fixtures_dir):
    """MixDepth mixes DA3's per-layer features (stacked on the channel axis, statistics per layer's channel):
    delta 1 is the clean path, delta 0 carries no trace of the image, and the sampled actions move with it."""
    from guidedvla.capture import MixDepth
    from guidedvla.model.depth import channel_stats

    model, _ = load_checkpoint(fixtures_dir / OFFICIAL)
    obs, inputs = fixture_observation(fixtures_dir)
    feats = model.depth_features(obs)
    groups, width = len(model.guided_layers), model.guidance.da3.embed_dim
    assert feats.shape == (2, groups * width, 16, 16)
    mean, std = channel_stats(feats)
    clean = model.depth_kv(obs)
    assert all(torch.equal(a[0], b[0]) for a, b in zip(clean, model.depth_kv(obs, [MixDepth(1.0)]), strict=True))
    other = Observation(obs.images.flip(0), obs.image_masks, obs.tokens, obs.token_masks, obs.state)
    pure = [model.depth_kv(o, [MixDepth(0.0, seed=4, mean=mean, std=std)]) for o in (obs, other)]
    assert all(torch.equal(a[0], b[0]) for a, b in zip(*pure, strict=True))  # no trace of the image
    assert not torch.equal(pure[0][0][0], clean[0][0])
    noise = inputs["sample_noise"]
    mixed = model.sample_actions(obs, noise=noise, intervene=[MixDepth(0.0, seed=4, mean=mean, std=std)])
    assert not torch.allclose(mixed, model.sample_actions(obs, noise=noise))


def test_soft_object_maps_weigh_the_keys_as_the_official_object_loss_does():
    """The official loss uses the map values as key weights (w = map x view-valid): mass = sum_k mean_h p w,
    -log(max(mass, 1e-6)) over valid (sample, action) pairs. Binary maps are the paper's M; soft ones count."""
    from guidedvla.capture import KeyLayout
    from guidedvla.losses import object_grounding_loss, object_key_mask

    gen = torch.Generator().manual_seed(0)
    layout = KeyLayout(num_cameras=3, tokens_per_view=4, num_language=2, action_horizon=3)
    B, n, Q, S = 2, 2, 4, layout.num_keys
    probs = torch.softmax(torch.randn(B, n, Q, S, generator=gen), -1)
    maps = torch.rand(B, 3, 4, generator=gen) * 0.5
    valid = torch.tensor([[True, True, False], [True, False, False]])
    w = torch.zeros(B, S)
    w[:, :12] = (maps * valid[..., None]).reshape(B, 12)
    mass = (probs[:, :, 1:].mean(1) * w[:, None]).sum(-1)  # [B, A], the official arithmetic
    official = (-torch.log(mass.clamp_min(1e-6))).mean()
    ours = object_grounding_loss(probs, object_key_mask(maps, valid, S), layout)
    assert torch.allclose(ours, official, rtol=1e-6)


def test_the_sweeps_refuse_an_official_checkpoint_before_any_cell(fixtures_dir, tmp_path):
    from probes.sweep import SweepConfig, run_sweep

    with pytest.raises(UserError, match="official GuidedVLA checkpoint: the sweeps fine-tune"):
        run_sweep(SweepConfig("depth", levels=(0.5,)), fixtures_dir / OFFICIAL, fixtures_dir, tmp_path / "s")
    assert not (tmp_path / "s").exists()
