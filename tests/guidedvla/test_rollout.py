"""Closed-loop evaluation: the loop executes what the policy says, batched over worker envs, and reports
success with Wilson intervals."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from guidedvla.cli import main
from guidedvla.data.annotate import MODEL_DIM
from guidedvla.noise import ROLLOUT_NOISE, frame_noise
from guidedvla.processor import Processor
from guidedvla.rollout import (
    EvalResult,
    ExpertReplayPolicy,
    RandomChunkPolicy,
    evaluate,
    wilson_interval,
)
from guidedvla.sim.env import SuiteEnv
from guidedvla.sim.expert import run_expert
from guidedvla.sim.perturb import NONE, Perturbation
from guidedvla.sim.tasks import TASKS
from guidedvla.tokenizer import WordTokenizer

TASK_PAIR = ["pick-place", "button-press-topdown"]


@pytest.fixture(scope="module")
def processor() -> Processor:
    """Stats from render-free expert episodes, as a dataset's meta/stats.json would hold them."""
    states, actions = [], []
    for task in TASK_PAIR:
        with SuiteEnv(task, render=False) as env:
            episode = run_expert(env, 0)
            states.append(episode.frames["observation.state"])
            actions.append(episode.frames["action"])
    stats = {
        key: {"mean": np.concatenate(v).mean(0), "std": np.concatenate(v).std(0)}
        for key, v in (("observation.state", states), ("action", actions))
    }
    tokenizer = WordTokenizer.from_texts([text for t in TASKS.values() for text in t.instructions])
    return Processor.from_stats(stats, tokenizer)


def test_wilson_interval_matches_hand_computation():
    # z = 1.96: upper bound for 0/10 is z^2 / (n + z^2); 5/10 is centred on 0.5 with half-width 0.2634
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-4)


def test_processor_builds_the_model_observation_and_inverts_action_normalisation(processor):
    with SuiteEnv("pick-place", annotations=False) as env:
        frame = env.reset(0)
        instruction = env.instruction
    obs = processor.env_observation([frame, frame], [instruction, "open the drawer"])
    assert obs.images.shape == (2, 3, 3, 112, 112)
    assert obs.images.min() >= -1 and obs.images.max() <= 1
    assert obs.image_masks.tolist() == [[True, True, False]] * 2 and (obs.images[:, 2] == -1).all()
    assert obs.state.shape == (2, 32) and (obs.state[:, 4:] == 0).all()
    assert obs.token_masks[0].sum() == len(WordTokenizer.split(instruction)) + 2  # + bos and newline
    actions = np.random.default_rng(0).uniform(-1, 1, size=(2, 7, 4)).astype(np.float32)
    chunk = torch.from_numpy(processor.action_norm.normalize(actions))
    np.testing.assert_allclose(processor.env_action(chunk), actions, atol=1e-5)


def test_expert_replay_through_the_eval_loop_reaches_the_expert_success(processor, tmp_path):
    """The eval loop (2 worker envs taking turns, chunks replanned every 5 steps) with a policy that replays
    the scripted expert from its own copy of each scene gives exactly the expert's outcomes and lengths."""
    conditions = [NONE, Perturbation.parse("robot_init:1")]
    policy = ExpertReplayPolicy(processor, replan_every=5)
    result = evaluate(
        policy, processor, TASK_PAIR, conditions, 1, seed=100, replan_every=5, workers=2, progress=False,
        overlap=True,
    )  # fmt: skip
    policy.close()
    assert len(result.episodes) == 4 and result.config["workers"] == 2
    for ep in result.episodes:
        with SuiteEnv(ep["task"], Perturbation.parse(ep["condition"]), render=False) as env:
            expert = run_expert(env, ep["seed"])
        assert (ep["success"], ep["steps"]) == (expert.success, expert.length), ep
    assert result.success_rate("all", "none") == 1.0

    result.write(tmp_path / "results.json")
    saved = json.loads((tmp_path / "results.json").read_text())
    assert [(e["task"], e["condition"], e["seed"]) for e in saved["episodes"]] == [
        (t, c.name, 100) for t in TASK_PAIR for c in conditions
    ]
    row = next(r for r in saved["summary"] if r["task"] == "all" and r["condition"] == "none")
    assert row["ci95"] == pytest.approx(list(wilson_interval(2, 2)))
    assert "pick-place" in EvalResult(saved["episodes"], saved["config"], saved["timing"]).table()


@pytest.mark.parametrize("overlap", [False, True])
def test_more_workers_than_episodes_left_when_several_finish_in_one_round(processor, overlap):
    """3 workers, 4 episodes that all run out of time in their first round: three slots free up at once with
    one episode left in the queue (in lockstep; with overlap, groups {0, 2} and {1} free up in turn). Every
    episode is run exactly once."""
    policy = RandomChunkPolicy().eval()
    result = evaluate(
        policy, processor, ["button-press-topdown"], [NONE], 4, workers=3, max_steps=2, progress=False,
        overlap=overlap,
    )  # fmt: skip
    assert [(e["seed"], e["steps"]) for e in result.episodes] == [(100_000 + i, 2) for i in range(4)]
    assert result.config["workers"] == 3 and result.config["overlap"] == overlap


class NoiseRecorder(RandomChunkPolicy):
    """Records, per episode, the noise `evaluate` hands each of its chunks."""

    def __init__(self):
        super().__init__()
        self.config = SimpleNamespace(action_horizon=self.horizon, action_dim=MODEL_DIM)
        self.given: dict[int, list[torch.Tensor]] = {}

    def on_batch(self, specs):
        self.seeds = [s.seed for s in specs]

    def sample_actions(self, obs, noise=None, **_):
        for seed, row in zip(self.seeds, noise, strict=True):
            self.given.setdefault(seed, []).append(row)
        return super().sample_actions(obs)


def test_each_chunk_gets_the_noise_of_its_scene_and_index_whatever_the_batch(processor):
    """Common random numbers: chunk j of the scene with seed s starts from frame_noise(noise seed, s, j),
    whichever episodes share its batch (3 workers in two groups: two episodes in one batch, one alone)."""
    policy = NoiseRecorder().eval()
    result = evaluate(
        policy, processor, ["button-press-topdown"], [NONE], 3, workers=3, max_steps=5, replan_every=2,
        progress=False, noise_seed=4, overlap=True,
    )  # fmt: skip
    assert result.config["noise_seed"] == 4 and result.config["noise"] == ROLLOUT_NOISE
    assert sorted(policy.given) == [100_000, 100_001, 100_002]
    for seed, chunks in policy.given.items():
        assert len(chunks) == 3  # 5 steps at 2 per chunk
        for j, noise in enumerate(chunks):
            assert torch.equal(noise, frame_noise(4, seed, j, 50, MODEL_DIM))


def test_eval_command_runs_a_saved_checkpoint_and_writes_results(processor, tmp_path, capsys):
    from guidedvla.checkpoint import save_checkpoint
    from guidedvla.config import preset
    from guidedvla.model.pi0 import Pi0Model

    model = Pi0Model(preset("tiny"))
    save_checkpoint(tmp_path / "m.safetensors", model, extras={"processor": processor.to_json()})
    out = tmp_path / "r.json"
    args = ["eval", "--ckpt", str(tmp_path / "m.safetensors"), "--tasks", "button-press-topdown"]
    args += ["--episodes", "1", "--max-steps", "5", "--out", str(out), "--workers", "1"]
    assert main(args) == 0
    written = json.loads(out.read_text())
    assert written["episodes"][0]["steps"] == 5 and written["config"]["noise_seed"] == 0  # the default
    assert "button-press-topdown" in capsys.readouterr().out


def test_eval_without_a_checkpoint_is_one_sentence(tmp_path, capsys):
    args = [
        "eval",
        "--ckpt",
        str(tmp_path / "none.safetensors"),
        "--suite",
        "mt8",
        "--out",
        str(tmp_path / "r"),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --ckpt") and len(err.splitlines()) == 1


@pytest.mark.parametrize("flag", ["--workers", "--replan-every", "--episodes"])
def test_eval_with_a_count_below_one_is_one_sentence(flag, tmp_path, capsys):
    (tmp_path / "m.safetensors").touch()  # --ckpt is checked first, while parsing: it must exist
    args = ["eval", "--ckpt", str(tmp_path / "m.safetensors"), "--suite", "mt8", "--out", str(tmp_path / "r")]
    assert main([*args, flag, "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert flag in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_interventions_of_eval_act_on_their_heads_and_bad_specs_are_one_sentence():
    from guidedvla.capture import ControlOff, MixDepth, ScaleHeads
    from guidedvla.errors import UserError
    from guidedvla.rollout import InterventionPolicy, parse_intervention
    from tests.helpers import MINI, guided, perturb_weights, random_observation

    model = guided("all")
    perturb_weights(model)
    specs = parse_intervention("zero:skill+depth-noise:0.5+branch-off", model)
    assert specs == [ScaleHeads("skill", 0.0, model.guided_layers), MixDepth(0.5), ControlOff()]
    obs = random_observation(model.config, batch=2)
    noise = torch.randn(2, MINI.action_horizon, MINI.action_dim, generator=torch.Generator().manual_seed(0))
    plain = model.sample_actions(obs, noise=noise, num_steps=2)
    same = InterventionPolicy(model, parse_intervention("depth-noise:1", model))
    assert torch.equal(same.sample_actions(obs, noise=noise, num_steps=2), plain)  # delta 1: the features
    zeroed = InterventionPolicy(model, parse_intervention("zero:object", model))
    assert not torch.allclose(zeroed.sample_actions(obs, noise=noise, num_steps=2), plain, atol=1e-4)
    assert zeroed.config is model.config  # evaluate's noise reads the wrapped model's config
    from guidedvla.model.pi0 import Pi0Model

    plain_pi0 = Pi0Model(MINI)
    for spec, said in [
        ("zero:heads", "is not one of zero:object"),
        ("depth-noise:2", "must be a number in [0, 1]"),
        ("depth-noise:x", "must be a number in [0, 1]"),
    ]:
        with pytest.raises(UserError, match=re.escape(said)):
            parse_intervention(spec, model)
    for spec in ("branch-off", "depth-noise:0", "zero:depth", "zero:object", "zero:skill"):
        with pytest.raises(UserError, match=f"--intervene {spec}: the checkpoint"):
            parse_intervention(spec, plain_pi0)
    with pytest.raises(UserError, match="the checkpoint has no depth heads"):
        parse_intervention("zero:depth", guided("object"))


def test_tour_eval_with_an_intervention_then_compare_pairs_by_scene_and_noise(tmp_path, capsys):
    """README tour: `guidedvla eval ... --intervene zero:object --out ko.json`, then `guidedvla compare`; a bad
    spec is one sentence before any env starts."""
    base = ["eval", "--ckpt", "demo:guidedvla", "--tasks", "button-press-topdown", "--episodes", "1"]
    base += ["--max-steps", "4", "--workers", "1"]
    assert main([*base, "--out", str(tmp_path / "results.json")]) == 0
    assert main([*base, "--intervene", "zero:object", "--out", str(tmp_path / "ko.json")]) == 0
    assert json.loads((tmp_path / "ko.json").read_text())["config"]["intervene"] == "zero:object"
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "results.json"), "--vs", str(tmp_path / "ko.json")]) == 0
    out = capsys.readouterr().out
    assert "| button-press-topdown | 1 |" in out and out.strip().endswith("common random numbers")
    assert main([*base, "--intervene", "zero:everything", "--out", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --intervene 'zero:everything' is not one of") and len(err.splitlines()) == 1
