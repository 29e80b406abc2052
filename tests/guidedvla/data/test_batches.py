"""Training samples: what the model sees at frame t, its action chunk and its guidance targets."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from guidedvla.data.batches import Collate, FrameDataset, split_episodes
from guidedvla.errors import UserError
from guidedvla.observation import GuidanceTargets, Observation
from guidedvla.tokenizer import WordTokenizer
from tests.fixture_paths import lerobot_v3_fixture

FIXTURES = lerobot_v3_fixture()
SAMPLE = FIXTURES / "sample_a"
EXPECTED = json.loads((FIXTURES / "sample_a.expected.json").read_text())
CAMERAS = ("observation.images.front", "observation.images.wrist", "observation.images.extra")


@pytest.fixture(scope="module")
def frames() -> FrameDataset:
    return FrameDataset(SAMPLE, cameras=CAMERAS, image_size=112, patch_size=14, horizon=10, num_skills=13)


def test_items_index_every_frame_of_every_episode(frames):
    assert len(frames) == 56
    assert frames.locate(0) == (0, 0) and frames.locate(24) == (0, 24) and frames.locate(25) == (1, 0)
    with pytest.raises(IndexError):
        frames.locate(56)


def test_missing_camera_is_filled_and_masked(frames):
    item = frames[0]
    assert item["images"].shape == (3, 3, 112, 112) and item["image_masks"].tolist() == [True, True, False]
    assert (item["images"][2] == -1).all() and item["images"].min() >= -1 and item["images"].max() <= 1
    # the resized front image keeps the decoded colour (lerobot's mean of frame 0, within codec tolerance)
    mean_rgb = (item["images"][0].mean((1, 2)) + 1) * 127.5
    expected = EXPECTED["frame_checks"][0]["cameras"]["observation.images.front"]["lerobot_mean_rgb_0_255"]
    np.testing.assert_allclose(mean_rgb.numpy(), expected, atol=1.0)


def test_state_and_actions_are_normalised_with_stored_stats_and_padded(frames):
    stats = EXPECTED["stats_json_small_features"]
    item = frames[3]
    state = np.float32(EXPECTED["episodes"][0]["observation.state"][3])
    std = np.maximum(np.float32(stats["observation.state"]["std"]), 1e-2)
    np.testing.assert_allclose(
        item["state"][:8], (state - np.float32(stats["observation.state"]["mean"])) / std, rtol=1e-5
    )
    assert item["state"].shape == (32,) and not item["state"][8:].any()
    action = np.float32(EXPECTED["episodes"][0]["action"][3:13])
    np.testing.assert_allclose(frames.action_norm.unnormalize(item["actions"].numpy()), action, atol=1e-6)


def test_action_chunk_past_the_end_repeats_the_last_action_and_is_marked_pad(frames):
    item = frames[24]  # last frame of episode 0
    assert item["action_is_pad"].tolist() == [False] + [True] * 9
    assert (item["actions"] == item["actions"][0]).all()
    np.testing.assert_allclose(
        frames.action_norm.unnormalize(item["actions"][0].numpy()),
        EXPECTED["episodes"][0]["action"][24],
        atol=1e-6,
    )


def test_object_targets_come_from_the_mask_in_patch_raster_order(frames):
    # frame 0 of episode 0: a 24x24 square at (y=36, x=0) of 96 px; at 112/14 a patch spans 12 source px
    item = frames[0]
    assert item["object_valid"].tolist() == [True, False, False]  # wrist and extra have no mask
    assert torch.nonzero(item["object_maps"][0]).squeeze(-1).tolist() == [24, 25, 32, 33]
    assert item["object_soft"][0].sum() == pytest.approx(4.0)
    assert not item["object_maps"][1:].any()


def test_soft_skill_label_over_the_chunk(frames):
    ids = EXPECTED["episodes"][0]["observation.skill_id"]  # nine 0s, eight 1s, eight 2s
    item = frames[5]
    expected = np.bincount(ids[5:15], minlength=13) / 10
    np.testing.assert_allclose(item["skill_soft"], expected)
    np.testing.assert_allclose(frames[20]["skill_soft"][2], 1.0)  # only steps 20..24 exist


def test_depth_is_metres_of_the_primary_camera(frames):
    depth = frames[0]["depth"]
    assert depth.shape == (96, 96) and frames[0]["depth_valid"]
    assert depth[0, 0].item() == pytest.approx(1.5) and depth[36, 0].item() == pytest.approx(0.8)


def test_collate_returns_the_model_dataclasses(frames):
    tokenizer = WordTokenizer.from_texts(frames.source.tasks)
    loader = torch.utils.data.DataLoader(
        frames,
        batch_size=4,
        sampler=range(4),  # the first frames of episode 0
        collate_fn=Collate(tokenizer, 16),
    )
    batch = next(iter(loader))
    assert isinstance(batch.observation, Observation) and isinstance(batch.targets, GuidanceTargets)
    assert batch.observation.images.shape == (4, 3, 3, 112, 112) and batch.observation.tokens.shape == (4, 16)
    assert batch.observation.token_masks[:, 0].all() and batch.observation.state.shape == (4, 32)
    assert batch.actions.shape == (4, 10, 32) and batch.action_is_pad.shape == (4, 10)
    assert batch.targets.object_maps.shape == (4, 3, 64) and batch.targets.skill_soft.shape == (4, 13)
    assert batch.depth.shape == (4, 96, 96) and len(batch.prompts) == 4
    assert batch.episode_index.tolist() == [0] * 4 and batch.frame_index.tolist() == [0, 1, 2, 3]


def test_split_by_episode_is_seeded_disjoint_and_93_to_7():
    train, val = split_episodes(100, seed=1)
    assert len(val) == 7 and sorted(train + val) == list(range(100))
    assert split_episodes(100, seed=1) == (train, val) and split_episodes(100, seed=2) != (train, val)
    assert split_episodes(2) == ([0], [1]) or split_episodes(2) == ([1], [0])


def test_episode_subset_and_bad_requests(tmp_path):
    subset = FrameDataset(SAMPLE, cameras=CAMERAS, horizon=4, episodes=[1])
    assert len(subset) == 31 and subset[0]["episode_index"] == 1
    with pytest.raises(UserError, match="episode_index=5 is out of range"):
        FrameDataset(SAMPLE, episodes=[5])
    with pytest.raises(UserError, match="none of the cameras"):
        FrameDataset(SAMPLE, cameras=["observation.images.top"])
    with pytest.raises(UserError, match="meta/info.json does not exist"):
        FrameDataset(tmp_path)


def test_depth_can_be_left_out_of_memory(frames):
    assert frames[0]["depth_valid"] and frames[0]["depth"].ndim == 2 and frames[0]["depth"].numel() > 0
    lean = FrameDataset(SAMPLE, cameras=CAMERAS, horizon=10, num_skills=13, depth=False)
    item = lean[0]
    assert not item["depth_valid"] and lean.episode_arrays(0).depth is None
    assert torch.equal(item["images"], frames[0]["images"])
    assert torch.equal(item["actions"], frames[0]["actions"])
    batch = Collate(WordTokenizer.from_texts(lean.source.tasks), 16)([lean[0], lean[1]])
    assert batch.depth is None


def test_dataloader_workers_decode_after_the_parent_has_decoded(frames):
    # a thread pool left by decoding in the parent once deadlocked forked workers
    frames[0]
    fresh = FrameDataset(SAMPLE, cameras=CAMERAS, horizon=10, num_skills=13)
    fresh[0]
    loader = torch.utils.data.DataLoader(
        fresh,
        batch_size=8,
        collate_fn=Collate(WordTokenizer.from_texts(fresh.source.tasks), 16),
        num_workers=1,
        multiprocessing_context="fork",
        timeout=30,
    )
    assert sum(len(batch.prompts) for batch in loader) == 56


def test_dataset_without_masks_or_skill_labels_is_refused_clearly(tmp_path):
    root = tmp_path / "bare"
    shutil.copytree(SAMPLE, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    del info["features"]["observation.skill_id"], info["features"]["observation.object_mask.front"]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(UserError, match="has no object masks"):
        FrameDataset(root, cameras=CAMERAS)
    with pytest.raises(UserError, match="has no 'observation.skill_id' column"):
        FrameDataset(root, cameras=CAMERAS, num_skills=13, object_targets=False)
    assert FrameDataset(root, cameras=CAMERAS, horizon=4, object_targets=False)[0]["object_valid"].sum() == 0


def test_a_processor_that_pads_fixes_how_frames_and_patch_targets_are_resized():
    """openpi pads frames to square (`Processor.openpi`); FrameDataset follows the processor it reads through,
    whatever its own `pad` argument says."""
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import Processor

    stats = LeRobotV3Dataset(SAMPLE).stats
    tokenizer = WordTokenizer.from_texts(["reach"])
    for pad in (True, False):
        processor = Processor.from_stats(stats, tokenizer, cameras=("front",), pad_images=pad)
        frames = FrameDataset(SAMPLE, processor=processor, image_size=112, horizon=10, pad=not pad)
        assert frames.pad is pad


def test_a_delta_processors_action_targets_are_the_chunk_minus_the_state_at_t_then_normalised():
    """openpi DeltaActions on the whole chunk with the frame's own state, then Normalize; past the episode end
    the last action repeats (minus the same state) and is marked pad."""
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import Processor

    stats = LeRobotV3Dataset(SAMPLE).stats
    processor = Processor.from_stats(stats, WordTokenizer.from_texts(["reach"]), delta_action_dims=3)
    frames = FrameDataset(SAMPLE, processor=processor, image_size=112, horizon=10, object_targets=False)
    state = np.float32(EXPECTED["episodes"][0]["observation.state"])
    action = np.float32(EXPECTED["episodes"][0]["action"])
    mean = np.float32(stats["action"]["mean"])
    std = np.maximum(np.float32(stats["action"]["std"]), np.float32(1e-2))
    for t in (3, 20):
        chunk = action[np.minimum(np.arange(t, t + 10), 24)].copy()
        chunk[:, :3] -= state[t, :3]  # x, y, z relative to the state at t; the gripper stays absolute
        item = frames[t]
        np.testing.assert_allclose(item["actions"][:, :4].numpy(), (chunk - mean) / std, rtol=1e-6, atol=1e-6)
        assert item["actions"].shape == (10, 32) and not item["actions"][:, 4:].any()
    assert frames[20]["action_is_pad"].tolist() == [False] * 5 + [True] * 5
    assert (frames[20]["actions"][4:] == frames[20]["actions"][4]).all()
    # the absolute targets of the same frames differ: the deltas are not a relabelling of them
    absolute = FrameDataset(SAMPLE, cameras=CAMERAS, image_size=112, horizon=10, object_targets=False)[3]
    assert not torch.allclose(absolute["actions"][:, :3], frames[3]["actions"][:, :3])


def test_items_without_a_pi05_processor_prompt_the_task_and_a_batch_mixing_prompt_kinds_is_refused(frames):
    from guidedvla.config import PRESETS
    from guidedvla.processor import processor_for

    item = frames[0]
    assert item["prompt"] == item["task"] == frames.source.task(0) and item["state_in_prompt"] is False
    pi05 = processor_for(PRESETS["tiny05"], {}, frames.source)
    pi05_frames = FrameDataset.for_model(SAMPLE, PRESETS["tiny05"], processor=pi05, depth=False)
    other = pi05_frames[0]
    assert other["state_in_prompt"] is True and other["task"] == item["task"]
    assert other["prompt"].startswith(f"Task: {item['task']}, State: ") and other["prompt"].endswith(";\nAction: ")
    with pytest.raises(ValueError, match="mixes pi0 tasks and pi0.5 prompts"):
        Collate(pi05.tokenizer, 48)([item, other])


def test_a_pi05_model_reads_frames_only_through_its_processor():
    from guidedvla.config import preset

    with pytest.raises(ValueError, match="through its processor"):
        FrameDataset.for_model(SAMPLE, preset("tiny05"))
