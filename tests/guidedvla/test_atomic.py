"""guidedvla/atomic.py at the core's real call sites, and the rule that the core imports nothing above it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from guidedvla.rollout import EvalResult
from tests.fixture_paths import REPO


def _result(config: dict) -> EvalResult:
    episodes = [
        {"index": 0, "task": "pick-place", "condition": "none", "seed": 0, "success": True, "steps": 9}
    ]
    return EvalResult(episodes=episodes, config=config, timing={"policy_s": 1.5})


def test_eval_result_write_that_fails_keeps_the_old_file_byte_for_byte_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "eval.json"
    _result({"ckpt": "a.safetensors"}).write(path)
    before = path.read_bytes()
    with pytest.raises(TypeError):
        _result({"ckpt": "b.safetensors", "policy": object()}).write(path)  # fails while serialising
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["eval.json"]


def test_guidedvla_imports_no_module_of_sessions_probes_or_workbench():
    code = (
        "import sys, guidedvla, guidedvla.atomic, guidedvla.checkpoint, guidedvla.train, guidedvla.rollout, "
        "guidedvla.cli, guidedvla.sim.collect\n"
        "above = sorted(m for m in sys.modules if m.split('.')[0] in ('sessions', 'probes', 'workbench'))\n"
        "assert not above, above"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
