"""The causal head scan: a knockout of a head the model uses moves the chunk, one of a head it cannot use moves
nothing (exactly: the pairing shares noise and batch layout), mean/zero/pi0 modes, the seam's SetHeads, the
cache and progress, the closed-loop pairing across processes and the CLI (pool, read-back).

How a head is made "used": the test checkpoint's weights are set, not learned. In guided layer 4 the branch's
o_proj columns of object head 0 are scaled by 8 (the layer's output then carries mostly that head), and those of
free head 2 are zeroed (nothing it computes can reach the action)."""

from __future__ import annotations

import json

import pytest
import torch

from guidedvla.capture import ScaleHeads, SetHeads
from guidedvla.checkpoint import load_checkpoint, save_checkpoint
from guidedvla.errors import UserError
from guidedvla.noise import frame_noise
from guidedvla.rollout import DEFAULT_EVAL_WORKERS, EpisodeSpec
from probes.cli import probe_main
from probes.extract import load_model, open_frames
from probes.headscan import ARMS, NAMESPACE, Cell, ScanPolicy, arm_params, denoise, run_arm, scan
from sessions import Session
from tests.e2e.builders import checkpoints, synthetic_dataset
from tests.helpers import MINI, guided, perturb_weights, random_observation

LAYER, USED, UNUSED = 4, 0, 2  # a guided layer of the MINI model; an object head and a free head
FAST = {"episodes": [0], "stride": 2, "num_steps": 3}  # 3 frames, 3 denoising steps


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("headscan")
    guided_path, pi0_path = checkpoints(root / "ckpt")
    model, extras = load_checkpoint(guided_path)
    o_proj = model.expert_layers[LAYER].self_attn.object_branch.o_proj.weight
    H = model.config.expert.head_dim
    with torch.no_grad():
        o_proj[:, USED * H : (USED + 1) * H] *= 8
        o_proj[:, UNUSED * H : (UNUSED + 1) * H] = 0
    save_checkpoint(root / "used.safetensors", model, extras)
    data = synthetic_dataset(root / "data", episodes=2, length=6)
    return root, root / "used.safetensors", pi0_path, data


def opened(root, ckpt, data):
    session = Session.open(root / "session", create=True)
    model = load_model(session, ckpt)
    return session, model, open_frames(data, model)


def row(result, layer, head):
    return next(r for r in result["rows"] if (r["layer"], r["head"]) == (layer, head))


def test_set_heads_leaves_unselected_rows_bitwise_and_matches_scale_heads():
    torch.manual_seed(0)
    model = guided("all")
    perturb_weights(model, 0.2)
    obs, noise = random_observation(MINI, batch=2), torch.randn(2, MINI.action_horizon, 32)
    plain = model.sample_actions(obs, noise=noise)
    none = torch.zeros(2, 8, dtype=torch.bool)
    untouched = model.sample_actions(
        obs, noise=noise, intervene=[SetHeads(torch.zeros(1, 1, 1, 1), "all", [3], where=none)]
    )
    assert torch.equal(plain, untouched)
    scaled = model.sample_actions(obs, noise=noise, intervene=[ScaleHeads([5], 0.0, [LAYER])])
    zeroed = model.sample_actions(
        obs, noise=noise, intervene=[SetHeads(torch.zeros(1, 1, 1, 1), [5], [LAYER])]
    )
    assert torch.equal(scaled, zeroed) and not torch.equal(plain, scaled)
    # a knockout in row 0 only: row 0 as the knockout of the whole batch, row 1 as the plain model
    first = torch.tensor([[True], [False]])
    mixed = model.sample_actions(
        obs, noise=noise, intervene=[SetHeads(torch.zeros(1, 1, 1, 1), [5], [LAYER], where=first)]
    )
    assert torch.equal(mixed[0], scaled[0]) and torch.equal(mixed[1], plain[1])
    # the scan's loop over a prefix encoded once is sample_actions' loop, bit for bit
    obs = obs.to(model.device)
    looped, _ = denoise(model, obs.state, model.encode_prefix(obs), noise, model.config.num_steps)
    assert torch.equal(looped, plain)


@pytest.mark.parametrize("mode", ["zero", "mean"])
def test_a_used_head_moves_the_chunk_most_and_an_unusable_one_not_at_all(setup, mode):
    root, used, _, data = setup
    session, model, frames = opened(root, used, data)
    result = scan(model, frames, session, mode=mode, **FAST)
    # ranked by effect within the layer (a random model's early layers move the chunk a lot whatever the head)
    top = next(r for r in result["rows"] if r["layer"] == LAYER)
    assert (top["head"], top["group"]) == (USED, "object")
    free = [r for r in result["rows"] if r["layer"] == LAYER and r["group"] == "free"]
    assert {r["head"] for r in free} == {UNUSED, 3}
    assert all(top["to_original"]["ci95"][0] > r["to_original"]["ci95"][1] for r in free)
    assert row(result, LAYER, UNUSED)["to_original"] == {"mean": 0.0, "ci95": [0.0, 0.0]}
    groups = {g["group"]: g for g in result["groups"]}
    assert set(groups) == {"object", "skill", "depth", "free"} and groups["object"]["layers"] == [4, 5]
    assert groups["object"]["to_original"]["mean"] > 2 * groups["free"]["to_original"]["mean"]
    lo, hi = top["to_expert"]["ci95"]
    assert lo <= top["to_expert"]["mean"] <= hi and result["frames"] == 3
    assert result["matrix"]["to_original"][LAYER][USED] == top["to_original"]["mean"]


def test_mean_over_the_frame_itself_changes_nothing_and_zero_does(setup):
    root, used, _, data = setup
    session, model, frames = opened(root, used, data)
    one = {"episodes": [1], "stride": 6, "num_steps": 2}  # the first frame of episode 1 alone
    mean = scan(model, frames, session, mode="mean", reference_episodes=[1], **one)
    zero = scan(model, frames, session, mode="zero", **one)
    assert max(r["to_original"]["mean"] for r in mean["rows"]) < 1e-4  # float rounding of another batch size
    assert min(r["to_original"]["mean"] for r in zero["rows"] if r["head"] != UNUSED) > 1e-3


def test_pi0_mode_is_the_branch_off_on_the_branch_layers_and_needs_a_branch(setup):
    root, used, pi0, data = setup
    session, model, frames = opened(root, used, data)
    branch = scan(model, frames, session, mode="pi0", **FAST)
    zero = scan(model, frames, session, mode="zero", **FAST)
    assert {r["layer"] for r in branch["rows"]} == set(model.control_layers) == {4, 5}
    assert branch["matrix"]["to_original"][0] == [None] * 8
    # this project's variants put every factor in the branch: there, zeroing a head is switching it off
    for r in branch["rows"]:
        assert r["to_original"]["mean"] == pytest.approx(
            row(zero, r["layer"], r["head"])["to_original"]["mean"]
        )
    session, plain, frames = opened(root, pi0, data)
    with pytest.raises(UserError, match="--mode pi0 .* has none"):
        scan(plain, frames, session, mode="pi0", **FAST)


def test_cells_are_cached_one_entry_each_and_read_back(setup, tmp_path):
    root, used, _, data = setup
    session = Session.open(tmp_path / "session", create=True)
    model = load_model(session, used)
    frames = open_frames(data, model)
    calls = []

    def stop(done, total):
        calls.append((done, total))
        if done:
            raise KeyboardInterrupt  # a cancel after the first batch of frames

    with pytest.raises(KeyboardInterrupt):
        scan(model, frames, session, mode="pi0", progress=stop, **{**FAST, "batch_size": 2})
    assert calls == [(0, 60), (40, 60)]  # 20 cells x 3 frames; the first batch holds 2 frames
    first = scan(model, frames, session, mode="pi0", progress=lambda *a: calls.append(a), **FAST)
    cells = len(first["rows"]) + len(first["groups"])
    assert calls[2:] == [(0, 60), (60, 60)]
    assert first["timing"] == {**first["timing"], "cells_computed": cells, "cells_cached": 0}
    assert len(session.list_entries(NAMESPACE)) == cells + 1  # and the original chunk's distances
    again = scan(model, frames, session, mode="pi0", **FAST)
    assert again["timing"]["cells_computed"] == 0 and again["timing"]["cells_cached"] == cells
    assert {k: v for k, v in again.items() if k != "timing"} == {
        k: v for k, v in first.items() if k != "timing"
    }
    other = scan(model, frames, session, mode="pi0", **{**FAST, "seed": 1})  # another key: computed again
    assert other["timing"]["cells_computed"] == cells


def test_closed_loop_arms_on_one_noise_differ_only_by_the_knockout(setup):
    root, used, _, data = setup
    _, model, _ = opened(root, used, data)
    obs = random_observation(model.config, batch=1)
    noise = frame_noise(0, 7, 0, model.config.action_horizon, model.config.action_dim)[None]
    chunks = []
    for cell in [
        None,
        Cell((LAYER,), (UNUSED,)),
        Cell((LAYER,), (USED,)),
    ]:  # each arm on the scene with seed 7
        policy = ScanPolicy(model, cell, mode="zero", num_steps=2)
        policy.on_batch([EpisodeSpec(0, "push", "none", 7)])
        chunks.append(policy.sample_actions(obs, noise=noise))
    assert torch.equal(chunks[0], chunks[1]) and not torch.allclose(chunks[0], chunks[2], atol=1e-3)
    # the unknocked arm is the model itself (to float32 rounding: the arm's attention runs with a site)
    torch.testing.assert_close(
        chunks[0], model.sample_actions(obs, noise=noise, num_steps=2), atol=1e-4, rtol=1e-4
    )


def test_cli_scans_and_rolls_out_in_a_pool_as_in_process_and_reads_everything_back(setup, tmp_path, capsys):
    """The scan's cells and the closed loop's arms (top head and head groups) in a pool of 2: the scan equals
    the in-process one; the original arm, run beside five others in worker processes, acts exactly as it does
    alone in this process; a rerun computes nothing."""
    root, used, _, data = setup
    out = tmp_path / "out"
    args = ["headscan", "--ckpt", str(used), "--data", str(data), "--episodes", "0", "--stride", "3"]
    args += ["--num-steps", "2", "--top-k", "1", "--closed-loop-episodes", "1", "--max-steps", "2"]
    args += ["--closed-loop-cells", "both", "--workers", "2", "--out", str(out)]
    assert probe_main(args) == 0
    said = capsys.readouterr().out
    result = json.loads((out / "headscan.json").read_text())
    assert (out / "headscan.png").stat().st_size > 1000
    assert len(result["matrix"]["to_original"]) == 8 and len(result["rows"]) == 64
    means = [r["to_original"]["mean"] for r in result["rows"]]
    assert means == sorted(means, reverse=True)
    top = result["rows"][0]
    assert f"largest change: layer {top['layer']} head {top['head']} ({top['group']})" in said
    session, model, frames = opened(tmp_path, used, data)  # another session: everything computed here
    inline = scan(model, frames, session, episodes=[0], stride=3, num_steps=2)
    assert inline["timing"]["cells_computed"] == 68
    assert {k: v for k, v in inline.items() if k != "timing"} == {
        k: v for k, v in result.items() if k not in ("timing", "closed_loop")
    }
    cl = result["closed_loop"]
    (row,) = cl["rows"]
    assert (row["layer"], row["head"], row["scenes"]) == (top["layer"], top["head"], 1)
    assert row["difference"]["mean"] == pytest.approx(row["success_knockout"] - row["success_original"])
    assert 0 <= row["mcnemar_p"] <= 1 and "scenes" in row["power"]
    assert [g["group"] for g in cl["groups"]] == ["object", "skill", "depth", "free"]
    assert cl["groups"][0]["layers"] == [4, 5] and cl["timing"]["arms_computed"] == 6
    pooled = {json.dumps(c.params["cell"]): c.result for c in Session.open(out / "session").cells(ARMS)}
    assert len({json.dumps(r["scenes"]) for r in pooled.values()}) == 1  # every arm on the same scene
    params = arm_params(session, model, frames, inline, None, ["push"], 1, 2, DEFAULT_EVAL_WORKERS)
    run_arm(str(session.root), model, "cpu", torch.float32, frames.processor, None, params, None)
    alone = session.cell(ARMS, params).result
    assert (
        alone["trace"] == pooled['"original"']["trace"]
        and alone["success"] == pooled['"original"']["success"]
    )
    assert len({r["trace"][0] for r in pooled.values()}) == 6  # every knockout acted otherwise
    assert probe_main(args) == 0  # read back: no cell, no arm computed
    again = json.loads((out / "headscan.json").read_text())
    assert again["timing"]["cells_computed"] == 0 and again["closed_loop"]["timing"]["arms_computed"] == 0
    assert again["closed_loop"]["rows"] == cl["rows"] and again["closed_loop"]["groups"] == cl["groups"]


def test_bad_input_is_one_sentence(setup, tmp_path, capsys):
    root, used, pi0, data = setup
    base = ["headscan", "--data", str(data), "--out", str(tmp_path / "o"), "--num-steps", "1"]
    for args, says in [
        (["--ckpt", str(pi0), "--mode", "pi0"], "--mode pi0 switches a factor branch off"),
        (["--ckpt", str(used), "--top-k", "2"], "--top-k and --closed-loop-episodes go together"),
        (["--ckpt", str(used), "--closed-loop-episodes", "2"], "--closed-loop-cells top rolls out the top"),
        (["--ckpt", str(used), "--ray", "nohost"], "--ray 'nohost' is not a Ray address"),
        (["--ckpt", str(used), "--episodes", "7"], "--episodes 7 is out of range"),
    ]:
        assert probe_main(base + args) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and len(err.splitlines()) == 1
