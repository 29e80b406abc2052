"""pi0.5: lerobot parity on the pi05 fixture, the full-size keys, checkpoint import, and the guided heads on its
expert."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from guidedvla import reference
from guidedvla.capture import Capture
from guidedvla.checkpoint import import_pi0, imported_tokenizer, load_checkpoint
from guidedvla.config import GuidanceConfig, preset
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from tests.helpers import perturb_weights, random_observation

F32_EPS = float(np.finfo(np.float32).eps)
PI05 = "pi05_reference"


@pytest.mark.parametrize("attn_impl", ["sdpa", "eager"])
def test_reproduces_the_lerobot_pi05(fixtures_dir, attn_impl):
    diffs = reference.check(fixtures_dir / PI05, attn_impl=attn_impl)
    io = reference.load_fixture(fixtures_dir / PI05)[1]
    stored = set(io) - {"images", "img_masks", "lang_tokens", "lang_masks", "state", "state_bins", "actions",
                        "noise", "time", "sample_noise"}
    assert set(diffs) == stored  # every stored output is compared
    assert diffs["attn_train"] <= 1e-5 and diffs["attn_sample0"] <= 1e-5 and diffs["prefix_embs"] <= 1e-5
    # the time path: bitwise
    for name in ("time_emb_train", "adarms_cond_train", "adarms_mod_train", "action_emb_train", "sample_times",
                 "adarms_cond_sample"):
        assert diffs[name] == 0.0, name
    for name in ("loss", "sampled_actions", "v_train", "suffix_out_train", "v_sample"):
        assert diffs[name] <= 16 * F32_EPS * float(io[name].abs().max()), (name, diffs[name])


def test_pi05_preset_has_the_lerobot_state_dict(fixtures_dir):
    with torch.device("meta"):
        model = Pi0Model(preset("pi05"))
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    theirs = {}
    for line in (fixtures_dir / "pi05_full_keys.tsv").read_text().splitlines():
        key, shape, _ = line.split("\t")
        theirs[key] = json.loads(shape)
    assert len(theirs) == 813 and ours == theirs


def test_a_lerobot_pi05_checkpoint_folder_imports_with_its_family_and_prompt_length(fixtures_dir, tmp_path):
    """lerobot's PI05Policy layout: keys prefixed `model.`, its config.json's tokenizer_max_length; the
    family comes from the adaptive expert norms."""
    model, io = reference.load_fixture(fixtures_dir / PI05)
    folder = tmp_path / "pi05"
    folder.mkdir()
    # lerobot stores lm_head (embed_tokens is its tied twin)
    state = {f"model.{k}": v.clone() for k, v in model.state_dict().items() if "embed_tokens" not in k}
    save_file(state, folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({"type": "pi05", "tokenizer_max_length": 72, "chunk_size": 50}))
    # the SigLIP head count is not in the shapes (So400m's 1152 width means 16); this fixture's 32 has 2
    loaded = import_pi0(folder, vision_heads=2)
    assert loaded.config.family == "pi05" and loaded.config.max_token_len == 72
    assert loaded.config == reference.load_fixture(fixtures_dir / PI05)[0].config
    obs = reference.fixture_observation(io)
    torch.testing.assert_close(loaded.sample_actions(obs, noise=io["sample_noise"]), io["sampled_actions"])


def test_an_openpi_style_pi05_file_with_pi0_names_loads_after_lerobots_fixups(fixtures_dir, tmp_path):
    """Checkpoints converted from openpi may name the time MLP action_time_mlp_*, carry an unused state_proj and
    the expert norms' plain weights: lerobot's loader renames and drops them, and so do we."""
    model, io = reference.load_fixture(fixtures_dir / PI05)
    state = {k: v.clone() for k, v in model.state_dict().items() if "embed_tokens" not in k}
    for part in ("in", "out"):
        for p in ("weight", "bias"):
            state[f"action_time_mlp_{part}.{p}"] = state.pop(f"time_mlp_{part}.{p}")
    width = model.config.expert.width
    state["state_proj.weight"] = torch.zeros(width, 32)
    state["paligemma_with_expert.gemma_expert.model.norm.weight"] = torch.zeros(width)
    state["paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.weight"] = torch.zeros(width)
    save_file(state, tmp_path / "model.safetensors")
    loaded = import_pi0(tmp_path / "model.safetensors", vision_heads=2, max_token_len=72)
    assert loaded.config.family == "pi05"
    obs = reference.fixture_observation(io)
    torch.testing.assert_close(loaded.sample_actions(obs, noise=io["sample_noise"]), io["sampled_actions"])


@pytest.mark.parametrize("variant", ["all", "mixture"])
def test_guided_heads_on_a_pi05_expert_start_at_its_exact_actions_and_are_captured(variant):
    cfg = preset("tiny05")
    torch.manual_seed(0)
    base = Pi0Model(cfg).eval()
    perturb_weights(base)
    guided = Pi0Model.from_pi0(base, GuidanceConfig(variant=variant)).eval()
    obs = random_observation(cfg)
    noise = torch.randn(2, cfg.action_horizon, 32, generator=torch.Generator().manual_seed(1))
    assert torch.equal(guided.sample_actions(obs, noise=noise), base.sample_actions(obs, noise=noise))
    _, trace = guided.sample_actions(obs, noise=noise, capture=Capture(heads="object"))
    pattern, layers, heads = trace.first.stack("pattern")
    layout = guided.key_layout()
    # pi0.5 has no state token: every suffix query is an action
    assert pattern.shape[3] == cfg.action_horizon and pattern.shape[4] == layout.num_keys
    assert layers == list(guided.guided_layers) and heads == guided.guidance.heads("object", 8)
    with pytest.raises(KeyError, match="no state token"):
        layout.index("state")


def test_a_pi05_model_saved_in_our_format_reloads_as_pi05(tmp_path, fixtures_dir):
    from guidedvla.checkpoint import save_checkpoint

    model, io = reference.load_fixture(fixtures_dir / PI05)
    save_checkpoint(tmp_path / "m.safetensors", model)
    loaded, _ = load_checkpoint(tmp_path / "m.safetensors")
    assert loaded.config == model.config and loaded.config.family == "pi05"
    obs = reference.fixture_observation(io)
    noise = io["sample_noise"]
    assert torch.equal(loaded.sample_actions(obs, noise=noise), model.sample_actions(obs, noise=noise))


def test_the_pi05_expert_has_no_state_input():
    """The state reaches pi0.5 only through the prompt: the model's output does not depend on obs.state."""
    cfg = preset("tiny05")
    model = Pi0Model(cfg).eval()
    perturb_weights(model)
    obs = random_observation(cfg)
    noise = torch.randn(2, cfg.action_horizon, 32, generator=torch.Generator().manual_seed(1))
    other = type(obs)(obs.images, obs.image_masks, obs.tokens, obs.token_masks, obs.state + 5.0)
    assert torch.equal(model.sample_actions(obs, noise=noise), model.sample_actions(other, noise=noise))
    assert not hasattr(model, "state_proj")


def test_the_fixture_config_names_the_pi05_family_and_its_weights_load_strictly(fixtures_dir):
    cfg = reference.config_from_fixture(json.loads((fixtures_dir / PI05 / "config.json").read_text()))
    assert cfg.family == "pi05" and cfg.state_token is False
    Pi0Model(cfg).load_state_dict(load_file(fixtures_dir / PI05 / "weights.safetensors"), strict=True)


def test_an_imported_pi05_reads_prompts_with_the_tokenizer_beside_it_and_the_datasets_quantiles(
    fixtures_dir, tmp_path
):
    """The tokenizer path as for pi0: a tokenizer.model beside an imported checkpoint (or --tokenizer) becomes
    its tokenizer; the processor is pi0.5's (quantile norms, the state in the prompt) over the dataset's stats."""
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import processor_for
    from guidedvla.tokenizer import SentencePieceTokenizer
    from tests.helpers import sentencepiece_model

    model, _ = reference.load_fixture(fixtures_dir / PI05)
    state = {k: v.clone() for k, v in model.state_dict().items() if "embed_tokens" not in k}
    save_file(state, tmp_path / "model.safetensors")
    proto = sentencepiece_model(200)
    (tmp_path / "tokenizer.model").write_bytes(proto)
    with pytest.raises(UserError, match="SigLIP head count"):  # the fixture's SigLIP width hides its heads
        load_checkpoint(tmp_path)
    loaded = import_pi0(tmp_path, vision_heads=2, max_token_len=72)
    extras = imported_tokenizer(tmp_path, loaded.config, None)
    processor = processor_for(loaded.config, extras, LeRobotV3Dataset(fixtures_dir / "lerobot_v3" / "sample_a"))
    assert processor.state_in_prompt and processor.state_norm.mode == "quantile"
    assert isinstance(processor.tokenizer, SentencePieceTokenizer)
    prompt = processor.prompts(["pick up the cube"], np.zeros((1, 3), np.float32))[0]
    tokens, masks = processor.tokenize([prompt])
    expected = SentencePieceTokenizer(proto).encode_prompt(prompt)
    assert tokens[0, : len(expected)].tolist() == expected and int(masks.sum()) == len(expected)


def test_a_paligemma_size_checkpoint_without_a_tokenizer_is_refused_before_reading_prompts(fixtures_dir):
    import dataclasses

    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import processor_for

    big_vocab = dataclasses.replace(preset("tiny05"), vocab_size=257152)
    with pytest.raises(UserError, match="PaliGemma's vocabulary and no tokenizer"):
        processor_for(big_vocab, {}, LeRobotV3Dataset(fixtures_dir / "lerobot_v3" / "sample_a"))
