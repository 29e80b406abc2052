"""Captures and interventions: the seam probes, sweeps and the workbench are made of."""

import pytest
import torch

from guidedvla import reference
from guidedvla.capture import (
    SKILL,
    Capture,
    ClampObjectMass,
    ControlOff,
    KeyLayout,
    MixDepth,
    ScaleHeads,
    parse_place,
    place,
)
from guidedvla.model import Pi0Model
from tests.helpers import MINI, guided, perturb_weights, random_observation


def _noise(batch=2):
    return torch.randn(batch, MINI.action_horizon, 32, generator=torch.Generator().manual_seed(9))


def test_captured_probabilities_equal_the_reference_rows(fixtures_dir):
    model, io = reference.load_fixture(fixtures_dir / "pi0_reference")
    ours = reference.run(model, io)
    torch.testing.assert_close(ours["attn_train"], io["attn_train"], atol=1e-5, rtol=0)
    torch.testing.assert_close(ours["attn_sample0"], io["attn_sample0"], atol=1e-5, rtol=0)
    # blocked keys get exactly zero: padded camera 2 of sample 1 and its padded language tokens
    layout = model.key_layout()
    assert ours["attn_train"][:, 1, :, :, layout.camera(2)].abs().max() == 0
    assert ours["attn_train"][:, 1, :, :, layout.language.start + 8 : layout.language.stop].abs().max() == 0


@pytest.mark.parametrize("variant", ["pi0", "all", "mixture"])
def test_capture_never_changes_the_output(variant):
    base = Pi0Model(MINI).eval()
    perturb_weights(base)
    model = base if variant == "pi0" else guided(variant, base)
    perturb_weights(model, seed=11)
    obs = random_observation()
    plain = model.sample_actions(obs, noise=_noise())
    captured, trace = model.sample_actions(
        obs, noise=_noise(), capture=Capture(heads="all", head_outputs=True, steps="all")
    )
    assert torch.equal(plain, captured)
    assert len(trace.steps) == MINI.num_steps
    assert [round(r.time, 6) for r in trace.steps[:2]] == [1.0, 0.9]


def test_patterns_have_the_documented_axes_and_sum_to_one():
    model = guided("all")
    perturb_weights(model)
    _, trace = model.sample_actions(random_observation(), noise=_noise(), capture=Capture(heads="object"))
    pattern, layers, heads = trace.first.stack("pattern")
    layout = model.key_layout()
    assert layers == [4, 5] and heads == (0, 1)
    assert pattern.shape == (
        2,
        2,
        2,
        1 + MINI.action_horizon,
        layout.num_keys,
    )  # [layer, batch, head, query, key]
    torch.testing.assert_close(pattern.sum(-1), torch.ones(pattern.shape[:-1]))
    # the state query never sees actions
    assert pattern[..., 0, layout.actions].abs().max() == 0


def test_depth_heads_attend_only_depth_tokens():
    model = guided("all")
    perturb_weights(model)
    _, trace = model.sample_actions(random_observation(), noise=_noise(), capture=Capture(heads="depth"))
    record = trace.first
    depth, _, heads = record.stack("depth_pattern")
    assert heads == (4, 5) and depth.shape[-1] == model.guidance.depth_grid**2
    torch.testing.assert_close(depth.sum(-1), torch.ones(depth.shape[:-1]))
    assert "pattern" not in record.places[place(4, "branch")]  # no joint-key attention to record


def test_key_layout_names_round_trip():
    layout = KeyLayout(num_cameras=3, tokens_per_view=64, num_language=12, action_horizon=50)
    assert layout.name(0) == "cam0/patch0" and layout.name(64 * 2 + 5) == "cam2/patch5"
    assert layout.name(192) == "lang0" and layout.name(204) == "state" and layout.name(205) == "action0"
    for j in range(layout.num_keys):
        assert layout.index(layout.name(j)) == j


def test_zeroing_a_head_equals_recomputing_without_it():
    """ScaleHeads(0) on head 3 of layer 2 == the same model with head 3's o_proj columns removed."""
    model = Pi0Model(MINI).eval()
    perturb_weights(model)
    obs = random_observation()
    zeroed = model.sample_actions(obs, noise=_noise(), intervene=[ScaleHeads([3], 0.0, layers=[2])])
    with torch.no_grad():
        o_proj = model.expert_layers[2].self_attn.o_proj.weight
        o_proj[:, 3 * 16 : 4 * 16] = 0
    assert torch.equal(zeroed, model.sample_actions(obs, noise=_noise()))


def test_zeroing_a_head_group_in_the_branch_changes_a_trained_model():
    model = guided("all")
    perturb_weights(model)
    obs = random_observation()
    plain = model.sample_actions(obs, noise=_noise())
    assert not torch.equal(
        plain, model.sample_actions(obs, noise=_noise(), intervene=[ScaleHeads("object", 0.0)])
    )


def test_clamped_object_mass_is_exactly_alpha():
    model = guided("all")
    perturb_weights(model)
    obs = random_observation()
    maps = torch.zeros(2, 3, MINI.tokens_per_view)
    maps[:, 0, :5] = 1
    maps[1] = 0  # sample 1 has no visible object: left unchanged
    _, trace = model.sample_actions(
        obs, noise=_noise(), capture=Capture(heads="object"), intervene=[ClampObjectMass(0.75, maps)]
    )
    pattern = trace.first.stack("pattern")[0]  # [layer, batch, head, query, key]
    layout = model.key_layout()
    mass = pattern[..., 1:, :5].sum(-1)  # action queries, mask keys
    torch.testing.assert_close(mass[:, 0], torch.full_like(mass[:, 0], 0.75))
    torch.testing.assert_close(pattern.sum(-1), torch.ones(pattern.shape[:-1]))
    _, plain = model.sample_actions(obs, noise=_noise(), capture=Capture(heads="object"))
    torch.testing.assert_close(pattern[:, 1], plain.first.stack("pattern")[0][:, 1])
    assert layout.images.stop == 3 * MINI.tokens_per_view


def test_depth_mix_one_leaves_actions_unchanged_and_zero_leaves_no_trace(monkeypatch):
    model = guided("all")
    perturb_weights(model)
    obs = random_observation()
    plain = model.sample_actions(obs, noise=_noise())
    assert torch.equal(plain, model.sample_actions(obs, noise=_noise(), intervene=[MixDepth(1.0)]))

    feats = model.depth_features(obs)
    mean, std = torch.zeros(feats.shape[1]), torch.ones(feats.shape[1])
    at_zero = model.sample_actions(obs, noise=_noise(), intervene=[MixDepth(0.0, mean=mean, std=std)])
    assert not torch.equal(at_zero, plain)
    # a completely different depth signal gives the same actions at d=0
    monkeypatch.setattr(model, "depth_features", lambda o: torch.randn_like(feats) * 5 + 3)
    assert torch.equal(
        at_zero, model.sample_actions(obs, noise=_noise(), intervene=[MixDepth(0.0, mean=mean, std=std)])
    )
    assert not torch.equal(plain, model.sample_actions(obs, noise=_noise()))


def test_control_off_gives_the_main_branch_alone():
    base = Pi0Model(MINI).eval()
    perturb_weights(base)
    model = guided("all", base)
    perturb_weights(model, seed=12)
    # the main branch of `model` is now different from base; rebuild base from it to compare
    main_only = Pi0Model(MINI).eval()
    sd = {
        k.replace(".self_attn.origin.", ".self_attn."): v
        for k, v in model.state_dict().items()
        if "object_branch" not in k and "zero_conv" not in k and not k.startswith(("skill_head", "depth_"))
    }
    main_only.load_state_dict(sd)
    obs = random_observation()
    assert not torch.equal(
        model.sample_actions(obs, noise=_noise()), main_only.sample_actions(obs, noise=_noise())
    )
    assert torch.equal(
        model.sample_actions(obs, noise=_noise(), intervene=[ControlOff()]),
        main_only.sample_actions(obs, noise=_noise()),
    )


def test_skill_distribution_is_recorded():
    model = guided("skill")
    perturb_weights(model)
    _, trace = model.sample_actions(random_observation(), noise=_noise(), capture=Capture(heads="skill"))
    logits = trace.first.get(SKILL, "logits")
    assert logits.shape == (2, model.guidance.skill_num_classes)


def test_place_names_are_built_and_parsed_by_one_helper_and_match_what_the_model_records():
    assert place(3, "attn") == "expert.3.attn" and place(3, "branch") == "expert.3.branch"
    assert parse_place("expert.3.branch") == (3, "branch") and parse_place(SKILL) == (None, "skill")
    for bad in ("expert.3.mlp", "expert.x.attn", "blocks.3.attn", "expert.3"):
        with pytest.raises(ValueError, match="place name"):
            parse_place(bad)
    with pytest.raises(ValueError, match="place kind"):
        place(3, "mlp")
    model = guided("all")
    _, trace = model.sample_actions(random_observation(), noise=_noise(), capture=Capture(layers=[0, 4]))
    assert set(trace.first.places) == {place(0, "attn"), place(4, "branch"), SKILL}
