"""probes/attribution.py: integrated gradients' completeness, rollout's mass, the model-randomisation check, the
CLI and its bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from probes.attribution import (
    Target,
    attribute,
    prefix_patterns,
    randomisation_check,
    rollout_matrix,
)
from probes.cli import probe_main
from tests.helpers import MINI, guided, perturb_weights, random_observation

HORIZON, DIMS = MINI.action_horizon, 4


@pytest.fixture(scope="module")
def model() -> Pi0Model:
    """A GuidedVLA MINI model with depth heads (held fixed by the attribution) and weights off their init."""
    torch.manual_seed(0)
    base = Pi0Model(MINI).eval()
    perturb_weights(base)
    m = guided("all", base)
    perturb_weights(m, seed=5)
    return m


def _noise(seed: int, batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, HORIZON, MINI.action_dim, generator=torch.Generator().manual_seed(seed))


TARGET = Target((0, 5), (0, 1, 2)).checked(HORIZON, DIMS)


def test_integrated_gradients_are_complete_through_the_euler_loop_and_one_step(model):
    obs = random_observation(MINI, 2)  # the second frame lacks a camera and half its tokens
    # 16 Gauss-Legendre nodes (the CLI's default is 32) leave ~1e-4 on this model: 1% is far
    full = attribute(model, obs, _noise(0), TARGET, "ig", ig_steps=16, batch=16)
    assert np.all(np.abs(full.f_x - full.f_b) > 0.5)  # a gap worth attributing
    assert full.completeness_error.max() < 0.01
    # the chunk in the attribution is the one sample_actions returns
    chunk = model.sample_actions(obs, noise=_noise(0))
    assert np.allclose(full.f_x, TARGET(chunk).numpy(), atol=1e-4)
    one = attribute(
        model, obs.index(slice(0, 1)), _noise(0, 1), TARGET, "ig", ig_steps=16, mode="step", step=3, batch=16
    )
    assert one.completeness_error.max() < 0.01
    # an absent camera's and padded tokens' inputs get nothing
    assert np.all(full.patches[1, 2] == 0) and np.all(full.language[1, DIMS:] == 0)
    # gradient x input is a first-order estimate: not complete on this non-linear model
    gxi = attribute(model, obs, _noise(0), TARGET, "gxi", mode="step")
    assert gxi.completeness_error.max() > 0.01


def test_rollout_composes_prefix_and_expert_layers_and_gives_valid_keys_all_the_mass(model):
    # one joint layer by hand: prefix [[1]], suffix row [0.6, 0.4] -> 0.5 J + 0.5 I -> suffix row [0.3, 0.7]
    R = rollout_matrix(
        torch.ones(1, 1, 1, 1), torch.tensor([[[[0.6, 0.4]]]]), torch.ones(1, 2, dtype=torch.bool)
    )
    assert torch.allclose(R[0, 1], torch.tensor([0.3, 0.7]))
    obs = random_observation(MINI, 2)
    prefix, pad = prefix_patterns(model, obs)
    assert prefix.shape[0] == MINI.lm.depth and torch.allclose(prefix.sum(-1)[:, pad], torch.ones(1))
    r = attribute(model, obs, _noise(0), TARGET, "rollout")
    assert np.allclose(r.total, 1, atol=1e-5)
    layout = model.key_layout()
    assert np.all(r.patches[1, 2] == 0)  # the missing camera
    assert np.all(r.language[1, layout.num_language // 2 :] == 0)  # padding
    assert np.all(r.patches[0] > 0) and r.state.min() > 0
    late = attribute(
        model, obs, _noise(0), Target((5, 10), None).checked(HORIZON, DIMS), "rollout", mode="step"
    )
    assert not np.allclose(late.patches, r.patches)  # another step and other queries read other rows


def test_a_randomised_expert_correlates_less_than_the_trained_model_under_other_noise(model):
    obs = random_observation(MINI, 2)
    rho = randomisation_check(model, obs, _noise(0), TARGET, "gxi", control_noise=_noise(1), mode="step")
    assert rho["random"] < rho["control"] - 0.3, rho


@pytest.fixture(scope="module")
def data_and_checkpoint(tmp_path_factory):
    from tests.e2e.builders import checkpoints, synthetic_dataset

    root = tmp_path_factory.mktemp("attribution")
    return synthetic_dataset(root / "data", episodes=1, length=6), checkpoints(root / "ckpt")[0]


def test_the_cli_writes_the_json_and_the_figures(data_and_checkpoint, tmp_path, capsys):
    data, ckpt = data_and_checkpoint
    args = ["attribute", "--ckpt", str(ckpt), "--data", str(data), "--episode", "0", "--frame", "2"]
    assert (
        probe_main(
            [
                *args,
                "--method",
                "gxi",
                "--mode",
                "step",
                "--dims",
                "0,2",
                "--steps",
                "1:4",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    result = json.loads((tmp_path / "attribution.json").read_text())
    assert result["target"] == {"steps": [1, 4], "dims": [0, 2], "reduce": "sum"}
    frame = result["frames"][0]
    assert set(frame["cameras"]) == {"front", "wrist"} and len(frame["cameras"]["front"]) == 16
    assert len(frame["tokens"]) == len(frame["language"]) and frame["tokens"][0] == "<bos>"
    assert set(frame["totals"]) == {"image/front", "image/wrist", "language", "state"}
    names = {p.name for p in tmp_path.iterdir()}
    assert {"overlay_front_frame2.png", "overlay_wrist_frame2.png", "tokens_frame2.png"} <= names
    assert "image/front" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "said"),
    [
        (["--frame", "6"], "--frame 6 is out of range: episode 0 has frames 0..5"),
        (["--frame", "0", "--dims", "0,4"], "--dims [0, 4] must list action dims in 0..3"),
        (["--frame", "0", "--steps", "4:2"], "--steps 4:2 is not a horizon range"),
        (["--frame", "0", "--steps", "0-3"], "--steps '0-3' must be a horizon range A:B"),
    ],
)
def test_bad_input_is_one_sentence(data_and_checkpoint, tmp_path, capsys, extra, said):
    data, ckpt = data_and_checkpoint
    args = ["attribute", "--ckpt", str(ckpt), "--data", str(data), "--episode", "0", "--out", str(tmp_path)]
    assert probe_main([*args, "--method", "gxi", *extra]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err


def test_target_reduces_a_slice_by_sum_or_norm():
    chunk = torch.zeros(1, HORIZON, 32)
    chunk[0, 1, 0], chunk[0, 2, 1], chunk[0, 6, 0] = 3.0, -4.0, 100.0
    assert float(Target((0, 5), (0, 1)).checked(HORIZON, DIMS)(chunk)) == -1.0
    assert float(Target((0, 5), (0, 1), "l2").checked(HORIZON, DIMS)(chunk)) == 5.0
    with pytest.raises(UserError, match="reduce"):
        Target(reduce="max").checked(HORIZON, DIMS)
