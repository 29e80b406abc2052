"""The pi0.5 processor (guidedvla.processor, lerobot 0.6.1's pi05 pipeline): quantile normalisation, the state
discretised into the prompt exactly as `fixtures/pi05_reference` records it, the prompt tokenised as written, and
the same tokens through the training / probe path as through `Processor.observation`."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from guidedvla.config import PRESETS
from guidedvla.data.annotate import Normalizer
from guidedvla.data.batches import Collate, FrameDataset
from guidedvla.data.lerobot import LeRobotV3Dataset
from guidedvla.errors import UserError
from guidedvla.processor import (
    PROCESSOR_KEY,
    Processor,
    build_tokenizer,
    pi05_prompt,
    processor_for,
    saved_processor,
    state_bins,
)
from guidedvla.tokenizer import BOS_ID, NEWLINE_ID, UNK_ID
from tests.fixture_paths import FIXTURES, lerobot_v3_fixture

TINY05 = PRESETS["tiny05"]


@pytest.fixture(scope="module")
def reference() -> tuple[dict, dict]:
    if FIXTURES is None or not (FIXTURES / "pi05_reference").exists():
        pytest.skip("shared/fixtures/pi05_reference not found; set GUIDEDVLA_FIXTURES")
    root = FIXTURES / "pi05_reference"
    return json.loads((root / "config.json").read_text())["prompt"], load_file(root / "io.safetensors")


@pytest.fixture(scope="module")
def sample_a() -> LeRobotV3Dataset:
    return LeRobotV3Dataset(lerobot_v3_fixture() / "sample_a", cache_episodes=1)


def lerobot_quantiles(x: np.ndarray, q01: np.ndarray, q99: np.ndarray, inverse: bool = False) -> np.ndarray:
    """lerobot's NormalizerProcessorStep QUANTILES (float32 torch, eps 1e-8 for a zero range), written out."""
    x, q01, q99 = (torch.tensor(np.asarray(a, np.float32)) for a in (x, q01, q99))
    denom = q99 - q01
    denom = torch.where(denom == 0, torch.tensor(1e-8, dtype=torch.float32), denom)
    if inverse:
        return ((x + 1.0) * denom / 2.0 + q01).numpy()
    return (2.0 * (x - q01) / denom - 1.0).numpy()


# --- the prompt ------------------------------------------------------------------------------------------------


def test_pi05_prompt_reproduces_the_fixtures_prompts_and_state_bins(reference):
    prompt, io = reference
    np.testing.assert_array_equal(state_bins(io["state"]), io["state_bins"])
    for b, task in enumerate(prompt["tasks_raw"]):
        assert pi05_prompt(task, io["state"][b]) == prompt["prompts"][b]


def test_the_fixtures_stand_in_tokens_are_bos_and_our_prompts_characters_with_no_newline_appended(reference):
    """The fixture's tokenizer is one token per character (ord + 4, <bos> 2): its lang_tokens spell our prompt
    strings exactly, so the string lerobot tokenised ends with 'Action: ' and nothing is appended."""
    prompt, io = reference
    for b, task in enumerate(prompt["tasks_raw"]):
        ids = [2] + [ord(c) + 4 for c in pi05_prompt(task, io["state"][b])]
        valid = int(io["lang_masks"][b].sum())
        assert io["lang_tokens"][b, :valid].tolist() == ids and valid == prompt["valid_tokens_per_sample"][b]
        assert (io["lang_tokens"][b, valid:] == 0).all()


def test_state_bins_are_lerobots_digitize_at_the_edges_not_a_float_formula():
    x = np.array([-3.0, -1.0, -1 + 1 / 128, -1e-30, 0.0, 1e-30, 0.99, 1 - 1 / 128, 1.0, 7.0], np.float32)
    expected = np.digitize(x, np.linspace(-1, 1, 256 + 1)[:-1]) - 1  # lerobot's Pi05PrepareStateTokenizer
    np.testing.assert_array_equal(state_bins(x), expected)
    # below -1 prints -1, 1 and above 255; a tiny negative is bin 127 although (x + 1) * 128 rounds to 128
    assert state_bins(x).tolist() == [-1, 0, 1, 127, 128, 128, 254, 255, 255, 255]
    assert state_bins(x).dtype == np.int64


def test_pi05_prompt_cleans_the_task_as_lerobot_and_prints_every_bin_of_the_unpadded_state():
    state = np.array([-2.0, 0.0, 1.0], np.float32)
    assert pi05_prompt("  pick_up the\nbowl ", state) == "Task: pick up the bowl, State: -1 128 255;\nAction: "
    with pytest.raises(ValueError, match="one frame"):
        pi05_prompt("a", state[None])


# --- quantile normalisation -------------------------------------------------------------------------------------


def test_quantile_normalisation_is_lerobots_bit_for_bit_unclipped_with_eps_for_a_zero_range(sample_a):
    stats = sample_a.stats["observation.state"]
    assert stats["q01"][7] == stats["q99"][7]  # the fixture's last state dim has a zero quantile range
    norm = Normalizer.from_stats(sample_a.stats, "observation.state", mode="quantile")
    raw = sample_a.read_episode(0, ["observation.state"])["observation.state"]
    out = norm.normalize(raw)
    assert out.shape == (len(raw), 32) and out.dtype == np.float32 and (out[:, 8:] == 0).all()
    np.testing.assert_array_equal(out[:, :8], lerobot_quantiles(raw, stats["q01"], stats["q99"]))
    assert np.abs(out[:, :7]).max() > 1  # the frames past q01 / q99 are not clipped
    assert np.abs(out[:, 7]).max() > 1e6  # x - q01 over lerobot's eps 1e-8
    y = np.random.default_rng(0).uniform(-1.2, 1.2, (3, 5, 32)).astype(np.float32)
    inverse = lerobot_quantiles(y[..., :8], stats["q01"], stats["q99"], inverse=True)
    np.testing.assert_array_equal(norm.unnormalize(y), inverse)
    np.testing.assert_array_equal(norm.unnormalize(torch.from_numpy(y)).numpy(), inverse)


def test_quantile_normalisation_of_stats_without_quantiles_is_refused_in_one_sentence():
    stats = {"action": {"mean": np.zeros(3), "std": np.ones(3)}}
    with pytest.raises(UserError, match=r"no q01/q99 for 'action'"):
        Normalizer.from_stats(stats, "action", mode="quantile")


def test_a_pi05_processor_survives_the_checkpoint_round_trip_exactly_and_old_json_is_mean_std(sample_a):
    processor = processor_for(TINY05, {}, sample_a)
    again = Processor.from_json(processor.to_json())
    assert again.state_in_prompt and again.max_token_len == TINY05.max_token_len
    for a, b in ((again.state_norm, processor.state_norm), (again.action_norm, processor.action_norm)):
        assert (a.mode, a.eps, a.q01.dtype) == ("quantile", 1e-8, np.float32)
        np.testing.assert_array_equal(a.q01, b.q01)
        np.testing.assert_array_equal(a.q99, b.q99)
    old = json.loads(processor.to_json())
    old.pop("state_in_prompt")
    for key in ("state", "action"):  # a processor JSON written before the modes: mean and std only
        old[key] = {"mean": [0.0] * 8, "std": [2.0] * 8}
    legacy = Processor.from_json(json.dumps(old))
    assert not legacy.state_in_prompt and legacy.state_norm.mode == "mean_std"
    np.testing.assert_array_equal(legacy.state_norm.normalize(np.full((1, 8), 4.0))[0, :8], 2.0)


def test_a_pi05_processors_actions_invert_its_quantile_targets(sample_a):
    processor = processor_for(TINY05, {}, sample_a)
    actions = sample_a.read_episode(0, ["action"])["action"][None, :10]  # [1, horizon, D]
    targets = processor.model_actions(actions, np.zeros((1, 8), np.float32))
    back = processor.env_action(torch.from_numpy(targets))
    np.testing.assert_allclose(back, actions, atol=1e-6)


# --- tokens ---------------------------------------------------------------------------------------------------


def test_the_pi05_word_tokenizer_knows_every_bin_and_template_word_and_appends_no_newline(sample_a):
    tokenizer = build_tokenizer(sample_a.tasks, TINY05.vocab_size, "sample_a", state_in_prompt=True)
    for b in range(-1, 256):
        assert str(b).lstrip("-") in tokenizer.vocab
    prompt = pi05_prompt(sample_a.tasks[0], np.array([-1.5, 0.0, 0.999], np.float32))
    ids = tokenizer.encode_prompt(prompt)
    assert UNK_ID not in ids and ids[0] == BOS_ID and ids.count(BOS_ID) == 1
    words = [tokenizer.vocab[i] for i in ids[1:]]
    assert words[-4:] == [";", "\n", "action", ":"] and ids[-4 + 1] == NEWLINE_ID  # the prompt's own newline
    assert words[words.index("state") + 2 :][:4] == ["-", "1", "128", "255"]
    # a pi0 word tokenizer lacks the bins: the pi0.5 prompt would be mostly unknown
    plain = build_tokenizer(sample_a.tasks, TINY05.vocab_size, "sample_a")
    assert UNK_ID in plain.encode_prompt(prompt)


def test_pi05_observation_tokens_are_bos_and_the_prompt_right_padded_and_truncated_keeping_bos(sample_a):
    processor = processor_for(TINY05, {}, sample_a)
    raw = sample_a.read_episode(0, ["observation.state"])["observation.state"][:2]
    rgb = {c: sample_a.read_video(0, f"observation.images.{c}")[:2] for c in processor.cameras}
    obs = processor.observation(rgb, raw, [sample_a.tasks[0]] * 2)
    normalised = processor.state_norm.normalize(raw)
    for b in range(2):
        ids = processor.tokenizer.encode_prompt(pi05_prompt(sample_a.tasks[0], normalised[b, :8]))
        assert obs.tokens[b, : len(ids)].tolist() == ids and int(obs.token_masks[b].sum()) == len(ids)
        assert obs.tokens[b, len(ids) :].eq(0).all()
    np.testing.assert_array_equal(obs.state.numpy(), normalised)  # still there, padded; pi0.5 ignores it
    short = dataclasses.replace(processor, max_token_len=6)
    cut = short.observation(rgb, raw, [sample_a.tasks[0]] * 2)
    assert cut.tokens[0].tolist() == ids[:6] and cut.token_masks.all()  # lerobot truncation='max_length'


def test_processor_for_a_pi05_model_builds_lerobots_pi05_pipeline(sample_a):
    processor = processor_for(TINY05, {}, sample_a)
    assert processor.state_in_prompt and processor.max_token_len == TINY05.max_token_len
    assert processor.state_norm.mode == processor.action_norm.mode == "quantile"
    pi0 = processor_for(PRESETS["tiny"], {}, sample_a)
    assert not pi0.state_in_prompt and pi0.state_norm.mode == "mean_std"


def test_a_saved_processor_of_the_other_family_is_refused_in_one_sentence(sample_a):
    pi0 = processor_for(PRESETS["tiny"], {}, sample_a)
    with pytest.raises(UserError, match="does not write the state into the prompt, but the model is a pi05"):
        saved_processor(TINY05, {PROCESSOR_KEY: pi0.to_json()}, "ckpt.safetensors")
    pi05 = processor_for(TINY05, {}, sample_a)
    with pytest.raises(UserError, match="writes the state into the prompt, but the model is a pi0 "):
        saved_processor(PRESETS["tiny"], {PROCESSOR_KEY: pi05.to_json()}, "ckpt.safetensors")


def test_frame_dataset_and_collate_give_the_tokens_processor_observation_gives_for_each_frame(sample_a):
    processor = processor_for(TINY05, {}, sample_a)
    frames = FrameDataset.for_model(sample_a.root, TINY05, processor=processor)
    collate = Collate(processor.tokenizer, processor.max_token_len)
    for episode in range(sample_a.num_episodes):
        picks = [0, 7, len(frames.episode_items(episode)) - 1]
        batch = collate([frames[frames.episode_items(episode)[t]] for t in picks])
        raw = sample_a.read_episode(episode, ["observation.state"])["observation.state"][picks]
        rgb = {c: sample_a.read_video(episode, f"observation.images.{c}")[picks] for c in processor.cameras}
        direct = processor.observation(rgb, raw, [sample_a.task(episode)] * len(picks))
        for name in ("images", "image_masks", "tokens", "token_masks", "state"):
            assert torch.equal(getattr(direct, name), getattr(batch.observation, name)), name
        # each frame's prompt carries its own state
        assert batch.prompts[0] != batch.prompts[-1] and batch.prompts[0].startswith("Task: ")
        assert batch.prompts[0] == pi05_prompt(sample_a.task(episode), processor.state_norm.normalize(raw)[0, :8])
