"""probes/: extraction, object grounding, skill probes and head-group separation, with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from guidedvla.capture import Capture
from guidedvla.data.lerobot import LeRobotV3Writer
from guidedvla.errors import UserError
from guidedvla.losses import object_key_mask, object_mass, skill_kl_loss
from probes import extract as extract_mod
from probes.embed import decoupling, separation
from probes.extract import ExtractSpec, StepRecord, extract, extract_episode, open_frames
from probes.grounding import grounding
from probes.skill import linear_kl_probe, logistic_probe, probe_objective, skill_probes
from sessions import Session
from tests.helpers import guided, perturb_weights

CAMERAS = ("front", "wrist")
SIZE = 56  # tests.helpers.MINI: 56 px at patch 14 -> 4x4 patches per view


def dataset_features(masks: bool = True, skills: bool = True) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for cam in CAMERAS:
        out[f"observation.images.{cam}"] = {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": None}
    out["observation.depth"] = {"dtype": "float32", "shape": [SIZE, SIZE], "names": ["height", "width"]}
    if masks:
        for cam in CAMERAS:
            out[f"observation.object_mask.{cam}"] = {"dtype": "uint8", "shape": [SIZE, SIZE], "names": None}
    out["observation.state"] = {"dtype": "float32", "shape": [4], "names": None}
    out["action"] = {"dtype": "float32", "shape": [4], "names": None}
    if skills:
        out["observation.skill_id"] = {"dtype": "int64", "shape": [1], "names": None}
    return out


def write_dataset(
    root: Path, episodes: int = 3, length: int = 8, masks: bool = True, skills: bool = True
) -> Path:
    """A tiny annotated LeRobot v3 dataset written with the real writer (parquet + mp4): a bright square moves
    over a dark front view and its pixels are the object mask; the wrist view's mask is empty (unlabelled);
    skill ids run through 1, 2, 3 in consecutive segments (K = 4 with the null class 0)."""
    with LeRobotV3Writer.open_or_create(root, fps=10, features=dataset_features(masks, skills)) as writer:
        for e in range(episodes):
            rng = np.random.default_rng(e)
            rgb = (rng.random((length, SIZE, SIZE, 3)) * 60).astype(np.uint8)
            mask = np.zeros((length, SIZE, SIZE), dtype=np.uint8)
            for t in range(length):
                y, x = 14 * (t % 3), 14 * ((t + e) % 4)
                rgb[t, y : y + 14, x : x + 14] = 230
                mask[t, y : y + 14, x : x + 14] = 1
            frames = {
                "observation.images.front": rgb,
                "observation.images.wrist": rgb[:, ::-1].copy(),
                "observation.depth": (1.0 + rng.random((length, SIZE, SIZE))).astype(np.float32),
                "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
                "action": rng.normal(size=(length, 4)).astype(np.float32),
                "observation.skill_id": np.minimum(1 + 3 * np.arange(length) // length, 3),
            }
            if not skills:
                del frames["observation.skill_id"]
            if masks:
                frames["observation.object_mask.front"] = mask
                frames["observation.object_mask.wrist"] = np.zeros_like(mask)
            writer.add_episode(
                frames, task="push the bright square", meta={"seed": e, "task_name": "push-square"}
            )
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("probe-data") / "data")


@pytest.fixture(scope="module")
def model():
    m = guided("all")
    perturb_weights(m)
    return m


@pytest.fixture
def session(tmp_path) -> Session:
    return Session.open(tmp_path / "session", create=True)


@pytest.fixture(scope="module")
def records(model, data, tmp_path_factory) -> list[StepRecord]:
    session = Session.open(tmp_path_factory.mktemp("probe-session"), create=True)
    return extract(model, open_frames(data, model), session, progress=False)


def synthetic_record(
    attn: np.ndarray, maps: np.ndarray, valid: np.ndarray, episode: int = 0
) -> StepRecord:
    """A record with given attention maps [T, 1, N, V, P] (argmax derived per frame) and masks [T, V, P]."""
    T, L, N, V, P = attn.shape
    argmax = np.repeat(attn.reshape(T, 1, L, N, V * P).argmax(-1)[..., None], 3, -1).astype(np.int16)
    return StepRecord(
        episode=episode,
        task="synthetic",
        step="first",
        num_layers=1,
        layers=[0],
        places=[["expert.0.attn"] * N],
        attn=attn.astype(np.float16),
        attn_heads=np.ones((L, N), dtype=bool),
        argmax=argmax,
        head_out=np.zeros((T, L, N, 4), dtype=np.float32),
        depth_attn=None,
        depth_heads=None,
        skill_logits=None,
        object_maps=maps,
        object_valid=valid,
        image_masks=np.ones((T, V), dtype=bool),
        skill_soft=None,
        skill_id=None,
        depth_target=None,
    )


# ---- extraction ----------------------------------------------------------------------------------------------


def test_episode_record_has_the_documented_axes_and_is_cached(model, data, session, monkeypatch):
    frames = open_frames(data, model)
    record = extract_episode(model, frames, 1, session)
    T, K, L, N = 8, model.config.num_steps, model.config.expert.depth, model.config.expert.num_heads
    V, P, A = model.config.num_cameras, model.config.tokens_per_view, model.config.action_horizon
    assert record.attn.shape == (T, K, L, N, V, P) and record.attn.dtype == np.float16
    assert record.argmax.shape == (T, K, L, N, A) and record.head_out.shape == (T, K, L, N, 16)
    assert record.depth_attn.shape == (T, K, L, N, model.guidance.depth_grid**2)
    assert record.actions.shape == (T, A, 4)  # the sampled chunk in the dataset's 4 action dims
    step = record.at("first")
    assert step.attn.shape == (T, L, N, V, P) and step.argmax.shape == (T, 1, L, N, A)
    assert record.places[4] == ["expert.4.branch"] * N and record.places[0] == ["expert.0.attn"] * N
    # depth heads of the guided layers attend only the depth tokens
    assert not record.attn_heads[4, 4] and record.depth_heads[4, 4] and record.attn_heads[0, 4]
    assert record.skill_logits.shape == (T, K, 4) and record.skill_id.tolist() == [1, 1, 1, 2, 2, 2, 3, 3]
    assert record.object_valid[:, 0].all() and not record.object_valid[:, 1:].any()

    def fail(*args, **kwargs):
        raise AssertionError("a cached episode was recomputed")

    monkeypatch.setattr(extract_mod, "run_batch", fail)
    again = extract_episode(model, open_frames(data, model), 1, Session.open(session.root))
    assert np.array_equal(again.attn, record.attn) and np.array_equal(again.head_out, record.head_out)


def test_a_record_is_cached_per_processor_so_another_tokenizer_or_stats_recompute(model, data, session):
    """An official checkpoint's processor can come from outside its files (--tokenizer): the record's key holds
    the processor, so the same weights read through another one are not served the first one's record."""
    import dataclasses

    from guidedvla.data.annotate import Normalizer
    from guidedvla.data.batches import FrameDataset
    from probes.extract import cached_episode, frames_processor

    frames = open_frames(data, model)
    extract_episode(model, frames, 0, session)
    assert cached_episode(model, frames, 0, session) is not None
    processor = frames_processor(frames)
    shifted = Normalizer(processor.state_norm.mean + 1.0, processor.state_norm.std)
    other = dataclasses.replace(processor, state_norm=shifted)
    other_frames = FrameDataset.for_model(data, model.config, processor=other, object_targets=True)
    assert cached_episode(model, other_frames, 0, session) is None


def test_records_do_not_depend_on_batching(model, data, records, tmp_path):
    frames = open_frames(data, model)
    a = records[0]  # batch size 8: the whole episode at once
    b = extract_episode(
        model, frames, 0, Session.open(tmp_path / "b", create=True), ExtractSpec(batch_size=3)
    ).at("first")
    np.testing.assert_allclose(a.head_out, b.head_out, atol=1e-5)
    np.testing.assert_array_equal(a.argmax, b.argmax)


def test_mean_over_steps_is_the_mean_of_the_step_records(model, data, tmp_path):
    frames = open_frames(data, model)
    session = Session.open(tmp_path / "s", create=True)
    record = extract_episode(model, frames, 2, session, ExtractSpec(num_steps=2))
    steps, mean = [record.at(k) for k in (0, 1)], record.at("mean")
    np.testing.assert_allclose(mean.head_out, (steps[0].head_out + steps[1].head_out) / 2, atol=1e-5)
    np.testing.assert_allclose(
        mean.skill_logits, (steps[0].skill_logits + steps[1].skill_logits) / 2, atol=1e-5
    )
    assert not np.allclose(steps[0].head_out, steps[1].head_out)  # the steps differ: the mean is not trivial
    # steps="first" runs t=1 alone against the cached prefix: the same numbers as step 0 of the full sampling
    first = extract_episode(model, frames, 2, session, ExtractSpec(steps="first", num_steps=2))
    assert first.num_steps == 1 and first.actions is None
    np.testing.assert_allclose(first.at("first").head_out, steps[0].head_out, atol=1e-5)
    with pytest.raises(UserError, match="first step only"):
        first.at(1)


def test_plain_pi0_is_ranked_over_every_head_of_every_layer(data, session):
    pi0 = guided("pi0")
    perturb_weights(pi0)
    records = extract(pi0, open_frames(data, pi0), session, episodes=[0], progress=False)
    table = grounding(records, pi0.guidance)
    L, N = pi0.config.expert.depth, pi0.config.expert.num_heads
    assert len(table["per_head"]) == L * N and records[0].places == [[f"expert.{i}.attn"] * N for i in range(L)]
    masses = [r["mass"] for r in table["per_head"]]
    assert masses == sorted(masses, reverse=True)
    assert table["object"]["layers"] == [4, 5] and table["object"]["heads"] == [0, 1]


def test_extracted_mass_equals_the_loss_definition(model, data, records):
    """m from the reduced record == guidedvla.losses.object_mass on the full captured pattern."""
    frames = open_frames(data, model)
    mass_rec = grounding(records[:1], model.guidance)
    batch = extract_mod.collate(frames, range(8))
    noise = torch.stack([extract_mod.frame_noise(0, 0, t, 10, 32) for t in range(8)])
    cache = model.encode_prefix(batch.observation)
    _, rec = model.denoise_step(
        batch.observation.state, cache, noise, torch.ones(8), Capture(heads="object", layers=[4])
    )
    layout = model.key_layout()
    keys = object_key_mask(batch.targets.object_maps, batch.targets.object_valid, layout.num_keys)
    expected = object_mass(rec.get("expert.4.branch", "pattern"), keys, layout).mean()
    rows = [r for r in mass_rec["per_head"] if r["layer"] == 4 and r["head"] in (0, 1)]
    assert np.mean([r["mass"] for r in rows]) == pytest.approx(float(expected), abs=2e-3)


# ---- object grounding ----------------------------------------------------------------------------------------


def test_object_mass_and_hit_are_one_when_attention_is_clamped_inside_the_mask(model, data, session):
    frames = open_frames(data, model)
    clamped = extract(model, frames, session, ExtractSpec(clamp_alpha=1.0), episodes=[0, 1], progress=False)
    table = grounding(clamped, model.guidance)
    assert table["object"]["heads"] == [0, 1]
    assert table["object"]["mass"] == pytest.approx(1.0, abs=2e-3)
    assert table["object"]["hit"] == 1.0
    # the other heads are not clamped and rank below the object heads
    assert {(r["layer"], r["head"]) for r in table["per_head"][:4]} == {(4, 0), (4, 1), (5, 0), (5, 1)}
    assert table["per_head"][4]["mass"] < 0.9


def test_uniform_attention_gives_the_mask_fraction():
    T, N, V, P = 4, 2, 2, 16
    attn = np.full((T, 1, N, V, P), 1.0 / (V * P))
    maps = np.zeros((T, V, P), dtype=bool)
    for t in range(T):
        maps[t, 0, : t + 1] = True  # 1..4 of 32 image keys
    valid = maps.any(-1)
    maps[3], valid[3] = False, False  # an unlabelled frame does not count
    table = grounding([synthetic_record(attn, maps, valid)], guided("all").guidance)
    assert table["frames"] == 3
    assert table["mask_fraction"] == pytest.approx((1 + 2 + 3) / 3 / 32)
    for row in table["per_head"]:
        assert row["mass"] == pytest.approx(table["mask_fraction"], rel=1e-3)


def test_dataset_without_masks_or_skill_labels_extracts_and_the_probes_name_the_missing_column(
    model, tmp_path
):
    session = Session.open(tmp_path / "s", create=True)
    root = write_dataset(tmp_path / "nomask", episodes=1, length=3, masks=False)
    records = extract(model, open_frames(root, model), session, progress=False)
    assert records[0].attn.shape[0] == 3 and not records[0].object_valid.any()
    with pytest.raises(UserError, match="no labelled object mask"):
        grounding(records, model.guidance)
    root = write_dataset(tmp_path / "noskill", episodes=1, length=3, skills=False)
    records = extract(model, open_frames(root, model), session, progress=False)
    assert records[0].skill_soft is None and records[0].skill_id is None
    with pytest.raises(UserError, match="observation.skill_id"):
        skill_probes(records, model.guidance)


def test_episode_out_of_range_and_nan_records_are_user_errors(model, data, session):
    frames = open_frames(data, model)
    with pytest.raises(UserError, match="episode 7 is out of range"):
        extract_episode(model, frames, 7, session)
    broken = guided("all")
    with torch.no_grad():
        broken.action_in_proj.weight.fill_(float("nan"))
    with pytest.raises(UserError, match="NaN"):
        extract_episode(broken, frames, 0, session)


# ---- skill probes --------------------------------------------------------------------------------------------


def test_linear_probe_objective_is_the_skill_loss_and_its_gradient():
    rng = np.random.default_rng(0)
    x, logits_w = rng.normal(size=(20, 5)), rng.normal(size=(4 * 5 + 4,))
    y = rng.dirichlet(np.ones(4), size=20)
    params = torch.tensor(logits_w, requires_grad=True)
    W, b = params[:20].reshape(4, 5), params[20:]
    expected = skill_kl_loss(torch.from_numpy(x) @ W.T + b, torch.from_numpy(y)) + 0.01 * (W**2).sum()
    expected.backward()
    loss, grad = probe_objective(logits_w, x, y, 0.01)
    assert loss == pytest.approx(float(expected.detach()), rel=1e-6)
    np.testing.assert_allclose(grad, params.grad.numpy(), rtol=1e-5, atol=1e-9)


def test_probe_reaches_one_on_linear_features_and_chance_on_shuffled_labels():
    rng = np.random.default_rng(0)
    K, frames = 4, 400
    labels = rng.integers(0, K, frames)
    features = np.eye(K)[labels] @ rng.normal(size=(K, 12)) + 0.05 * rng.normal(size=(frames, 12))
    soft = np.eye(K, dtype=np.float32)[labels]
    episodes = np.arange(frames) // 40
    kl = linear_kl_probe(features.astype(np.float32), soft, episodes)
    assert kl["soft_accuracy"] > 0.95 and kl["top1"] == 1.0
    assert kl["shuffled"] == pytest.approx(kl["chance"], abs=0.06) and kl["chance"] == pytest.approx(
        0.25, abs=0.05
    )
    lr = logistic_probe(features, labels, episodes)
    assert lr["accuracy"] == 1.0 and lr["shuffled"] < 0.4 and lr["chance"] < 0.4


def test_skill_probes_report_controls_per_layer_and_group(model, records):
    result = skill_probes(records, model.guidance, layers=[4])
    assert result["num_classes"] == 4 and result["episodes"] == 3
    first = result["rows"][0]
    assert first["features"] == "paper f-bar" and first["heads"] == [6, 7]
    assert {"soft_accuracy", "chance", "shuffled"} <= set(first["linear_kl"])
    assert {"accuracy", "chance", "shuffled"} <= set(first["logreg"])
    assert [r["features"] for r in result["rows"][1:]] == [
        f"layer 4 / {g}" for g in ("object", "skill", "depth", "free")
    ]


def test_skill_probe_needs_two_episodes(model, records):
    with pytest.raises(UserError, match="at least 2 episodes"):
        skill_probes(records[:1], model.guidance, layers=[])


# ---- decoupling ----------------------------------------------------------------------------------------------


def test_separation_is_high_for_clustered_groups_and_chance_for_mixed_ones():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.array(["object", "skill", "depth"]), 100)
    centres = {"object": 0.0, "skill": 5.0, "depth": -5.0}
    clustered = rng.normal(size=(300, 8)) + np.array([centres[g] for g in labels])[:, None]
    mixed = rng.normal(size=(300, 8))
    high, low = separation(clustered, labels), separation(mixed, labels)
    assert high["knn_accuracy"] > 0.95 and high["silhouette"] > 0.5
    assert (
        low["knn_accuracy"] < 0.5
        and abs(low["silhouette"]) < 0.1
        and low["knn_chance"] == pytest.approx(1 / 3)
    )


def test_decoupling_embeds_every_guided_head_output(model, records):
    result = decoupling(records, model.guidance, max_points=120)
    assert result["tsne"].shape == (120, 2) and result["pca"].shape == (120, 2)
    assert set(result["groups"]) == {"object", "skill", "depth", "free"}
    assert 0 <= result["knn_accuracy"] <= 1 and len(result["pca_explained"]) == 2


def test_readme_one_record_snippet_runs_on_the_demo_assets(tmp_path):
    """README, "The one record": the lines as printed there."""
    from probes.extract import load_model
    from probes.grounding import frame_masses

    session = Session.open(tmp_path / "sess", create=True)
    model = load_model(session, "demo:guidedvla")
    assert load_model(session, "demo:guidedvla") is model  # one model object per checkpoint per process
    frames = open_frames("demo:data", model)
    record = extract_episode(model, frames, 0, session)
    T, K = record.num_frames, model.config.num_steps
    assert record.attn.shape[:2] == (T, K) and record.actions.shape == (T, model.config.action_horizon, 4)
    m, hit, valid = frame_masses(record.at("first"))
    assert m.shape == (T, model.config.expert.depth, model.config.expert.num_heads) and valid.any()
    assert np.all((m >= 0) & (m <= 1 + 1e-3))


def test_a_record_of_some_layers_is_served_by_a_record_of_every_layer_cut_to_them(model, data, session, monkeypatch):
    frames = open_frames(data, model)
    with pytest.raises(UserError, match="not all among the model's expert layers"):
        extract_episode(model, frames, 0, session, ExtractSpec(layers=(99,)))
    some = extract_episode(model, frames, 0, session, ExtractSpec(layers=(5, 4)))
    assert some.layers == [4, 5] and some.num_layers == model.config.expert.depth and some.attn.shape[2] == 2
    full = extract_episode(model, frames, 0, session)  # every layer: the same numbers at layers 4 and 5
    np.testing.assert_array_equal(some.attn, full.attn[:, :, [4, 5]])
    np.testing.assert_array_equal(some.head_out, full.head_out[:, :, [4, 5]])
    every = extract_episode(model, frames, 1, session)
    monkeypatch.setattr(extract_mod, "run_batch", lambda *a, **k: pytest.fail("recomputed"))
    served = extract_episode(model, frames, 1, session, ExtractSpec(layers=(4, 5)))
    # cut to the spec's layers: records of one spec read together (probes index every record alike)
    assert served.layers == [4, 5] and np.array_equal(served.attn, every.attn[:, :, [4, 5]])
    assert np.array_equal(served.attn_heads, every.attn_heads[[4, 5]]) and served.places == every.places[4:6]


def test_a_folder_whose_norm_stats_tokenizer_or_config_is_rewritten_in_place_loads_as_a_new_model(
    fixtures_dir, tmp_path
):
    """Rewriting a file inside a checkpoint folder leaves the folder's own mtime as it was; the cache keys on
    the files a load reads."""
    import json
    import os

    from probes.extract import load_model, model_extras
    from tests.e2e.builders import OFFICIAL_REPO, official_folder, synthetic_dataset

    data = synthetic_dataset(tmp_path / "data", episodes=1, length=2, libero=True)
    folder = official_folder(tmp_path / "official", fixtures_dir / "guidedvla_official_a", data)
    model = load_model(None, folder)
    assert load_model(None, folder) is model
    stats_file = folder / "assets" / OFFICIAL_REPO / "norm_stats.json"
    folder_mtime = folder.stat().st_mtime_ns
    stats = json.loads(stats_file.read_text())
    stats["norm_stats"]["state"]["mean"][0] += 1.0
    stats_file.write_text(json.dumps(stats))  # in place: same inode, the folder is not touched
    os.utime(folder, ns=(folder_mtime, folder_mtime))  # as the filesystem leaves it
    again = load_model(None, folder)
    assert again is not model
    saved = json.loads(model_extras(again)["processor"])["state"]["mean"][0]
    assert saved == pytest.approx(stats["norm_stats"]["state"]["mean"][0])
    tokenizer = folder / "tokenizer.model"
    tokenizer.write_bytes(tokenizer.read_bytes())  # the same bytes, a new mtime
    os.utime(folder, ns=(folder_mtime, folder_mtime))
    assert load_model(None, folder) is not again
