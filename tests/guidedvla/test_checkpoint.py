"""Checkpoints: our format round-trips; openpi and lerobot pi0 checkpoints import; bad files get one sentence."""

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from guidedvla.checkpoint import import_pi0, load_checkpoint, save_checkpoint
from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from tests.helpers import MINI, guided, perturb_weights, random_observation

EMBED = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"
EXPERT_HEAD = "paligemma_with_expert.gemma_expert.lm_head.weight"


def _actions(model):
    noise = torch.randn(2, model.config.action_horizon, 32, generator=torch.Generator().manual_seed(4))
    return model.sample_actions(random_observation(model.config), noise=noise)


def _state(model):
    return {k: v.clone().contiguous() for k, v in model.state_dict().items()}


def test_own_checkpoint_round_trips_with_config_and_extras(tmp_path):
    model = guided("all")
    perturb_weights(model)
    save_checkpoint(tmp_path / "m.safetensors", model, extras={"tokenizer": '{"type": "word"}'})
    loaded, extras = load_checkpoint(tmp_path / "m.safetensors")
    assert loaded.guidance == model.guidance and loaded.config == model.config
    assert extras == {"tokenizer": '{"type": "word"}'}
    assert torch.equal(_actions(loaded), _actions(model))
    assert not list(tmp_path.glob("*.tmp"))


def test_imports_an_openpi_checkpoint_with_only_lm_head_and_no_expert_head(tmp_path):
    model = Pi0Model(MINI).eval()
    perturb_weights(model)
    state = _state(model)
    del state[EMBED], state[EXPERT_HEAD]  # as openpi's de-duplicating save_model leaves it
    save_file(state, tmp_path / "model.safetensors")
    loaded = import_pi0(
        tmp_path / "model.safetensors", action_horizon=MINI.action_horizon, max_token_len=MINI.max_token_len
    )
    assert loaded.config == MINI  # dimensions inferred from shapes
    assert torch.equal(_actions(loaded), _actions(model))


def test_imports_a_lerobot_checkpoint_folder(tmp_path):
    model = Pi0Model(MINI).eval()
    perturb_weights(model)
    state = {"model." + k: v for k, v in _state(model).items() if k != LM_HEAD}
    save_file(state, tmp_path / "model.safetensors")
    cams = {f"observation.images.cam{i}": {"type": "VISUAL", "shape": [3, 56, 56]} for i in range(3)}
    (tmp_path / "config.json").write_text(
        json.dumps(
            {
                "type": "pi0",
                "chunk_size": MINI.action_horizon,
                "tokenizer_max_length": MINI.max_token_len,
                "input_features": {**cams, "observation.state": {"type": "STATE", "shape": [32]}},
            }
        )
    )
    loaded, extras = load_checkpoint(tmp_path)
    assert extras == {} and loaded.config == MINI
    assert torch.equal(_actions(loaded), _actions(model))


def test_truncated_checkpoint_gets_one_sentence(tmp_path):
    model = Pi0Model(MINI)
    save_checkpoint(tmp_path / "m.safetensors", model)
    data = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match=r"cut\.safetensors is not a readable safetensors file"):
        load_checkpoint(tmp_path / "cut.safetensors")
    with pytest.raises(UserError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_config_weights_mismatch_names_the_tensor(tmp_path):
    model = guided("all")
    save_checkpoint(tmp_path / "m.safetensors", model)
    state = load_file(tmp_path / "m.safetensors")
    with safe_open(str(tmp_path / "m.safetensors"), "pt") as f:
        meta = f.metadata()
    state["skill_head.weight"] = torch.zeros(9, 16)
    save_file(state, tmp_path / "bad.safetensors", metadata=meta)
    with pytest.raises(UserError, match=r"skill_head\.weight has shape \(9, 16\)"):
        load_checkpoint(tmp_path / "bad.safetensors")


def test_not_a_pi0_checkpoint(tmp_path):
    save_file({"foo": torch.zeros(2)}, tmp_path / "x.safetensors")
    with pytest.raises(UserError, match="is it a pi0-family checkpoint"):
        load_checkpoint(tmp_path / "x.safetensors")


def test_guidance_config_survives_in_metadata(tmp_path):
    model = guided("mixture", fusion="tanh_gate", headwise_gate=False)
    save_checkpoint(tmp_path / "m.safetensors", model)
    loaded, _ = load_checkpoint(tmp_path / "m.safetensors")
    assert loaded.guidance == GuidanceConfig(variant="mixture", fusion="tanh_gate", headwise_gate=False)


def test_a_checkpoint_with_a_nan_weight_is_refused_naming_the_file_and_the_tensor(tmp_path):
    save_checkpoint(tmp_path / "m.safetensors", guided("all"))
    with safe_open(str(tmp_path / "m.safetensors"), "pt") as f:
        meta = f.metadata()
    state = load_file(tmp_path / "m.safetensors")
    state["action_out_proj.weight"][0, 0] = float("nan")
    save_file(state, tmp_path / "nan.safetensors", metadata=meta)
    with pytest.raises(
        UserError, match=r"nan\.safetensors tensor action_out_proj\.weight holds NaN or infinite"
    ):
        load_checkpoint(tmp_path / "nan.safetensors")


def test_a_folder_holding_our_guided_checkpoint_opens_as_ours_not_as_an_official_import(tmp_path):
    """Our guided layers carry the official names (self_attn.origin.*): a run folder's model.safetensors in our
    format is read with its stored config, not re-inferred as an official checkpoint."""
    model = guided("all")
    perturb_weights(model)
    save_checkpoint(tmp_path / "model.safetensors", model, extras={"tokenizer": '{"type": "word"}'})
    loaded, extras = load_checkpoint(tmp_path)
    assert loaded.guidance == model.guidance and extras == {"tokenizer": '{"type": "word"}'}
    assert torch.equal(_actions(loaded), _actions(model))


@pytest.mark.parametrize("variant", ["pi0", "all"])
def test_a_checkpoint_loads_without_building_random_weights_first_into_the_model_a_built_one_gives(
    tmp_path, variant
):
    """`load_checkpoint` builds on the meta device and takes the file's tensors (one copy of the weights, not a
    random init plus the file at pi0 size): every parameter and buffer, its dtype, device and requires_grad, and
    the lm_head / embed_tokens tie are those of a model built normally and loaded by copy."""
    model = Pi0Model(MINI).eval() if variant == "pi0" else guided(variant)
    perturb_weights(model)
    save_checkpoint(tmp_path / "m.safetensors", model)
    loaded, _ = load_checkpoint(tmp_path / "m.safetensors")
    reference = Pi0Model(model.config, model.guidance).eval()
    reference.load_state_dict(model.state_dict())
    named = dict(loaded.named_parameters())
    for name, p in reference.named_parameters():
        q = named[name]
        assert not q.is_meta and q.dtype == p.dtype and q.requires_grad == p.requires_grad, name
        assert torch.equal(q, p), name
    buffers = dict(loaded.named_buffers())
    for name, b in reference.named_buffers():
        assert not buffers[name].is_meta and torch.equal(buffers[name], b), name
    pali = loaded.paligemma_with_expert.paligemma
    assert pali.lm_head.weight is pali.model.language_model.embed_tokens.weight  # still tied
    assert torch.equal(_actions(loaded), _actions(model))


def test_a_checkpoint_saved_from_a_bfloat16_model_loads_in_the_models_own_dtypes(tmp_path):
    from guidedvla.devices import place_model

    model = guided("all")
    perturb_weights(model)
    place_model(model, "cpu", "bfloat16")
    save_checkpoint(tmp_path / "m.safetensors", model)
    loaded, _ = load_checkpoint(tmp_path / "m.safetensors")
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}
    for name, p in model.named_parameters():  # the bf16 values, widened exactly
        assert torch.equal(dict(loaded.named_parameters())[name], p.float()), name
