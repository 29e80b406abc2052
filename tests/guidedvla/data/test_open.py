"""`guidedvla.data.open_dataset`: v3.0 and v2.1 datasets under canonical names, camera mapping, patch maps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from guidedvla.data import annotate, open_dataset
from guidedvla.data.open import parse_cameras
from guidedvla.errors import UserError
from sessions.keys import dataset_id
from tests.fixture_paths import FIXTURES

V21 = FIXTURES / "lerobot_v21_libero" / "sample_a"
EXPECTED = FIXTURES / "lerobot_v21_libero" / "sample_a.expected.json"


# --- patch maps onto the model's grid --------------------------------------------------------------------------


def test_patch_map_on_the_models_own_grid_comes_back_unchanged():
    maps = (np.random.default_rng(0).random((3, 16, 16)) > 0.7).astype(np.float32)
    coverage = annotate.patch_map_coverage(maps, 224, 224, 224, 14)
    np.testing.assert_array_equal(coverage, maps.reshape(3, 256))


@pytest.mark.parametrize(("height", "width", "pad"), [(64, 64, False), (64, 96, True), (64, 96, False)])
def test_patch_map_resamples_as_its_pixel_mask_does(height, width, pad):
    """A binary patch map and the pixel mask it stands for (each cell painted over its pixels) give the same
    coverage on a coarser model grid, stretched or padded: the patch-map path is the pixel path's area rule."""
    rng = np.random.default_rng(1)
    maps = (rng.random((2, 16, 16)) > 0.6).astype(np.float32)
    pixels = np.kron(maps, np.ones((height // 16, width // 16), np.float32))
    direct = annotate.patch_map_coverage(maps, height, width, 56, 14, pad)
    via_pixels = annotate.patch_coverage(pixels, 56, 14, pad)
    np.testing.assert_allclose(direct, via_pixels, atol=1e-6)
    assert direct.max() > 0  # the maps were not empty


def test_patch_map_onto_a_coarser_grid_is_the_mean_of_its_cells():
    maps = np.random.default_rng(2).random((1, 16, 16)).astype(np.float32)
    coverage = annotate.patch_map_coverage(maps, 224, 224, 56, 14)  # 4 x 4 model patches, 4 x 4 cells each
    expected = maps.reshape(1, 4, 4, 4, 4).mean((2, 4)).reshape(1, 16)
    np.testing.assert_allclose(coverage, expected, rtol=1e-6)


# --- the v2.1 fixture under canonical names --------------------------------------------------------------------


def test_v21_fixture_opens_under_canonical_names():
    dataset = open_dataset(V21)
    assert dataset.version == "v2.1"
    assert dataset.camera_map == {"observation.images.front": "image", "observation.images.wrist": "wrist_image"}
    assert dataset.source_key("observation.state") == "state"
    assert dataset.source_key("action") == "actions"
    assert dataset.source_key("observation.object_mask.front") == "agentview_attention_object_mask"
    assert dataset.source_key("observation.object_mask.wrist") == "wrist_attention_object_mask"
    assert dataset.patch_grids == {
        "observation.object_mask.front": (16, 16),
        "observation.object_mask.wrist": (16, 16),
    }
    assert "front <- image" in dataset.describe_cameras() and "inferred" in dataset.describe_cameras()
    expected = json.loads(EXPECTED.read_text())
    first = expected["episodes"][0]
    columns = dataset.read_episode(0, ["observation.state", "action", "observation.object_mask.front"])
    assert columns["observation.state"].shape == (first["length"], 8)
    assert columns["action"].shape == (first["length"], 7)
    assert dataset.stats["observation.state"]["mean"].shape == (8,)
    assert dataset.read_video(0, "observation.images.front").shape == (first["length"], 64, 64, 3)
    # the mask drawn at the camera's resolution: each labelled 4 x 4-pixel patch painted over its pixels
    pixels = dataset.mask_pixels(0, "observation.images.front")
    assert pixels.shape == (first["length"], 64, 64)
    np.testing.assert_array_equal(pixels[:, ::4, ::4], columns["observation.object_mask.front"] >= 0.5)


def test_explicit_camera_mapping_reads_only_the_named_cameras_in_order():
    dataset = open_dataset(V21, "front=wrist_image")
    assert dataset.camera_keys == ["observation.images.front"]
    assert not dataset.inferred and "from --cameras" in dataset.describe_cameras()
    np.testing.assert_array_equal(
        dataset.read_video(1, "observation.images.front"), dataset.raw.read_video(1, "wrist_image")
    )
    # the wrist patch map follows its camera into the front slot
    assert dataset.source_key("observation.object_mask.front") == "wrist_attention_object_mask"
    reopened = open_dataset(dataset, cache_episodes=1)
    assert reopened.camera_map == dataset.camera_map and reopened is not dataset


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("front", "SLOT=DATASET_CAMERA_KEY"),
        ("front=image,front=wrist_image", "names 'front' twice"),
        ("observation.images.front=image", "SLOT=DATASET_CAMERA_KEY"),
        ("front=", "SLOT=DATASET_CAMERA_KEY"),
    ],
)
def test_camera_mapping_in_bad_form_is_one_sentence(text, match):
    with pytest.raises(UserError, match=match):
        parse_cameras(text)


def test_camera_mapping_naming_an_absent_camera_lists_the_datasets_cameras():
    with pytest.raises(UserError, match=r"'top', which is not a camera of .*\['image', 'wrist_image'\]"):
        open_dataset(V21, "front=top")


def test_unknown_codebase_version_is_one_sentence(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v1.6"}))
    with pytest.raises(UserError, match="codebase_version 'v1.6'; this reader opens LeRobot v3.0, v2.1"):
        open_dataset(tmp_path)


def test_session_identity_of_a_v21_dataset_follows_its_metadata(tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(V21, copy)
    before = dataset_id(copy)
    assert before == dataset_id(V21)
    episodes = copy / "meta" / "episodes.jsonl"
    episodes.write_text(episodes.read_text().replace('"length": 9', '"length": 8'))
    assert dataset_id(copy) != before


@pytest.mark.parametrize(
    ("keys", "expected"),
    [
        # a camera named as a slot keeps it, the alias keeps its own name: none is dropped
        (["observation.images.image", "observation.images.front"], ["image", "front"]),
        (["wrist_image", "wrist"], ["wrist_image", "wrist"]),
        # lerobot's LIBERO: image2 is the wrist camera
        (["observation.images.image", "observation.images.image2"], ["front", "wrist"]),
        (["cam_high", "cam_left_wrist", "cam_right_wrist"], ["front", "wrist", "extra"]),
    ],
)
def test_inferred_camera_slots_keep_every_camera(tmp_path, keys, expected):
    from guidedvla.data.open import Dataset

    dataset = Dataset.__new__(Dataset)
    dataset.raw = type("Raw", (), {"camera_keys": keys, "root": tmp_path})()
    mapping = dataset._map_cameras(None)
    assert sorted(mapping.values()) == sorted(keys)
    assert [c.removeprefix("observation.images.") for c in mapping] == expected


def test_a_patch_map_follows_the_camera_mapped_into_its_slot_under_an_unknown_name(tmp_path):
    import shutil

    root = tmp_path / "renamed"
    shutil.copytree(V21, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"] = {("cam1" if k == "image" else k): v for k, v in info["features"].items()}
    (root / "meta" / "info.json").write_text(json.dumps(info))  # the mapping reads metadata only
    dataset = open_dataset(root, "front=cam1,wrist=wrist_image")
    assert dataset.source_key("observation.object_mask.front") == "agentview_attention_object_mask"
    assert dataset.source_key("observation.object_mask.wrist") == "wrist_attention_object_mask"
    # inferred, cam1 keeps its own name and the agentview map has no camera to go with: left under its name
    assert "observation.object_mask.front" not in open_dataset(root).features
