"""sample_actions' compacted prefix (the prefix tokens no row attends left out: a camera masked for the whole
batch, language pad past the longest prompt) against the full prefix (`compact_prefix = False`): the same actions,
records and edits within float32 rounding, for pi0, guided models and pi0.5."""

import dataclasses

import pytest
import torch

from guidedvla.capture import Capture, ClampObjectMass, ScaleHeads, SetHeads
from guidedvla.model import Pi0Model
from tests.helpers import MINI, guided, perturb_weights, random_observation

# measured max abs difference of actions and records: ~5e-7 (pi0, guided, pi0.5)
TOL = dict(atol=5e-6, rtol=1e-5)
DROPPED_TOKENS = 3  # language pad every row has


def _obs(cfg=MINI, batch=3):
    obs = random_observation(cfg, batch)
    obs.image_masks[:, 2] = False  # the third camera slot is empty in every row, as in the eval
    obs.token_masks[:, -DROPPED_TOKENS:] = False  # row -1 is padded from the middle on: left in
    return obs


def _model(kind: str) -> Pi0Model:
    if kind == "pi05":
        model = Pi0Model(dataclasses.replace(MINI, family="pi05")).eval()
    else:
        model = Pi0Model(MINI).eval()
        perturb_weights(model)
        if kind != "pi0":
            model = guided(kind, model)
    perturb_weights(model, seed=11)  # the branch and the adaptive norms away from their zero init
    return model


def _both(model: Pi0Model, obs, **kw):
    """(full, compact) results of sample_actions with the same noise."""
    noise = torch.randn(obs.batch_size, MINI.action_horizon, 32, generator=torch.Generator().manual_seed(9))
    out = []
    for compact in (False, True):
        model.compact_prefix = compact
        out.append(model.sample_actions(obs, noise=noise, **kw))
    return out


def _assert_traces_close(full, compact):
    assert len(full.steps) == len(compact.steps)
    for a, b in zip(full.steps, compact.steps, strict=True):
        assert a.names() == b.names() and a.heads == b.heads and a.time == b.time
        for name in a.names():
            place, field = name.rsplit(".", 1)
            x, y = a.get(place, field), b.get(place, field)
            assert x.shape == y.shape, name
            torch.testing.assert_close(y, x, **TOL, msg=name)


def test_the_compacted_prefix_leaves_out_exactly_the_unattended_tokens():
    model, obs = _model("pi0"), _obs()
    full, compact = model.encode_prefix(obs), model.encode_prefix(obs, compact=True)
    layout = model.key_layout()
    kept = 2 * MINI.tokens_per_view + MINI.max_token_len - DROPPED_TOKENS
    assert full.kv[0][0].shape[2] == layout.prefix_len and full.keys is None
    assert all(k.shape[2] == v.shape[2] == kept for k, v in compact.kv)
    assert compact.pad.shape == (3, kept)
    expected = [*range(layout.language.stop - DROPPED_TOKENS), *range(layout.prefix_len, layout.num_keys)]
    expected = [j for j in expected if not layout.camera(2).start <= j < layout.camera(2).stop]
    assert compact.keys.tolist() == expected
    # nothing to leave out: the cache is the full one
    assert model.encode_prefix(random_observation(MINI, 2), compact=True).keys is None


@pytest.mark.parametrize("kind", ["pi0", "all", "mixture", "pi05"])
def test_compacted_prefix_gives_the_full_prefix_actions_records_and_edits(kind):
    model, obs = _model(kind), _obs()
    full, compact = _both(model, obs)
    torch.testing.assert_close(compact, full, **TOL)

    capture = Capture(heads="all", head_outputs=True, residual=True, steps=[0, 3])
    (full_c, full_trace), (compact_c, compact_trace) = _both(model, obs, capture=capture)
    assert torch.equal(compact_c, compact) and torch.equal(full_c, full)  # a capture never changes the output
    pattern = compact_trace.first.stack("pattern")[0]
    assert pattern.shape[-1] == model.key_layout().num_keys
    assert pattern[..., model.key_layout().camera(2)].abs().max() == 0
    _assert_traces_close(full_trace, compact_trace)

    # a mass clamp over keys of a kept and of the left-out camera, a head zeroing and a head replacement
    maps = torch.zeros(3, 3, MINI.tokens_per_view)
    maps[:, 0, :5] = 1
    maps[:, 2, :5] = 1
    heads = "object" if kind != "pi0" else (0, 1)
    edits = [
        ClampObjectMass(0.7, maps, heads=heads),
        ScaleHeads((3,), 0.0),
        SetHeads(torch.full((1, 1, 1, 1), 0.5), heads=(5,), layers=[4]),
    ]
    (full_e, full_trace), (compact_e, compact_trace) = _both(model, obs, capture=capture, intervene=edits)
    torch.testing.assert_close(compact_e, full_e, **TOL)
    assert not torch.allclose(compact_e, compact, **TOL)  # the edits act
    _assert_traces_close(full_trace, compact_trace)
