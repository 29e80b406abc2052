"""TopK sparse autoencoders (probes/sae.py): a planted dictionary is recovered, TopK keeps k features, dead
features are counted, the tiny model's captures are reconstructed, the residual capture and zero steering leave
the model's output bit for bit, steering changes the chunk, and bad input is one sentence."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from guidedvla.capture import Capture, ShiftHeads, residual_place
from guidedvla.errors import UserError
from probes import sae as S
from probes.cli import probe_main
from probes.extract import load_model, open_frames
from sessions import Session
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import guided, random_observation


def planted(dim=32, atoms=32, k=3, tokens=4000, seed=0):
    """Sparse codes (k of `atoms` active, values in [0.5, 2]) x a random unit-norm dictionary + noise 0.01."""
    rng = np.random.default_rng(seed)
    D = rng.standard_normal((dim, atoms))
    D /= np.linalg.norm(D, axis=0)
    Z = np.zeros((tokens, atoms))
    for row in Z:
        row[rng.choice(atoms, k, replace=False)] = rng.uniform(0.5, 2.0, k)
    return (Z @ D.T + 0.01 * rng.standard_normal((tokens, dim))).astype(np.float32), D


@pytest.fixture(scope="module")
def planted_fit():
    x, D = planted()
    return (
        x,
        D,
        S.train_sae(x, S.SAEConfig(width=64, k=3, steps=300, batch_size=256, lr=1e-2, dead_tokens=5000)),
    )


def test_an_sae_recovers_a_planted_sparse_dictionary(planted_fit):
    x, D, fit = planted_fit
    best = np.abs(D.T @ fit.sae.W_dec.detach().numpy()).max(1)  # per true atom, its closest decoder column
    # measured: all 32 atoms above 0.97 (min 0.970, median 0.980), variance explained 0.984; a random unit
    # vector's best match among 64 in 32 dims is 0.45 on average
    assert (best > 0.9).mean() >= 0.9, np.round(np.sort(best), 3)
    assert S.variance_explained(fit.sae, x) > 0.95
    assert np.allclose(fit.sae.W_dec.detach().norm(dim=0).numpy(), 1, atol=1e-5)  # unit-norm atoms
    again = S.train_sae(x, fit.config)
    assert torch.equal(again.sae.W_dec, fit.sae.W_dec)  # deterministic given the seed


def test_topk_keeps_exactly_k_features(planted_fit):
    x, _, fit = planted_fit
    z = S.codes(fit.sae, x)
    assert ((z > 0).sum(1) <= 3).all() and (z >= 0).all()
    pre = torch.randn(50, 64) + 10  # every pre-activation positive: exactly k survive, the k largest
    codes = S.topk_codes(pre, 5)
    assert ((codes > 0).sum(1) == 5).all()
    assert torch.equal(codes.topk(5).values, pre.topk(5).values)


def test_dead_features_are_the_ones_silent_over_the_last_window(planted_fit):
    x, _, fit = planted_fit
    never = ~(S.codes(fit.sae, x) > 0).any(0)
    # 64 features for 32 atoms: about half go unused (measured 31 dead); one never firing on the data is dead
    assert 16 <= fit.dead.sum() <= 40 and not (never & ~fit.dead).any()
    # before dead_tokens tokens have gone by nothing can be dead (50 x 256 tokens < 20000)
    assert not S.train_sae(
        x, S.SAEConfig(width=64, k=3, steps=50, batch_size=256, dead_tokens=20000)
    ).dead.any()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("sae")
    ckpt, _ = checkpoints(root / "ckpt")
    data = synthetic_dataset(root / "data", episodes=3, length=6)
    session = Session.open(root / "session", create=True)
    model = load_model(session, ckpt)
    return root, ckpt, data, session, model, open_frames(data, model)


def test_the_cli_reconstructs_the_tiny_models_skill_heads_and_saves_the_sae(tiny, capsys):
    root, ckpt, data, session, *_ = tiny
    out = root / "out"
    argv = ["sae", "--ckpt", str(ckpt), "--data", str(data), "--k", "2", "--width", "16", "--steps", "150"]
    assert probe_main([*argv, "--out", str(out), "--session", str(session.root), "--quiet"]) == 0
    report = json.loads((out / S.REPORT_FILE).read_text())
    ve = report["variance_explained"]["test"]
    assert math.isfinite(ve) and ve > 0, ve
    assert report["place"] == "skill.5" and report["dim"] == 32 and report["tokens"]["test"] == 60
    assert all(math.isfinite(v) for k, v in report["fm_loss"].items() if k != "recovered")
    fm = report["fm_loss"]
    assert fm["sae"] != fm["clean"] != fm["mean_ablation"]  # the replacement reached the model
    assert report["l0"] <= 2 and report["missing"] == {}
    fired = next(f for f in report["features"] if f["top_frames"])
    assert {"skill", "object_mass", "task"} <= set(fired) and fired["top_frames"][0]["activation"] > 0
    sae, place, config = S.load(out)
    assert place == S.Place("skill", 5, (6, 7)) and config.width == 16 and sae.k == 2


def test_steering_changes_the_chunk_and_zero_steering_does_not(tiny):
    *_, session, model, frames = tiny
    acts = S.collect(model, frames, session, "skill.5")
    fit = S.train_sae(acts.x, S.SAEConfig(width=16, k=2, steps=50, batch_size=32))
    f = int(S.codes(fit.sae, acts.x).sum(0).argmax())
    run = dict(
        model=model, frames=frames, episode=0, frame_indices=[1, 4], sae=fit.sae, place=acts.place, feature=f
    )
    zero = S.what_if(**run, add=0.0)
    assert np.array_equal(zero["original"], zero["steered"])  # bit for bit: a zero shift is no edit
    steered = S.what_if(**run, add=5.0)
    assert np.abs(steered["steered"] - steered["original"]).max() > 1e-3
    clamped = S.what_if(**run, clamp=0.0)
    assert not np.array_equal(clamped["original"], clamped["steered"])
    curve = S.episode_activation(fit.sae, acts, 0, f)
    assert curve.shape == (6,) and (curve >= 0).all()


def test_the_residual_capture_leaves_the_output_bit_for_bit_and_shifts_move_the_pooled_output(tiny):
    model = guided()
    obs, noise = random_observation(), torch.randn(2, 10, 32)
    plain = model.sample_actions(obs, noise=noise)
    captured, trace = model.sample_actions(obs, noise=noise, capture=Capture(layers=[3], residual=True))
    assert torch.equal(plain, captured)
    assert trace.first.get(residual_place(3), "residual").shape == (2, 11, 32)  # [B, Q = state + 10, D]
    # ShiftHeads moves the skill heads' action-query mean by exactly its shift and leaves the state row
    capture = Capture(layers=[5], heads=(6, 7), head_outputs=True, patterns=False, depth_patterns=False)
    edit = ShiftHeads(lambda pooled: torch.full_like(pooled, 0.5), heads=(6, 7), layers=(5,))
    before = model.sample_actions(obs, noise=noise, capture=capture)[1].first.at_layer(5, "head_out")[0]
    after = model.sample_actions(obs, noise=noise, capture=capture, intervene=[edit])[1].first
    after = after.at_layer(5, "head_out")[0]
    assert torch.equal(after[:, :, 0], before[:, :, 0])
    assert torch.allclose(after[:, :, 1:].mean(2), before[:, :, 1:].mean(2) + 0.5, atol=1e-5)


def test_an_sae_trains_on_the_residual_stream(tiny):
    *_, session, tiny_model, frames = tiny
    acts = S.collect(tiny_model, frames, session, "expert.5.residual")
    assert acts.x.shape == (3 * 6 * 10 * 10, 32)  # episodes x frames x steps x action queries, width
    fit = S.train_sae(acts.x, S.SAEConfig(width=16, k=4, steps=100, batch_size=64))
    assert 0 < S.variance_explained(fit.sae, acts.x) <= 1
    steered = S.what_if(tiny_model, frames, 1, [2], fit.sae, acts.place, 0, add=5.0)
    assert np.abs(steered["steered"] - steered["original"]).max() > 1e-3


def test_unlabelled_data_leave_the_correlations_out_and_bad_input_is_one_sentence(tiny, tmp_path, capsys):
    root, ckpt, *_ = tiny
    bare = synthetic_dataset(tmp_path / "bare", episodes=2, length=4, annotations=False)
    argv = ["sae", "--ckpt", str(ckpt), "--data", str(bare), "--k", "2", "--width", "8", "--steps", "20"]
    assert probe_main([*argv, "--out", str(tmp_path / "o"), "--quiet"]) == 0
    report = json.loads((tmp_path / "o" / S.REPORT_FILE).read_text())
    assert set(report["missing"]) == {"skill", "object"}  # its two episodes have two instructions (tasks)
    assert not {"skill", "object_mass"} & set(report["features"][0]) and "task" in report["features"][0]
    assert "skill correlations left out: no skill ids in this dataset" in capsys.readouterr().out
    for bad, said in [
        (["--place", "expert.x.residual"], "--place 'expert.x.residual' must be skill, skill.L"),
        (["--k", "9"], "--k 9 must lie in 1..--width (8)"),
    ]:
        assert probe_main([*argv, *bad, "--out", str(tmp_path / "p")]) == 2
        err = capsys.readouterr().err.strip()
        assert said in err and len(err.splitlines()) == 1
    with pytest.raises(UserError, match="finite, non-empty"):
        S.train_sae(np.full((4, 3), np.nan, np.float32), S.SAEConfig(width=4, k=2))
