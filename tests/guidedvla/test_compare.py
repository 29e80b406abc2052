"""`guidedvla compare` on files `EvalResult.write` wrote: rows per task, the pairing sentence that tells common
random numbers from scenes alone, and bad files as one sentence."""

from __future__ import annotations

import pytest

from guidedvla.cli import main
from guidedvla.noise import ROLLOUT_NOISE
from guidedvla.rollout import EvalResult


def _write(path, outcomes, task="push", noise_seed=None):
    episodes = [
        {"task": task, "condition": "none", "seed": 100_000 + i, "success": ok, "steps": 10}
        for i, ok in enumerate(outcomes)
    ]
    config = {"ckpt": "m.safetensors", "replan_every": 2, "max_steps": None}
    if noise_seed is not None:
        config |= {"noise": ROLLOUT_NOISE, "noise_seed": noise_seed}
    EvalResult(episodes=episodes, config=config, timing={}).write(path)


def test_rows_per_task_and_a_pooled_row_with_common_random_numbers(tmp_path, capsys):
    _write(tmp_path / "a_push.json", [True, True, False, False], noise_seed=0)
    _write(tmp_path / "a_drawer.json", [True, False], task="drawer-open", noise_seed=0)
    _write(tmp_path / "b.json", [True, False, False, True], noise_seed=0)
    args = ["compare", str(tmp_path / "a_push.json"), str(tmp_path / "a_drawer.json"), "--vs"]
    assert main([*args, str(tmp_path / "b.json")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    # only push is shared: one row, no pooled row; 1 discordant each way, McNemar p = 1; Agresti-Min (1.5 and
    # 1.5 of 6): 0 -+ 1.96 sqrt(3) / 6 = -+0.566
    assert lines[2] == "| push | 4 | 50.0 | 50.0 | +0.0 [-57, +57] | 1 / 1 | 1.000 |"
    assert not any(line.startswith("| pooled") for line in lines)
    assert (
        lines[-1]
        == f"paired by scene and by flow noise ({ROLLOUT_NOISE}, noise seed 0): common random numbers"
    )


def test_other_noise_seeds_pair_by_scene_only(tmp_path, capsys):
    _write(tmp_path / "a.json", [True, False], noise_seed=0)
    _write(tmp_path / "b.json", [True, True], noise_seed=1)
    assert main(["compare", str(tmp_path / "a.json"), "--vs", str(tmp_path / "b.json"), "--by", "none"]) == 0
    out = capsys.readouterr().out
    assert "| all | 2 | 50.0 | 100.0 |" in out and out.strip().splitlines()[-1].startswith(
        "paired by scene only"
    )


@pytest.mark.parametrize(
    "content", ["{not json", '{"config": {}}', '{"config": {}, "episodes": [{"task": 1}]}']
)
def test_a_file_that_is_not_an_eval_result_is_one_sentence(tmp_path, capsys, content):
    _write(tmp_path / "b.json", [True])
    (tmp_path / "a.json").write_text(content)
    assert main(["compare", str(tmp_path / "a.json"), "--vs", str(tmp_path / "b.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {tmp_path / 'a.json'} is not a results file of `guidedvla eval`")
    assert len(err.splitlines()) == 1
