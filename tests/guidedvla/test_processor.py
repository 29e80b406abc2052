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
from tests.helpers import LIBERO_ACTIONS, LIBERO_STATE, MINI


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


def test_a_tokenizer_over_no_tasks_or_too_many_words_is_refused_as_check_vocab_refuses_any_tokenizer():
    with pytest.raises(UserError, match="no task instructions"):
        build_tokenizer([], 512, "dataset demo")
    with pytest.raises(
        UserError,
        match=r"^the word tokenizer over dataset big's tasks has a vocabulary of 604 tokens but the model embeds "
        r"only 512; use a model with a larger vocab_size$",
    ):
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


# --- official (openpi) checkpoints: LIBERO transforms, imported processors --------------------------------


@pytest.fixture(scope="module")
def openpi_processor(tmp_path_factory) -> Processor:
    from guidedvla.openpi_assets import read_norm_stats
    from guidedvla.tokenizer import SentencePieceTokenizer
    from tests.helpers import sentencepiece_model, write_openpi_norm_stats

    folder = tmp_path_factory.mktemp("official")
    write_openpi_norm_stats(folder, "ybwowen/libero", LIBERO_STATE, LIBERO_ACTIONS)
    state_norm, action_norm = read_norm_stats(folder)
    return Processor.openpi(SentencePieceTokenizer(sentencepiece_model()), state_norm, action_norm)


def openpi_outputs(chunk: np.ndarray, state: np.ndarray) -> np.ndarray:
    """openpi's pi0 LIBERO path written out from its transforms: the normalised, padded state the policy hands
    back with the actions, Unnormalize of both (stats padded with mean 0, std 1), AbsoluteActions with
    make_bool_mask(6, -1), LiberoOutputs' first 7 dims."""
    s_mean, s_std = np.array(LIBERO_STATE[0]), np.array(LIBERO_STATE[1])
    a_mean, a_std = np.array(LIBERO_ACTIONS[0]), np.array(LIBERO_ACTIONS[1])
    pad = lambda v, fill: np.concatenate([v, np.full(32 - v.size, fill)])  # noqa: E731
    state_in = np.concatenate([(state - s_mean) / (s_std + 1e-6), np.zeros((len(state), 24))], -1)
    state_out = state_in * (pad(s_std, 1.0) + 1e-6) + pad(s_mean, 0.0)
    actions = chunk.astype(np.float32) * (pad(a_std, 1.0) + 1e-6) + pad(a_mean, 0.0)
    mask = np.array([True] * 6 + [False])
    actions[..., :7] += np.where(mask, state_out[..., :7], 0)[:, None, :]
    return actions[..., :7]


def test_an_openpi_processor_returns_absolute_actions_as_openpi_unnormalize_absolute_and_libero_outputs(
    openpi_processor,
):
    rng = np.random.default_rng(0)
    chunk = rng.normal(size=(2, 5, 32)).astype(np.float32)
    state = rng.normal(size=(2, 8))
    out = openpi_processor.env_action(torch.from_numpy(chunk), state)
    assert out.shape == (2, 5, 7) and out.dtype == np.float32
    np.testing.assert_array_equal(out, openpi_outputs(chunk, state).astype(np.float32))
    # the gripper (dim 6) is absolute: it does not move with the state
    moved = openpi_processor.env_action(torch.from_numpy(chunk), state + 1.0)
    np.testing.assert_allclose(moved[..., :6] - out[..., :6], 1.0, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(moved[..., 6], out[..., 6])


def test_model_actions_are_openpis_delta_actions_then_normalize_and_invert_env_action(openpi_processor):
    rng = np.random.default_rng(1)
    actions = rng.normal(size=(2, 5, 7)).astype(np.float32)
    state = rng.normal(size=(2, 8)).astype(np.float32)
    targets = openpi_processor.model_actions(actions, state)
    deltas = actions.copy()
    deltas[..., :6] -= state[:, None, :6]  # DeltaActions, in place in the data's float32
    a_mean, a_std = np.array(LIBERO_ACTIONS[0]), np.array(LIBERO_ACTIONS[1])
    np.testing.assert_array_equal(targets[..., :7], ((deltas - a_mean) / (a_std + 1e-6)).astype(np.float32))
    assert targets.shape == (2, 5, 32) and not targets[..., 7:].any()
    again = openpi_processor.env_action(torch.from_numpy(targets), state)
    np.testing.assert_allclose(again, actions, rtol=0, atol=1e-5)


def test_env_action_of_a_delta_processor_without_the_state_is_refused_in_one_sentence(openpi_processor):
    with pytest.raises(UserError, match="first 6 action dims as deltas to the state; pass the state"):
        openpi_processor.env_action(torch.zeros(1, 5, 32))
    with pytest.raises(UserError, match="the state has 4 dims; this checkpoint adds the first 6"):
        openpi_processor.env_action(torch.zeros(1, 5, 32), np.zeros((1, 4)))


def test_an_openpi_processor_survives_the_checkpoint_round_trip_exactly(openpi_processor):
    again = Processor.from_json(openpi_processor.to_json())
    assert (again.delta_action_dims, again.action_out_dims, again.pad_images) == (6, 7, True)
    assert (again.max_token_len, again.image_size, again.cameras, again.max_cameras) == (48, 224, (), 2)
    saved = (openpi_processor.state_norm, openpi_processor.action_norm)
    for a, b in zip((again.state_norm, again.action_norm), saved, strict=True):
        assert a.mean.dtype == np.float64 and a.eps == 1e-6
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.std, b.std)
    assert again.tokenizer.encode("put the milk") == openpi_processor.tokenizer.encode("put the milk")
    chunk, state = torch.randn(1, 5, 32), np.ones((1, 8))
    np.testing.assert_array_equal(again.env_action(chunk, state), openpi_processor.env_action(chunk, state))


def test_a_processor_saved_before_the_openpi_fields_loads_as_it_did():
    """The JSON `Processor.to_json` wrote before delta actions, output dims, padded resize and eps existed."""
    import json

    old = {
        "tokenizer": json.loads(WordTokenizer.from_texts(["pick the red puck"]).to_json()),
        "state": {"mean": [0.25] * 4, "std": [3.0] * 4},
        "action": {"mean": [-1.0] * 4, "std": [0.5] * 4},
        "cameras": ["front", "wrist"],
        "num_views": 3,
        "max_token_len": 16,
        "image_size": 112,
    }
    processor = Processor.from_json(json.dumps(old))
    assert (processor.delta_action_dims, processor.action_out_dims, processor.pad_images) == (0, None, False)
    assert processor.max_cameras is None  # every view slot, as before
    assert processor.action_norm.mean.dtype == np.float32 and processor.action_norm.eps == 0.0
    chunk = torch.ones(1, 3, 32)
    np.testing.assert_array_equal(processor.env_action(chunk), np.full((1, 3, 4), -0.5, np.float32))


def test_an_imported_processor_without_cameras_takes_the_datasets_and_refuses_frames_before(
    openpi_processor, dataset
):
    frames = {"front": np.zeros((1, SIZE, SIZE, 3), np.uint8)}
    with pytest.raises(UserError, match="names no cameras .* processor_for"):
        openpi_processor.observation(frames, np.zeros((1, 8)), ["push the red block"])
    processor = processor_for(MINI, {"processor": openpi_processor.to_json()}, dataset)
    assert processor.cameras == ("front", "wrist")
    columns = dataset.read_episode(0, ["observation.state"])
    rgb = {c: dataset.read_video(0, f"observation.images.{c}") for c in processor.cameras}
    obs = processor.observation(rgb, columns["observation.state"], [dataset.task(0)] * 5)
    assert obs.images.shape == (5, 3, 3, MINI.vision.image_size, MINI.vision.image_size)
    assert obs.tokens[:, 0].eq(2).all()  # SentencePiece bos: the checkpoint's tokenizer, not a word one


def test_a_checkpoint_whose_tokenizer_outgrows_the_models_embedding_is_refused_naming_both(openpi_processor):
    import dataclasses

    from guidedvla.processor import saved_processor

    size = openpi_processor.tokenizer.vocab_size
    with pytest.raises(UserError, match=rf"vocabulary of {size} tokens but the model embeds only 16"):
        saved_processor(
            dataclasses.replace(MINI, vocab_size=16), {"processor": openpi_processor.to_json()}, "ckpt"
        )


def test_pad_images_resizes_as_openpi_resize_with_pad_black_bars_and_all(openpi_processor):
    """openpi image_tools.resize_with_pad to 56 px: ratio max(w/56, h/56), the resized size int(h / ratio) x
    int(w / ratio), pasted at int((56 - size) / 2): a 32x64 frame is 28x56 between 14 black rows on each side,
    a 60x20 one 56x18 between 19 black columns on each side."""
    import dataclasses

    processor = dataclasses.replace(openpi_processor, cameras=("front",), image_size=56)
    wide = np.full((1, 32, 64, 3), 255, np.uint8)
    images, _ = processor.images({"front": wide})
    rows = images[0, 0]  # [3, 56, 56] in [-1, 1]
    assert rows[:, :14].eq(-1).all() and rows[:, 14:42].eq(1).all() and rows[:, 42:].eq(-1).all()
    tall = np.full((1, 60, 20, 3), 255, np.uint8)
    images, _ = processor.images({"front": tall})
    cols = images[0, 0]
    assert cols[:, :, :19].eq(-1).all() and cols[:, :, 19:37].eq(1).all() and cols[:, :, 37:].eq(-1).all()
    stretched, _ = dataclasses.replace(processor, pad_images=False).images({"front": wide})
    assert stretched[0, 0].eq(1).all()


def three_camera_dataset(root) -> LeRobotV3Dataset:
    """A LIBERO-layout dataset with a third camera (`extra`), written by the project's writer."""
    from guidedvla.data.lerobot import LeRobotV3Writer
    from tests.e2e.builders import LIBERO_INSTRUCTIONS, libero_features, synthetic_episode

    features = {
        k: v
        for k, v in libero_features(SIZE).items()
        if k.startswith("observation.images.") or k in ("observation.state", "action")
    }
    features["observation.images.extra"] = features["observation.images.front"]
    episode = synthetic_episode(0, 3, libero=True)
    frames = {k: episode[k] for k in features if k in episode}
    frames["observation.images.extra"] = episode["observation.images.front"][:, ::-1].copy()
    with LeRobotV3Writer.open_or_create(root, fps=20, features=features) as writer:
        writer.add_episode(frames, task=LIBERO_INSTRUCTIONS[0])
    return LeRobotV3Dataset(root)


def test_an_imported_processor_feeds_base_and_wrist_of_a_three_camera_dataset_and_masks_the_third_slot(
    openpi_processor, tmp_path
):
    """openpi's LiberoInputs for pi0: base and left wrist images, the right wrist zeros with mask False."""
    data = three_camera_dataset(tmp_path / "three")
    assert [k.rsplit(".", 1)[1] for k in data.camera_keys] == ["front", "wrist", "extra"]
    processor = processor_for(MINI, {"processor": openpi_processor.to_json()}, data)
    assert processor.cameras == ("front", "wrist") and processor.num_views == 3
    rgb = {c: data.read_video(0, f"observation.images.{c}") for c in ("front", "wrist", "extra")}
    obs = processor.observation(rgb, data.read_episode(0, ["observation.state"])["observation.state"], ["x"] * 3)
    assert obs.image_masks[:, :2].all() and not obs.image_masks[:, 2].any()
    assert obs.images[:, 2].eq(-1).all()  # openpi's zeros image, in the model's [-1, 1]


def test_a_processor_built_for_an_imported_checkpoint_pads_as_openpi_and_lerobot_resize():
    """No saved processor (an openpi / lerobot import): frames are resized with openpi's resize_with_pad, so a
    non-square camera keeps its aspect as the checkpoint's own preprocessing would."""
    from guidedvla.config import preset
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import processor_for
    from tests.fixture_paths import lerobot_v3_fixture

    dataset = LeRobotV3Dataset(lerobot_v3_fixture() / "sample_a")
    for name in ("tiny", "tiny05"):
        assert processor_for(preset(name), {}, dataset).pad_images
