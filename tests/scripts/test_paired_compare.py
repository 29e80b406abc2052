"""scripts/paired_compare.py on files written by `EvalResult.write` (what `guidedvla eval` writes): episodes
paired by scene, McNemar exact, the power line."""

import subprocess
import sys

from guidedvla.rollout import EvalResult
from tests.fixture_paths import REPO

SCRIPT = REPO / "scripts" / "paired_compare.py"


def _write(path, outcomes, seed0=0, task="push", replan_every=5):
    episodes = [
        {"task": task, "condition": "none", "seed": seed0 + i, "success": ok, "steps": 10}
        for i, ok in enumerate(outcomes)
    ]
    config = {"ckpt": "m.safetensors", "replan_every": replan_every, "max_steps": None}
    EvalResult(episodes=episodes, config=config, timing={}).write(path)


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_pairs_by_scene_and_counts_discordant_pairs(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    # side A: 6 scenes, 1 solved; side B solves all 6, split over two files, plus a scene A never ran
    _write(a / "eval_pi0.json", [False] * 5 + [True])
    _write(b / "eval_pi0.json", [True] * 3, replan_every=2)
    _write(b / "eval_pi0.more.json", [True] * 3 + [False], seed0=3, replan_every=2)
    out = _run(a / "eval_pi0.json", "--vs", b / "eval_pi0.json", b / "eval_pi0.more.json", "--resolve", "20")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    # 6 shared scenes; 0 discordant for A, 5 for B: exact two-sided p = 2 / 2^5; Agresti-Min interval (0.5 and
    # 5.5 of 8): 0.625 -+ 1.96 sqrt(6 - 25/8) / 8 = [0.210, 1.040], clipped at 100
    assert lines[2] == "| pi0 | 6 | 16.7 | 100.0 | +83.3 [+21, +100] | 0 / 5 | 0.062 |"
    # discordance 5/6, a 20-point difference: (1.96 sqrt(5/6) + 0.8416 sqrt(5/6 - 0.04))^2 / 0.04 = 161.1
    assert lines[4] == (
        "pi0: at the observed discordance (5 of 6 scenes), a 20-point difference needs 162 scenes to resolve "
        "(McNemar, alpha 0.05, power 0.8)"
    )
    assert lines[5].startswith(
        "paired by scene only"
    )  # these files drew their flow noise from the global RNG


def test_sides_without_a_shared_scene_are_refused(tmp_path):
    _write(tmp_path / "eval_pi0.json", [True])
    _write(tmp_path / "eval_all.json", [True])
    out = _run(tmp_path / "eval_pi0.json", "--vs", tmp_path / "eval_all.json")
    assert out.returncode == 1 and out.stdout == ""
    assert "share no (task, condition, seed)" in out.stderr
