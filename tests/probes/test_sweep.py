"""Factor-quality sweeps: cells run once, resume after a kill, and run in a process pool and on Ray."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from guidedvla.checkpoint import save_checkpoint
from guidedvla.errors import UserError
from probes.sweep import SweepConfig, control_heads, run_sweep, slope_test
from sessions import Session
from tests.fixture_paths import REPO
from tests.helpers import guided, perturb_weights, random_observation
from tests.probes.test_probes import write_dataset

CALLS = {"finetune": 0, "evaluate": 0}


def fake_finetune(model, data, *, guidance, steps, batch_size, seed):
    """Stands in for guidedvla.train.finetune: a deterministic weight change per target level."""
    CALLS["finetune"] += 1
    tuned = copy.deepcopy(model)
    tuned.guidance = guidance
    perturb_weights(tuned, scale=0.02, seed=int(1000 * guidance.object_alpha) + steps + seed)
    return tuned


def fake_evaluate(model, *, extras, intervene, data, tasks, condition, episodes, seed):
    """Stands in for closed-loop rollouts: a success count that depends on the policy's actions."""
    CALLS["evaluate"] += 1
    obs = random_observation(model.config, batch=1, seed=seed)
    noise = torch.randn(1, model.config.action_horizon, 32, generator=torch.Generator().manual_seed(seed))
    actions = model.sample_actions(obs, noise=noise, num_steps=2, intervene=intervene)
    return {"successes": int(actions.abs().sum() * 1000) % (episodes + 1), "episodes": episodes}


def depth_finetune(model, data, *, guidance, steps, batch_size, seed):
    """Records whether the depth K/V the heads read while fine-tuning come from noise-mixed features."""
    obs = random_observation(model.config, batch=1)
    noisy = model.depth_kv(obs)[0][0]
    noise, model.depth_noise = model.depth_noise, None
    CALLS["noisy_features"] = noise is not None and not torch.equal(noisy, model.depth_kv(obs)[0][0])
    model.depth_noise = noise
    return copy.deepcopy(model)


def killed_evaluate(model, **kwargs):
    os._exit(9)  # the process dies mid-cell, after its fine-tuned model was saved


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    data = write_dataset(root / "data", episodes=2, length=6)
    model = guided("all")
    perturb_weights(model)
    save_checkpoint(root / "model.safetensors", model)
    return root, root / "model.safetensors", data


def strip(rows):
    return [{k: v for k, v in r.items() if k != "checkpoint"} for r in rows]


def _cells(quality, successes, scenes):
    """Done sweep cells on `scenes` shared scenes: cell i solves its first successes[i] scenes."""
    keys = [["push", "none", 100_000 + j] for j in range(scenes)]
    return [
        {"level": q, "quality": {"value": q, "metric": "mass"}, "scenes": keys,
         "outcomes": [j < k for j in range(scenes)]}
        for q, k in zip(quality, successes, strict=True)
    ]  # fmt: skip


def test_slope_of_success_on_quality_is_least_squares_with_a_paired_bootstrap_interval():
    rows = _cells([0.2, 0.5, 0.8], [20, 50, 80], 100)  # success = quality: slope 1 per unit
    test = slope_test(rows)
    assert test["slope"] == pytest.approx(1.0) and test["resolved"] and test["scenes_needed"] is None
    lo, hi = test["ci95"]
    # nested successes (a scene solved at a lower level is solved above): the paired spread is small; every
    # resample's slope lies in (0, 2)
    assert 0.8 < lo < 1.0 < hi < 1.2
    assert test["lowest_vs_highest"]["a_only"] == 0 and test["lowest_vs_highest"]["b_only"] == 60
    assert "resolved, the interval excludes 0" in test["verdict"]
    flat = slope_test(_cells([0.2, 0.8], [5, 6], 10))  # one discordant scene in ten
    assert not flat["resolved"] and flat["ci95"][0] <= 0 <= flat["ci95"][1]
    half = (flat["ci95"][1] - flat["ci95"][0]) / 2
    assert (
        flat["scenes_needed"] == int(np.ceil(10 * (half / 0.10) ** 2))
        and "unresolved at 10 scenes" in flat["verdict"]
    )


def test_slope_needs_paired_cells_with_outcomes():
    rows = _cells([0.2, 0.8], [1, 2], 4)
    rows[1]["scenes"] = rows[1]["scenes"][::-1]  # another run's scenes: nothing pairs
    assert slope_test(rows)["verdict"].startswith("no slope: fewer than two done cells")
    rerun = _cells([0.2, 0.5, 0.8], [1, 2, 3], 6)  # the sweep rerun with more scenes into the same session
    assert slope_test(rows + rerun)["cells"] == 3 and slope_test(rows + rerun)["scenes"] == 6
    assert slope_test(_cells([0.5, 0.5], [1, 2], 4))["verdict"].startswith("no slope: the measured quality")
    old = [{k: v for k, v in r.items() if k != "outcomes"} for r in _cells([0.2, 0.8], [1, 2], 4)]
    assert slope_test(old)["slope"] is None


def test_interrupted_cell_resumes_to_the_result_of_a_straight_run_and_done_cells_never_rerun(setup):
    root, ckpt, data = setup
    config = SweepConfig("object", levels=(0.5,), episodes=4, finetune_steps=3)
    straight = run_sweep(
        config, ckpt, data, root / "straight", workers=0, finetune_fn=fake_finetune, evaluate_fn=fake_evaluate
    )
    script = f"""
        from probes.sweep import SweepConfig, run_sweep
        from tests.probes.test_sweep import fake_finetune, killed_evaluate
        config = SweepConfig("object", levels=(0.5,), episodes=4, finetune_steps=3)
        run_sweep(config, {str(ckpt)!r}, {str(data)!r}, {str(root / "resumed")!r}, workers=0,
                  finetune_fn=fake_finetune, evaluate_fn=killed_evaluate)
    """
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO)
    assert proc.returncode == 9
    (cell,) = Session.open(root / "resumed").cells("object-finetune")
    assert cell.interrupted
    CALLS.update(finetune=0, evaluate=0)
    resumed = run_sweep(
        config, ckpt, data, root / "resumed", workers=0, finetune_fn=fake_finetune, evaluate_fn=fake_evaluate
    )
    assert CALLS == {"finetune": 0, "evaluate": 1}  # resumed after the saved fine-tuning
    assert strip(resumed) == strip(straight)
    assert cell.state()["attempts"] == 2 and cell.status == "done"
    row = straight[0]
    assert row["quality"]["metric"] == "object mass in mask" and 0 <= row["quality"]["value"] <= 1
    assert row["ci"][0] <= row["success"] <= row["ci"][1]
    run_sweep(
        config, ckpt, data, root / "resumed", workers=0, finetune_fn=fake_finetune, evaluate_fn=fake_evaluate
    )
    assert CALLS == {"finetune": 0, "evaluate": 1}  # a finished cell is never rerun


def test_depth_cells_run_in_a_process_pool_like_inline(setup):
    root, ckpt, data = setup
    config = SweepConfig("depth", levels=(0.0, 1.0), mode="inference", episodes=3)
    pooled = run_sweep(config, ckpt, data, root / "pool", workers=2, evaluate_fn=fake_evaluate)
    inline = run_sweep(config, ckpt, data, root / "inline", workers=0, evaluate_fn=fake_evaluate)
    assert strip(pooled) == strip(inline)
    assert [r["level"] for r in pooled] == [0.0, 1.0]
    assert all(r["quality"]["metric"] == "depth probe R^2" for r in pooled)
    # the control reads as many heads that never see the depth tokens: GuidedVLA's free heads {2, 3}
    assert all(r["quality"]["control_heads"] == [2, 3] for r in pooled)
    assert all(r["quality"]["control_r2"] <= 1.0 for r in pooled)


def test_depth_control_heads_never_read_depth():
    from guidedvla.config import GuidanceConfig

    assert control_heads(GuidanceConfig(variant="all"), 8) == (2, 3)
    assert control_heads(GuidanceConfig(variant="depth"), 8) == (2, 3)  # the head sets stay reserved
    assert control_heads(GuidanceConfig(variant="mixture"), 8) is None  # every head reads depth


def test_depth_noise_with_dataset_statistics_carries_no_trace_of_the_frame(setup):
    from guidedvla.capture import MixDepth
    from probes.extract import depth_feature_stats, open_frames
    from probes.sweep import cell_interventions

    root, ckpt, data = setup
    model = guided("all")
    perturb_weights(model)
    mean, std = depth_feature_stats(model, open_frames(data, model))
    assert len(mean) == len(std) == model.depth_encoder.feature_dim and min(std) > 0
    a, b = random_observation(model.config, seed=1), random_observation(model.config, seed=2)
    (mix,) = cell_interventions(SweepConfig("depth", levels=(0.0,), mode="inference"), 0.0, (mean, std))

    def kv(obs, mix):
        return torch.cat([t.flatten() for t in torch.utils._pytree.tree_leaves(model.depth_kv(obs, [mix]))])

    assert torch.equal(kv(a, mix), kv(b, mix))
    # measured on the batch instead, the noise's statistics are the frame's own: delta 0 leaks them
    leaky = MixDepth(0.0)
    assert not torch.equal(kv(a, leaky), kv(b, leaky))


def test_depth_finetune_cells_train_on_mixed_features_and_keep_the_clean_encoder(setup):
    root, ckpt, data = setup
    config = SweepConfig("depth", levels=(0.25,), episodes=2, finetune_steps=1)
    (row,) = run_sweep(
        config,
        ckpt,
        data,
        root / "depth-ft",
        workers=0,
        finetune_fn=depth_finetune,
        evaluate_fn=fake_evaluate,
    )
    assert CALLS["noisy_features"] and row["mode"] == "finetune"
    (saved,) = (root / "depth-ft" / "models").glob("depth-finetune-*.safetensors")
    from guidedvla.checkpoint import load_checkpoint

    tuned, _ = load_checkpoint(saved)
    assert type(tuned.depth_encoder).__name__ == "TinyDepthNet" and tuned.depth_noise is None


def test_cells_run_as_ray_tasks_on_a_local_cluster(setup):
    ray = pytest.importorskip("ray")
    root, ckpt, data = setup
    config = SweepConfig("depth", levels=(0.5,), mode="inference", episodes=2)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    try:
        rows = run_sweep(config, ckpt, data, root / "ray", ray_address="local", evaluate_fn=fake_evaluate)
    finally:
        ray.shutdown()
    inline = run_sweep(config, ckpt, data, root / "ray-inline", workers=0, evaluate_fn=fake_evaluate)
    assert strip(rows) == strip(inline)


def test_bad_sweeps_are_user_errors(setup):
    root, ckpt, data = setup
    with pytest.raises(UserError, match="only depth has an inference mode"):
        SweepConfig("object", levels=(0.5,), mode="inference")
    with pytest.raises(UserError, match=r"in \[0, 1\]"):
        SweepConfig("skill", levels=(1.5,))
    with pytest.raises(UserError, match="does not exist"):
        run_sweep(
            SweepConfig("depth", (0.5,), mode="inference"), root / "missing.safetensors", data, root / "s"
        )
