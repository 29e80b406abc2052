"""The training recipe on real LeRobot v3 files (the lerobot-written fixture): two stages, resume, finetune."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from guidedvla.checkpoint import load_checkpoint, save_checkpoint
from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from guidedvla.model.pi0 import Pi0Model
from guidedvla.train import (
    Batches,
    Ema,
    finetune,
    load_train_config,
    lr_at,
    random_shift,
    train,
    train_depth_encoder,
)
from tests.helpers import MINI, guided


@pytest.fixture(scope="module")
def data(fixtures_dir):
    return fixtures_dir / "lerobot_v3" / "sample_a"


@pytest.fixture(scope="module")
def depth_encoder(data, tmp_path_factory):
    """A depth encoder file written by `guidedvla train-depth` (2 steps) on the lerobot-written fixture, whose
    96 px depth maps are resampled onto the 112 px model image (they once crashed the L1 loss): what variants
    with depth heads read."""
    path = tmp_path_factory.mktemp("depth") / "depth.safetensors"
    metrics = train_depth_encoder(data, path, steps=2, batch_size=4, progress=False)
    assert metrics["abs_rel"] > 0 and 0 <= metrics["delta1"] <= 1 and metrics["frames"] > 0
    return str(path)


def _cfg(**kw):
    return load_train_config("smoke", skill_num_classes=13, threads=1, **kw)


def _interrupted_train(monkeypatch, cfg, data, out, stage: int, step: int) -> None:
    """`train` killed (KeyboardInterrupt) when it asks for the batch of (stage, step); batches work again after."""
    original = Batches.__call__

    def crash(self, s, t):
        if (s, t) == (stage, step):
            raise KeyboardInterrupt
        return original(self, s, t)

    monkeypatch.setattr(Batches, "__call__", crash)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, out, progress=False)
    monkeypatch.setattr(Batches, "__call__", original)


def test_two_stage_run_writes_a_guided_checkpoint_with_its_processor(tmp_path, data, depth_encoder):
    path = train(_cfg(variant="all", depth_encoder=depth_encoder), data, tmp_path / "run", progress=False)
    model, extras = load_checkpoint(path)
    assert model.guidance.variant == "all" and model.guidance.skill_num_classes == 13
    assert json.loads(extras["processor"])["cameras"] == ["front", "wrist"]
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    stage2 = [r for r in log if r.get("stage") == 2]
    assert {"fm", "object", "skill", "val_fm", "val_object_mass", "val_skill_soft_accuracy"} <= set(
        stage2[-1]
    )
    # stage 2 froze the prefix: the vision tower is unchanged from stage 1
    stage1, _ = load_checkpoint(tmp_path / "run" / "stage1" / "model.safetensors")
    key = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight"
    assert torch.equal(stage1.state_dict()[key], model.state_dict()[key])


def test_interrupted_run_resumes_to_the_same_weights(tmp_path, data, monkeypatch):
    straight = train(_cfg(variant="object"), data, tmp_path / "a", progress=False)
    _interrupted_train(monkeypatch, _cfg(variant="object"), data, tmp_path / "b", stage=2, step=3)
    assert (tmp_path / "b" / "stage2" / "state.safetensors").exists()
    resumed = train(_cfg(variant="object"), data, tmp_path / "b", progress=False)
    a, b = load_file(straight), load_file(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_stage1_can_start_from_a_plain_checkpoint_and_refuses_a_guided_one(tmp_path, data):
    first = train(_cfg(variant="skill"), data, tmp_path / "a", progress=False)
    init = tmp_path / "a" / "stage1" / "model.safetensors"
    # at learning rate 0 the warm-started stage 1 must hand back the checkpoint's weights unchanged
    train(
        _cfg(variant="pi0", stage1_init=str(init), lr=0.0, stage2_steps=0),
        data,
        tmp_path / "b",
        progress=False,
    )
    a, b = load_file(init), load_file(tmp_path / "b" / "stage1" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(UserError, match="is a guided \\(skill\\) model; start from a plain pi0 checkpoint"):
        train(_cfg(variant="pi0", stage1_init=str(first)), data, tmp_path / "c", progress=False)
    with pytest.raises(UserError, match="--stage1-init .*missing.safetensors does not exist"):
        train(
            _cfg(variant="pi0", stage1_init=str(tmp_path / "missing.safetensors")),
            data,
            tmp_path / "d",
            progress=False,
        )


def test_ema_averages_with_a_ramped_decay_and_swaps_weights_in_and_out():
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = Ema(net, decay=0.5)
    expected = 0.0
    for step, value in enumerate([1.0, 2.0, 4.0]):
        with torch.no_grad():
            net.weight.fill_(value)
        ema.update(net, step)
        keep = min(0.5, (1 + step) / (10 + step))  # 0.1, 0.18.., then capped at 0.5
        expected = keep * expected + (1 - keep) * value
    assert ema.shadow["weight"].item() == pytest.approx(expected)
    ema.swap(net)
    assert net.weight.item() == pytest.approx(expected) and ema.shadow["weight"].item() == 4.0
    ema.swap(net)
    assert net.weight.item() == 4.0


def test_stage1_ema_saves_the_average_and_resumes_it(tmp_path, data, monkeypatch):
    cfg = _cfg(variant="pi0", stage1_ema=0.9, stage2_steps=0, stage1_steps=6, ckpt_every=2)
    straight = train(cfg, data, tmp_path / "a", progress=False)
    plain = train(_cfg(variant="pi0", stage2_steps=0, stage1_steps=6), data, tmp_path / "p", progress=False)
    a, p = load_file(straight), load_file(plain)
    assert any(not torch.equal(a[k], p[k]) for k in a)  # the average is not the last step's weights
    _interrupted_train(monkeypatch, cfg, data, tmp_path / "b", stage=1, step=3)
    with pytest.raises(UserError, match="started with other settings \\(stage1_ema: 0.9 there, 0.0 now\\)"):
        train(dataclasses.replace(cfg, stage1_ema=0.0), data, tmp_path / "b")
    with pytest.raises(UserError, match="stage1_ema=1.0 must be in \\[0, 1\\)"):
        _cfg(stage1_ema=1.0)
    resumed = load_file(train(cfg, data, tmp_path / "b", progress=False))
    assert a.keys() == resumed.keys() and all(torch.equal(a[k], resumed[k]) for k in a)


def test_sample_seed_changes_the_batches_but_not_the_validation_split(tmp_path, data):
    runs = [
        train(_cfg(variant="pi0", stage2_steps=0, sample_seed=s), data, tmp_path / str(s), progress=False)
        for s in (None, 7)
    ]
    (a, ea), (b, eb) = (load_checkpoint(r) for r in runs)
    assert json.loads(ea["train"])["val_episodes"] == json.loads(eb["train"])["val_episodes"]
    assert any(not torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


def test_finetune_with_the_clamped_mass_loss(tmp_path, data, depth_encoder):
    path = train(_cfg(variant="all", depth_encoder=depth_encoder), data, tmp_path / "run", progress=False)
    model, _ = load_checkpoint(path)
    clamped = GuidanceConfig(**{**model.guidance.to_dict(), "object_loss": "clamped", "object_alpha": 0.5})
    tuned = finetune(model, data, guidance=clamped, steps=2, batch_size=2, out=tmp_path / "ft")
    assert tuned.guidance.object_loss == "clamped"
    changed = [k for k, v in tuned.state_dict().items() if not torch.equal(v, model.state_dict()[k])]
    assert changed and all("language_model" not in k and "vision_tower" not in k for k in changed)
    shutil.rmtree(tmp_path / "ft")


def test_learning_rate_warms_up_then_decays_to_a_tenth():
    assert lr_at(0, 100, 1.0, 10) == pytest.approx(0.1)
    assert lr_at(9, 100, 1.0, 10) == pytest.approx(1.0)
    assert lr_at(100, 100, 1.0, 10) == pytest.approx(0.1)


def test_random_shift_moves_each_view_by_its_own_offset_and_pads_with_edge_pixels():
    images = torch.arange(2 * 3 * 1 * 6 * 6, dtype=torch.float32).reshape(2, 3, 1, 6, 6)
    shifted = random_shift(images, 2, np.random.default_rng(0))
    offsets = np.random.default_rng(0).integers(0, 5, size=(6, 2))
    padded = torch.nn.functional.pad(images.reshape(6, 1, 6, 6), (2, 2, 2, 2), mode="replicate")
    for i, (y, x) in enumerate(offsets):
        assert torch.equal(shifted.reshape(6, 1, 6, 6)[i], padded[i, :, y : y + 6, x : x + 6])
    assert len({tuple(o) for o in offsets}) > 1  # views move independently
    assert torch.equal(random_shift(images, 0, np.random.default_rng(0)), images)


def test_shifted_batches_are_deterministic_and_only_change_the_images(data):
    from guidedvla.config import preset
    from guidedvla.train import open_data

    frames, items, _, _, collate, _ = open_data(data, preset("tiny"), 13, 0)
    plain, shifted = Batches(frames, items, collate, 4, 0), Batches(frames, items, collate, 4, 0, shift=4)
    a, b, c = plain(1, 5), shifted(1, 5), shifted(1, 5)
    assert torch.equal(b.observation.images, c.observation.images)
    assert not torch.equal(a.observation.images, b.observation.images)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.observation.state, b.observation.state)


def test_a_run_folder_resumes_only_with_the_settings_it_was_started_with(tmp_path, data):
    out, cfg = tmp_path / "run", _cfg(variant="object", stage1_steps=2, stage2_steps=2)
    path = train(cfg, data, out, progress=False)
    before, log_lines = path.read_bytes(), len((out / "log.jsonl").read_text().splitlines())
    with pytest.raises(UserError, match=r"other settings \(variant: 'object' there, 'skill' now\)"):
        train(dataclasses.replace(cfg, variant="skill"), data, out, progress=False)
    with pytest.raises(UserError, match=r"stage2_steps: 2 there, 6 now\); pass another --out"):
        train(dataclasses.replace(cfg, stage2_steps=6), data, out, progress=False)
    # the same settings (threads may differ: they change no result) resume: the finished model, not retrained
    assert train(dataclasses.replace(cfg, threads=2), data, out, progress=False) == path
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()[log_lines:]]
    assert path.read_bytes() == before and not [r for r in log if "stage" in r]


def test_a_run_folder_from_before_run_json_is_checked_against_its_logged_config(tmp_path, data):
    out = tmp_path / "run"
    train(_cfg(variant="pi0", stage1_steps=1, stage2_steps=0), data, out, progress=False)
    (out / "run.json").unlink()  # as a run started before the settings were recorded left it
    with pytest.raises(UserError, match="variant: 'pi0' there, 'object' now"):
        train(_cfg(variant="object", stage1_steps=1, stage2_steps=0), data, out, progress=False)


def test_a_start_refused_on_its_inputs_does_not_claim_the_run_folder(tmp_path, data):
    save_checkpoint(tmp_path / "guided.safetensors", guided("skill"))
    with pytest.raises(UserError, match="is a guided \\(skill\\) model"):
        train(_cfg(variant="pi0", stage1_init=str(tmp_path / "guided.safetensors")), data, tmp_path / "run")
    train(_cfg(variant="pi0", stage1_steps=1, stage2_steps=0), data, tmp_path / "run", progress=False)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["stage1_init"] is None


@pytest.mark.parametrize("variant", ["depth", "all", "mixture"])
def test_depth_variants_without_a_depth_encoder_are_refused_before_anything_runs(tmp_path, data, variant):
    with pytest.raises(UserError, match=f"variant {variant} has depth heads.*pass --depth-encoder"):
        train(_cfg(variant=variant), data, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_a_corrupt_depth_encoder_is_one_sentence_naming_the_file(tmp_path, data, depth_encoder):
    raw = Path(depth_encoder).read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) // 2])
    save_file({"encoder.weight": torch.zeros(3)}, tmp_path / "other.safetensors")
    for name, says in [
        ("cut", "is not a readable safetensors file"),
        ("other", "does not hold a TinyDepthNet"),
    ]:
        with pytest.raises(UserError, match=f"depth encoder .*{name}.safetensors {says}"):
            train(_cfg(depth_encoder=str(tmp_path / f"{name}.safetensors")), data, tmp_path / name)
        assert not (tmp_path / name).exists()  # refused before the run folder was made


def test_a_corrupt_training_state_is_one_sentence_naming_the_file(tmp_path, data, monkeypatch):
    cfg = _cfg(variant="pi0", stage2_steps=0)
    _interrupted_train(monkeypatch, cfg, data, tmp_path / "run", stage=1, step=3)
    state = tmp_path / "run" / "stage1" / "state.safetensors"
    raw = state.read_bytes()
    state.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(UserError, match=r"training state .*state\.safetensors is not a readable safetensors"):
        train(cfg, data, tmp_path / "run", progress=False)
    state.write_bytes(raw)
    with safe_open(str(state), "pt") as f:
        meta = f.metadata()
    tensors = load_file(state)
    tensors["opt.0.exp_avg"] = torch.zeros(3)  # a moment of the wrong shape: torch would fail a step later
    save_file(tensors, state, metadata=meta)
    with pytest.raises(UserError, match=r"training state .*state\.safetensors does not fit this run"):
        train(cfg, data, tmp_path / "run", progress=False)


def test_bad_guidance_overrides_and_an_unreadable_run_json_are_one_sentence(tmp_path, data):
    from guidedvla.train import TrainConfig

    with pytest.raises(UserError, match="bad guidance override"):  # GuidanceConfig's ValueError
        TrainConfig(guidance={"object_loss": "foo"}).guidance_config(8)
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text("[1, 2]")  # valid JSON, not the settings object
    with pytest.raises(UserError, match="cannot be resumed safely"):
        train(_cfg(variant="pi0", stage1_steps=1, stage2_steps=0), data, out, progress=False)


def test_optional_numbers_of_a_config_file_and_nan_in_written_json_are_one_sentence(tmp_path):
    from guidedvla.atomic import atomic_write_json
    from guidedvla.train import TrainConfig

    for field, value in (("sample_seed", -1), ("skill_num_classes", 2.5)):
        with pytest.raises(UserError, match=f"{field}="):
            TrainConfig(**{field: value})
    with pytest.raises(UserError, match="NaN or infinity"):
        atomic_write_json(tmp_path / "r.json", {"success": float("nan")})
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_semantics_official_trains_a_checkpoint_with_the_official_semantics(tmp_path, data, depth_encoder):
    cfg = _cfg(variant="all", semantics="official", depth_encoder=depth_encoder)
    path = train(cfg, data, tmp_path / "run", progress=False)
    model, _ = load_checkpoint(path)
    g = model.guidance
    assert (g.object_reads, g.skill_reads, g.control_layers, g.branch_init) == ("origin", "origin", "all", "random")
    assert model.control_layers == tuple(range(model.config.expert.depth))
    stage2 = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"object", "skill"} <= set([r for r in stage2 if r.get("stage") == 2][-1])


def test_an_unknown_semantics_is_one_sentence():
    with pytest.raises(UserError, match="unknown semantics 'offical'"):
        _cfg(semantics="offical")


def test_official_semantics_have_no_mixture_and_training_reads_depth_from_the_depth_encoder():
    with pytest.raises(UserError, match="mixture control .* no official semantics"):
        _cfg(variant="mixture", semantics="official").guidance_config(13)
    with pytest.raises(UserError, match="depth_source 'tiny'"):
        _cfg(guidance={"depth_source": "da3"}).guidance_config(13)


def test_a_tiny_pi05_trains_both_stages_and_its_checkpoint_prompts_with_the_state(tmp_path, data, depth_encoder):
    """pi0.5 on the built-in pipeline: quantile norms, the discretised state in the prompt, guided heads."""
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import processor_for

    path = train(_cfg(model="tiny05", variant="all", depth_encoder=depth_encoder), data, tmp_path / "run",
                 progress=False)
    model, extras = load_checkpoint(path)
    assert model.config.family == "pi05" and model.guidance.variant == "all"
    processor = processor_for(model.config, extras, LeRobotV3Dataset(data))
    assert processor.state_in_prompt and processor.state_norm.mode == "quantile"
    stage2 = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"fm", "object", "skill"} <= set([r for r in stage2 if r.get("stage") == 2][-1])
    prompt = processor.prompts(["reach the goal"], np.zeros((1, 8), np.float32))[0]
    assert prompt == "Task: reach the goal, State: " + " ".join(["128"] * 8) + ";\nAction: "


def test_a_run_from_an_imported_pi05_keeps_its_sentencepiece_tokenizer(tmp_path, data):
    """--init from an imported (lerobot-layout) pi0.5 folder with its tokenizer.model beside it: the run reads
    prompts with that tokenizer (its embedding's), not a word tokenizer over the tasks; a resumed run too."""
    from safetensors.torch import save_file

    from guidedvla.config import preset
    from guidedvla.model import Pi0Model
    from tests.helpers import sentencepiece_model

    folder = tmp_path / "imported"
    folder.mkdir()
    model = Pi0Model(preset("tiny05"))
    state = {f"model.{k}": v.clone() for k, v in model.state_dict().items() if "embed_tokens" not in k}
    save_file(state, folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({"type": "pi05", "tokenizer_max_length": 48}))
    (folder / "tokenizer.model").write_bytes(sentencepiece_model(200))
    path = train(_cfg(variant="object"), data, tmp_path / "run", init=folder, progress=False)
    _, extras = load_checkpoint(path)
    processor = json.loads(extras["processor"])
    assert processor["tokenizer"]["type"] == "sentencepiece" and processor["state_in_prompt"]


def test_a_fresh_pi05_expert_modulation_does_not_depend_on_the_time():
    """lerobot zero-initialises the adaRMS dense weight: before training, scale/shift/gate are the bias alone."""
    from guidedvla.config import preset
    from guidedvla.model import Pi0Model

    model = Pi0Model(preset("tiny05"))
    dense = model.paligemma_with_expert.gemma_expert.model.layers[0].input_layernorm.dense
    cond = torch.randn(2, dense.in_features)
    assert torch.equal(dense(cond)[0], dense(cond)[1])


def test_the_guided_modules_learn_at_branch_lr_scale_times_the_rate():
    from guidedvla.train import _optimizer

    model = guided("all")
    opt = _optimizer(model, 1e-3, 0.01, branch_lr_scale=5.0)
    scaled = {id(p) for g in opt.param_groups if g["lr_scale"] == 5.0 for p in g["params"]}
    names = {n for n, p in model.named_parameters() if id(p) in scaled}
    assert any("object_branch" in n for n in names) and "skill_head.weight" in names
    assert not any("mlp" in n or "origin" in n for n in names)  # the pretrained expert keeps the base rate
    assert sum(len(g["params"]) for g in opt.param_groups) == sum(p.requires_grad for p in model.parameters())
    plain = _optimizer(Pi0Model(MINI), 1e-3, 0.01, branch_lr_scale=5.0)
    assert [g["lr_scale"] for g in plain.param_groups] == [1.0, 1.0]  # pi0 has no guided modules


def test_a_training_state_from_before_lr_scale_resumes_with_the_configured_scales(tmp_path):
    from guidedvla.train import _optimizer, load_state, save_state

    model = guided("all")
    save_state(tmp_path / "state.safetensors", model, _optimizer(model, 1e-3, 0.01, 5.0), 7, {})
    tensors = load_file(tmp_path / "state.safetensors")
    with safe_open(tmp_path / "state.safetensors", "pt") as f:
        meta = f.metadata()
    groups = json.loads(meta["param_groups"])
    meta["param_groups"] = json.dumps([{k: v for k, v in g.items() if k != "lr_scale"} for g in groups])
    save_file(tensors, tmp_path / "old.safetensors", meta)  # what a state file written before lr_scale holds
    opt = _optimizer(model, 1e-3, 0.01, 5.0)
    assert load_state(tmp_path / "old.safetensors", model, opt) == 7
    assert [g["lr_scale"] for g in opt.param_groups] == [g["lr_scale"] for g in groups]


def test_the_stage2_configs_of_the_results_page_load():
    """docs/results.md trains its issue-16 runs from docs/stage2/*.json: each is a valid TrainConfig."""
    from tests.fixture_paths import REPO

    configs = sorted((REPO / "docs" / "stage2").glob("*.json"))
    assert [p.stem for p in configs] == ["pi0_600", "w1", "w1_detach", "w1_lr1e-3"]
    for path in configs:
        cfg = load_train_config(str(path))
        assert cfg.stage2_steps in (600, 1000)
        GuidanceConfig(**cfg.guidance)  # the overrides are GuidanceConfig fields
