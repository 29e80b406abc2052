"""openpi norm stats of an official checkpoint folder (guidedvla.openpi_assets): openpi's z-score exactly, and a
folder without usable stats is one sentence naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from guidedvla.errors import UserError
from guidedvla.openpi_assets import read_norm_stats
from tests.helpers import LIBERO_ACTIONS as ACTIONS
from tests.helpers import LIBERO_STATE as STATE
from tests.helpers import write_openpi_norm_stats


def test_norm_stats_give_openpis_z_score_with_eps_and_no_std_floor(tmp_path):
    write_openpi_norm_stats(tmp_path, "ybwowen/libero", STATE, ACTIONS)  # a repo id with a slash
    state_norm, action_norm = read_norm_stats(tmp_path)
    x = np.random.default_rng(0).normal(size=(3, 8))
    mean, std = np.array(STATE[0]), np.array(STATE[1])
    expected = ((x - mean) / (std + 1e-6)).astype(
        np.float32
    )  # openpi transforms.Normalize, float64 then cast
    out = state_norm.normalize(x)
    np.testing.assert_array_equal(out[:, :8], expected)
    assert out.shape == (3, 32) and not out[:, 8:].any()
    assert np.isfinite(out).all()  # std 0: divided by 1e-6, not floored, as openpi does
    assert action_norm.mean.dtype == np.float64 and action_norm.eps == 1e-6
    y = np.random.default_rng(1).normal(size=(2, 5, 32)).astype(np.float32)
    a_mean, a_std = np.array(ACTIONS[0]), np.array(ACTIONS[1])
    np.testing.assert_array_equal(action_norm.unnormalize(y), y[..., :7] * (a_std + 1e-6) + a_mean)


def test_data_with_fewer_dims_than_the_stats_uses_their_first_dims_as_openpi_cuts_them(tmp_path):
    write_openpi_norm_stats(tmp_path, "libero", STATE, ACTIONS)
    state_norm, _ = read_norm_stats(tmp_path, "libero")
    x = np.ones((2, 5))
    mean, std = np.array(STATE[0][:5]), np.array(STATE[1][:5])
    np.testing.assert_array_equal(
        state_norm.normalize(x)[:, :5], ((x - mean) / (std + 1e-6)).astype(np.float32)
    )


def test_data_with_more_dims_than_the_stats_is_one_sentence_naming_both_counts(tmp_path):
    """openpi's Normalize cuts the stats to the data (`mean[..., : x.shape[-1]]`), so longer data cannot be
    normalised there either."""
    write_openpi_norm_stats(tmp_path, "libero", STATE, ACTIONS)
    state_norm, action_norm = read_norm_stats(tmp_path)
    with pytest.raises(UserError, match=r"the data has 9 dims but the normalisation stats only 8"):
        state_norm.normalize(np.zeros((2, 9)))
    with pytest.raises(UserError, match=r"the data has 8 dims but the normalisation stats only 7"):
        action_norm.normalize(np.zeros((2, 5, 8)))
    assert state_norm.normalize(np.zeros((2, 8))).shape == (2, 32)  # as many dims: fine


def test_a_folder_without_assets_or_without_stats_is_one_sentence_naming_it(tmp_path):
    with pytest.raises(UserError, match="has no assets/ folder"):
        read_norm_stats(tmp_path)
    (tmp_path / "assets" / "libero").mkdir(parents=True)
    with pytest.raises(UserError, match=r"assets holds no <repo>/norm_stats\.json"):
        read_norm_stats(tmp_path)


def test_several_repos_say_to_keep_only_the_checkpoints_own_and_a_named_repo_must_exist(tmp_path):
    write_openpi_norm_stats(tmp_path, "libero", STATE, ACTIONS)
    write_openpi_norm_stats(tmp_path, "ybwowen/libero", STATE, ACTIONS)
    # no command names a repo: the remedy is one a user can carry out on the folder
    with pytest.raises(
        UserError,
        match=r"several repos \['libero', 'ybwowen/libero'\]; keep only the assets/<repo> folder of the data "
        r"the checkpoint was trained with$",
    ):
        read_norm_stats(tmp_path)
    assert read_norm_stats(tmp_path, "ybwowen/libero")[0].mean.size == 8
    with pytest.raises(UserError, match=r"droid/norm_stats\.json does not exist"):
        read_norm_stats(tmp_path, "droid")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("norm_stats"), "has no 'norm_stats' object"),
        (lambda d: d["norm_stats"].pop("actions"), "has no norm_stats.actions entry"),
        (lambda d: d["norm_stats"]["state"].pop("std"), "has no list norm_stats.state.std"),
        (lambda d: d["norm_stats"]["actions"]["mean"].__setitem__(2, float("nan")), "NaN or infinite"),
        (lambda d: d["norm_stats"]["actions"]["std"].pop(), "7 means but 6 stds"),
        (lambda d: d["norm_stats"]["state"].__setitem__("mean", ["a"] * 8), "not a list of numbers"),
    ],
)
def test_stats_missing_a_key_or_holding_nan_are_one_sentence_naming_the_file(tmp_path, edit, message):
    path = write_openpi_norm_stats(tmp_path, "libero", STATE, ACTIONS)
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))  # json writes NaN as the bare literal NaN, which json.loads accepts
    with pytest.raises(UserError, match=message) as info:
        read_norm_stats(tmp_path)
    assert str(path) in str(info.value)


def test_a_stats_file_that_is_not_json_is_one_sentence(tmp_path):
    path = write_openpi_norm_stats(tmp_path, "libero", STATE, ACTIONS)
    path.write_text("{truncated")
    with pytest.raises(UserError, match="is not JSON"):
        read_norm_stats(tmp_path)
