"""The one processor (guidedvla.processor): training, eval, the probes and the workbench feed the model the same
observation for the same frame, with the checkpoint's own tokenizer and training statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from guidedvla.data.batches import Collate, FrameDataset
from guidedvla.data.lerobot import LeRobotV3Dataset
from guidedvla.errors import UserError
from guidedvla.processor import Processor, build_tokenizer, processor_for
from guidedvla.tokenizer import WordTokenizer
from tests.e2e.builders import INSTRUCTIONS, SIZE, synthetic_dataset
from tests.helpers import MINI


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> LeRobotV3Dataset:
    return LeRobotV3Dataset(synthetic_dataset(tmp_path_factory.mktemp("proc") / "data", episodes=1, length=5))


def training_stats() -> dict:
    return {
        "observation.state": {"mean": np.full(4, 0.25), "std": np.full(4, 3.0)},
        "action": {"mean": np.full(4, -1.0), "std": np.full(4, 0.5)},
    }


def test_raw_frames_and_the_dataset_pipeline_give_the_same_observation(dataset):
    processor = Processor.from_stats(
        training_stats(), WordTokenizer.from_texts(list(INSTRUCTIONS)), num_views=3, image_size=SIZE
    )
    frames = FrameDataset.for_model(dataset.root, MINI, processor=processor)
    batch = Collate(processor.tokenizer, processor.max_token_len)([frames[t] for t in range(5)])
    columns = dataset.read_episode(0, ["observation.state"])
    rgb = {c: dataset.read_video(0, f"observation.images.{c}") for c in processor.cameras}
    direct = processor.observation(rgb, columns["observation.state"], [dataset.task(0)] * 5)
    for name in ("images", "image_masks", "tokens", "token_masks", "state"):
        assert torch.equal(getattr(direct, name), getattr(batch.observation, name)), name
    assert direct.image_masks[:, 2].eq(False).all() and direct.images[:, 2].eq(-1).all()  # the empty pi0 slot
    # normalised with the training statistics, not the dataset's own
    np.testing.assert_allclose(direct.state[:, :4].numpy(), (columns["observation.state"] - 0.25) / 3.0, rtol=1e-6)


def test_a_processor_survives_the_checkpoint_round_trip():
    processor = Processor.from_stats(
        training_stats(), WordTokenizer.from_texts(["pick the red puck"]), cameras=("front",), image_size=112
    )
    again = Processor.from_json(processor.to_json())
    assert again.cameras == ("front",) and again.image_size == 112
    assert again.tokenizer.vocab == processor.tokenizer.vocab
    chunk = torch.zeros(1, 3, 32)
    np.testing.assert_array_equal(again.env_action(chunk), np.full((1, 3, 4), -1.0, np.float32))


def test_a_checkpoint_without_a_processor_reads_the_dataset_with_its_own_stats_and_tasks(dataset):
    processor = processor_for(MINI, {}, dataset)
    assert processor.cameras == ("front", "wrist") and processor.image_size == MINI.vision.image_size
    assert processor.tokenizer.encode(INSTRUCTIONS[0]).count(1) == 0  # no unknown word: built over its tasks
    np.testing.assert_allclose(processor.state_norm.mean, dataset.stats["observation.state"]["mean"])


def test_a_checkpoint_reading_a_camera_the_dataset_lacks_is_refused_in_one_sentence(dataset):
    trained = Processor.from_stats(training_stats(), WordTokenizer.from_texts(["x"]), cameras=("front", "top"))
    with pytest.raises(UserError, match=r"lacks \['top'\]"):
        processor_for(MINI, {"processor": trained.to_json()}, dataset)


def test_a_tokenizer_over_no_tasks_or_too_many_words_is_refused():
    with pytest.raises(UserError, match="no task instructions"):
        build_tokenizer([], 512, "dataset demo")
    with pytest.raises(UserError, match="vocabulary of"):
        build_tokenizer([" ".join(f"w{i}" for i in range(600))], 512, "dataset big")


def test_a_saved_processor_is_fitted_to_the_model_it_feeds():
    """A processor saved without an image size (as training once wrote them) feeds a 224 px model 224 px images
    from the suite's 112 px frames, in the model's slots; a processor with more cameras than slots is refused."""
    import dataclasses

    from guidedvla.config import preset
    from guidedvla.processor import saved_processor

    cfg = preset("small")  # 224 px, 3 slots
    saved = Processor.from_stats(training_stats(), WordTokenizer.from_texts(["open the drawer"]))
    processor = saved_processor(cfg, {"processor": saved.to_json()}, "ckpt.safetensors")
    assert (processor.image_size, processor.num_views, processor.max_token_len) == (224, 3, cfg.max_token_len)

    class Frame:
        rgb = {"front": np.zeros((112, 112, 3), np.uint8), "wrist": np.zeros((112, 112, 3), np.uint8)}
        state = np.zeros(4, np.float32)

    obs = processor.env_observation([Frame()], ["open the drawer"])
    assert obs.images.shape == (1, 3, 3, 224, 224) and obs.tokens.shape == (1, cfg.max_token_len)
    with pytest.raises(UserError, match="2 cameras to a model with 1 camera slots"):
        saved_processor(dataclasses.replace(cfg, num_cameras=1), {"processor": saved.to_json()}, "ckpt")
    with pytest.raises(UserError, match="carries no 'processor' entry"):
        saved_processor(cfg, {}, "ckpt")
