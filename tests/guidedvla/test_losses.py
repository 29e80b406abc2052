"""GuidedVLA's losses against values computed by hand."""

import math

import pytest
import torch

from guidedvla.capture import KeyLayout
from guidedvla.config import GuidanceConfig
from guidedvla.losses import (
    gaussian_prior,
    guidance_loss,
    object_clamped_loss,
    object_gaussian_kl,
    object_grounding_loss,
    object_key_mask,
    object_mass,
    skill_control_loss,
    skill_kl_loss,
    soft_accuracy,
    training_loss,
)
from guidedvla.model import ForwardOutput
from guidedvla.observation import GuidanceTargets
from tests.helpers import guided, perturb_weights, random_observation

# 2 cameras x 4 patches, 2 language tokens, 2 actions: keys = 8 + 2 + 1 + 2 = 13, queries = 3
LAYOUT = KeyLayout(num_cameras=2, tokens_per_view=4, num_language=2, action_horizon=2)


def _probs(rows):
    """[B=1, heads, Q=3, S=13] from per-head action-row distributions given as {key: prob} dicts."""
    p = torch.zeros(1, len(rows), 3, LAYOUT.num_keys)
    for h, dist in enumerate(rows):
        p[0, h, 0, LAYOUT.state] = 1.0
        for q in (1, 2):
            for k, v in dist.items():
                p[0, h, q, k] = v
    return p


def test_object_mass_is_the_head_mean_mass_inside_the_mask():
    maps = torch.zeros(1, 2, 4)
    maps[0, 1, 2] = 1.0  # camera 1, patch 2 -> key 6
    keys = object_key_mask(maps, torch.tensor([[True, True]]), LAYOUT.num_keys)
    probs = _probs([{6: 0.5, 9: 0.5}, {6: 0.1, 0: 0.9}])
    m = object_mass(probs, keys, LAYOUT)
    torch.testing.assert_close(m, torch.tensor([[0.3, 0.3]]))
    # paper eq. grounding_loss: -log(max(m, eps)) averaged over valid samples and action queries
    torch.testing.assert_close(object_grounding_loss(probs, keys, LAYOUT), torch.tensor(-math.log(0.3)))


def test_object_loss_ignores_samples_without_a_visible_target():
    maps = torch.zeros(2, 2, 4)
    maps[0, 0, 1] = 1.0
    maps[1, 0, 1] = 1.0
    valid = torch.tensor([[True, False], [False, False]])  # sample 1's only labelled view is invalid
    keys = object_key_mask(maps, valid, LAYOUT.num_keys)
    probs = torch.cat([_probs([{1: 0.5, 9: 0.5}]), _probs([{1: 1e-9, 9: 1.0}])])
    torch.testing.assert_close(object_grounding_loss(probs, keys, LAYOUT), torch.tensor(-math.log(0.5)))


def test_object_loss_floors_the_mass_at_eps():
    maps = torch.zeros(1, 2, 4)
    maps[0, 0, 0] = 1
    keys = object_key_mask(maps, torch.tensor([[True, True]]), LAYOUT.num_keys)
    probs = _probs([{9: 1.0}])
    torch.testing.assert_close(
        object_grounding_loss(probs, keys, LAYOUT, eps=1e-6), torch.tensor(-math.log(1e-6))
    )


def test_clamped_mass_loss_is_smooth_l1_with_beta_005():
    maps = torch.zeros(1, 2, 4)
    maps[0, 0, 0] = 1
    keys = object_key_mask(maps, torch.tensor([[True, True]]), LAYOUT.num_keys)
    probs = _probs([{0: 0.52, 9: 0.48}])
    # |m - alpha| = 0.02 < beta: 0.5 * 0.02^2 / 0.05 = 0.004
    torch.testing.assert_close(object_clamped_loss(probs, keys, LAYOUT, alpha=0.5), torch.tensor(0.004))
    # |m - alpha| = 0.27 >= beta: 0.27 - 0.025 = 0.245
    torch.testing.assert_close(object_clamped_loss(probs, keys, LAYOUT, alpha=0.25), torch.tensor(0.245))


def test_skill_kl_is_batchmean_kl_to_the_soft_label():
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25], [0.2, 0.2, 0.6]]))
    soft = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    expected = (0.5 * math.log(0.5 / 0.5) + 0.5 * math.log(0.5 / 0.25) + 1.0 * math.log(1.0 / 0.6)) / 2
    torch.testing.assert_close(skill_kl_loss(logits, soft), torch.tensor(expected))


def test_soft_accuracy_and_its_control_loss():
    logits = torch.log(torch.tensor([[0.7, 0.3], [0.4, 0.6]]))
    onehot = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    torch.testing.assert_close(soft_accuracy(logits, onehot), torch.tensor(0.65))
    # |S - gamma| = 0.01 < beta=0.02: 0.5 * 0.01^2 / 0.02 = 0.0025
    torch.testing.assert_close(skill_control_loss(logits, onehot, gamma=0.66), torch.tensor(0.0025))
    # |S - gamma| = 0.4: 0.4 - 0.01
    torch.testing.assert_close(skill_control_loss(logits, onehot, gamma=0.25), torch.tensor(0.39))


def test_gaussian_prior_is_centred_on_the_mask_and_kl_is_zero_when_attention_matches():
    maps = torch.zeros(1, 2, 4)  # 2x2 grid per camera
    maps[0, 0, 3] = 1  # camera 0, row 1 col 1
    prior = gaussian_prior(maps, torch.tensor([[True, True]]), grid=2, sigma=0.5)
    assert prior.argmax() == 3 and torch.isclose(prior.sum(), torch.tensor(1.0))
    assert prior[0, 1].sum() == 0  # camera 1 has no object
    dist = {k: float(prior.reshape(-1)[k]) for k in range(8)}
    probs = _probs([dist])
    torch.testing.assert_close(object_gaussian_kl(probs, prior, LAYOUT), torch.tensor(0.0), atol=1e-6, rtol=0)


def _targets(model) -> GuidanceTargets:
    """Object maps on camera 0's first 3 patches and soft skill labels, for a batch of 2."""
    maps = torch.zeros(2, 3, model.config.tokens_per_view)
    maps[:, 0, :3] = 1
    return GuidanceTargets(
        object_maps=maps,
        object_valid=torch.ones(2, 3, dtype=torch.bool),
        skill_soft=torch.tensor([[0.5, 0.5, 0, 0], [0, 0, 0, 1.0]]),
    )


def test_training_loss_adds_the_weighted_guidance_terms_and_trains_the_branch():
    model = guided("all", object_weight=0.5, skill_weight=0.25)
    model.train()
    obs = random_observation()
    targets = _targets(model)
    actions = torch.randn(2, model.config.action_horizon, 32)
    terms = training_loss(model, obs, actions, targets, action_dims=4)
    torch.testing.assert_close(terms.total, terms.fm + 0.5 * terms.object + 0.25 * terms.skill)
    assert 0 < float(terms.object_mass) < 1 and 0 < float(terms.skill_soft_accuracy) < 1
    terms.total.backward()
    branch = model.expert_layers[4].self_attn.object_branch
    assert branch.q_proj.weight.grad.abs().sum() > 0  # object loss reaches the branch queries
    assert model.skill_head.weight.grad.abs().sum() > 0
    assert model.expert_layers[4].self_attn.zero_conv.weight.grad.abs().sum() > 0


def test_gaussian_kl_object_loss_is_selected_by_the_guidance_config():
    maps = torch.zeros(1, 2, 4)
    maps[0, 0, 3] = 1
    valid = torch.tensor([[True, True]])
    prior = gaussian_prior(maps, valid, grid=2, sigma=0.5)
    out = ForwardOutput(
        v_t=torch.zeros(1, 2, 32),
        suffix_out=torch.zeros(1, 3, 8),
        loss=None,
        object_probs={0: _probs([{k: float(prior.reshape(-1)[k]) for k in range(8)}])},
        skill_logits=None,
        record=None,
    )
    targets = GuidanceTargets(object_maps=maps, object_valid=valid)
    fm = torch.tensor(0.0)
    kl = GuidanceConfig(variant="object", object_loss="gaussian_kl", object_sigma=0.5)
    nll = GuidanceConfig(variant="object")
    # attention equal to the prior: zero KL; the paper's NLL is -log(mass on the one object patch)
    torch.testing.assert_close(
        guidance_loss(out, targets, kl, LAYOUT, fm).object, torch.tensor(0.0), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        guidance_loss(out, targets, nll, LAYOUT, fm).object, -torch.log(prior[0, 0, 3]), atol=1e-6, rtol=0
    )


def test_guidance_config_refuses_an_unknown_object_loss_and_a_non_positive_sigma():
    with pytest.raises(ValueError, match="object_loss"):
        GuidanceConfig(object_loss="gaussian")
    with pytest.raises(ValueError, match="object_sigma"):
        GuidanceConfig(object_loss="gaussian_kl", object_sigma=0.0)


@pytest.mark.parametrize("detach", [False, True])
def test_a_detached_branch_input_keeps_the_guidance_losses_out_of_the_shared_expert(detach):
    """With detach_branch_input the object and skill losses train the branch and the skill classifier only:
    the expert layers below the guided one get no gradient from them (without it they do)."""
    model = guided("all", detach_branch_input=detach)
    perturb_weights(model)
    model.train()
    obs = random_observation()
    targets = _targets(model)
    terms = training_loss(model, obs, torch.randn(2, model.config.action_horizon, 32), targets, action_dims=4)
    (terms.object + terms.skill).backward()
    below = model.expert_layers[0].mlp.gate_proj.weight.grad
    assert (below is None or below.abs().sum() == 0) == detach
    assert model.expert_layers[4].self_attn.object_branch.q_proj.weight.grad.abs().sum() > 0
    assert model.skill_head.weight.grad.abs().sum() > 0
