"""scripts/results_table.py on files written by `EvalResult.write`: episodes pooled across files, counted once."""

import subprocess
import sys

from guidedvla.rollout import EvalResult
from tests.fixture_paths import REPO

SCRIPT = REPO / "scripts" / "results_table.py"


def _write(path, ckpt, episodes, replan_every=5):
    config = {"ckpt": ckpt, "replan_every": replan_every, "max_steps": None}
    EvalResult(episodes=episodes, config=config, timing={}).write(path)


def _ep(task, condition, seed, success):
    return {"task": task, "condition": condition, "seed": seed, "success": success, "steps": 10}


def _table(*files):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, files)], capture_output=True, text=True)


def test_episodes_pool_across_files_once_each_and_perturbed_conditions_pool(tmp_path):
    ckpt = "runs/x/pi0/model.safetensors"
    # seeds 0-1 in-domain in one file; seeds 1-2 plus two perturbed cells in another (seed 1 is the same scene)
    _write(tmp_path / "eval_pi0.json", ckpt, [_ep("push", "none", 0, True), _ep("push", "none", 1, False)])
    _write(
        tmp_path / "perturb_pi0.more.json",
        ckpt,
        [
            _ep("push", "none", 1, False),
            _ep("push", "none", 2, True),
            _ep("push", "camera:1", 0, True),
            _ep("drawer-open", "noise:1", 0, False),
        ],
    )
    out = _table(tmp_path / "eval_pi0.json", tmp_path / "perturb_pi0.more.json")
    assert out.returncode == 0, out.stderr
    success, per_task = out.stdout.strip().split("\n\n")
    header, _, row = success.splitlines()
    assert header == "| variant | none | camera:1 | noise:1 | perturbed, pooled |"
    # none: 2 of 3 distinct seeds; camera 1/1; noise 0/1; pooled 1/2 (Wilson 95% of 1/2 is [9.5, 90.5])
    assert (
        row
        == "| pi0 | 66.7 [21, 94] (n=3) | 100.0 [21, 100] (n=1) | 0.0 [0, 79] (n=1) | 50.0 [9, 91] (n=2) |"
    )
    assert per_task.splitlines()[0] == "| variant | push | all |"
    assert per_task.splitlines()[2] == "| pi0 | 67 | 67 |"


def test_files_of_one_variant_with_different_protocols_are_refused(tmp_path):
    _write(tmp_path / "eval_all.json", "a.safetensors", [_ep("push", "none", 0, True)], replan_every=5)
    _write(tmp_path / "perturb_all.json", "a.safetensors", [_ep("push", "none", 1, True)], replan_every=10)
    out = _table(tmp_path / "eval_all.json", tmp_path / "perturb_all.json")
    assert out.returncode == 1 and out.stdout == ""
    assert "variant all was evaluated as" in out.stderr and "pass files of one protocol" in out.stderr
