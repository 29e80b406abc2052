"""`--device` / `--dtype`: bfloat16 serving on the CPU (records and actions float32, close to float32) and the
command line's device and dtype arguments (a CUDA device on a machine without one is one sentence, exit 2)."""

from __future__ import annotations

import copy
import re
import subprocess
from pathlib import Path

import pytest
import torch

from guidedvla.capture import Capture, ClampObjectMass, MixDepth, ScaleHeads
from guidedvla.cli import device_arg
from guidedvla.cli import main as guidedvla_main
from guidedvla.devices import place_model
from probes.cli import probe_main, sweep_main
from tests.helpers import MINI, guided, perturb_weights, random_observation
from workbench.app import main as workbench_main

REPO = Path(__file__).resolve().parents[2]
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="the sentence of a machine without CUDA")
NO_CUDA_LINE = (
    "error: --device cuda: no CUDA device is visible to torch (torch.cuda.is_available() is False); "
    "use --device cpu or auto"
)
# max abs difference of bfloat16 to float32 on MINI over all 10 steps and the three variants (measured: actions
# 0.021 of values up to 3.6, patterns 6.6e-3, depth patterns 2.1e-3, head outputs 7.1e-3, skill logits 1.6e-3):
# 2-3x what bfloat16 gives, far below a wrong cast or mask
TOLERANCE = {"actions": 0.06, "pattern": 0.02, "depth_pattern": 6e-3, "head_out": 0.02, "logits": 5e-3}


def _model(variant: str):
    torch.manual_seed(0)
    model = guided(variant)
    perturb_weights(model)
    return model


def test_bfloat16_casts_what_openpi_casts():
    """The LM, vision tower and expert hold bfloat16 weights, except the patch and position embeddings and the
    Gemma norms; the projections outside the two streams and the skill head stay float32; float32 restores all."""
    model = place_model(_model("all"), "cpu", "bfloat16")
    pali = model.paligemma_with_expert.paligemma.model
    vision = pali.vision_tower.vision_model
    expert = model.paligemma_with_expert.gemma_expert.model
    bf16 = [
        pali.language_model.layers[0].self_attn.q_proj.weight,
        pali.language_model.embed_tokens.weight,
        vision.encoder.layers[0].mlp.fc1.weight,
        pali.multi_modal_projector.linear.weight,
        expert.layers[0].mlp.down_proj.weight,
        expert.layers[model.guided_layers[0]].self_attn.object_branch.q_proj.weight,
    ]
    f32 = [
        vision.embeddings.patch_embedding.weight,
        vision.embeddings.position_embedding.weight,
        pali.language_model.layers[0].input_layernorm.weight,
        expert.layers[0].post_attention_layernorm.weight,
        expert.norm.weight,
        model.action_in_proj.weight,
        model.action_out_proj.weight,
        model.state_proj.weight,
        model.skill_head.weight,
    ]
    assert {p.dtype for p in bf16} == {torch.bfloat16}
    assert {p.dtype for p in f32} == {torch.float32}
    place_model(model, "cpu", "float32")
    assert {p.dtype for p in model.parameters()} == {torch.float32}


@pytest.mark.parametrize("variant", ["pi0", "all", "mixture"])
def test_bfloat16_sampling_records_float32_close_to_float32(variant):
    """sample_actions of a bfloat16 model under interventions, with every head, head outputs and skill logits
    recorded: actions and records come back float32 and within TOLERANCE of the float32 model's."""
    model = _model(variant)
    obs = random_observation()
    noise = torch.randn(2, MINI.action_horizon, MINI.action_dim, generator=torch.Generator().manual_seed(5))
    intervene = [ScaleHeads("all", 0.5)]
    if variant != "pi0":  # the intervention tensors stay on the CPU in float32, as callers build them
        maps = (
            torch.rand(2, MINI.num_cameras, MINI.tokens_per_view, generator=torch.Generator()) > 0.7
        ).float()
        intervene += [ClampObjectMass(0.8, maps, heads="object"), MixDepth(0.5, seed=1)]
    capture = Capture(heads="all", head_outputs=True, steps="all")
    a32, t32 = model.sample_actions(obs, noise=noise, capture=capture, intervene=intervene)
    bf16 = place_model(copy.deepcopy(model), "cpu", "bfloat16")
    a16, t16 = bf16.sample_actions(obs, noise=noise, capture=capture, intervene=intervene)

    assert a16.dtype == torch.float32
    assert 0 < float((a16 - a32).abs().max()) < TOLERANCE["actions"]  # > 0: it did run in bfloat16
    assert len(t16.steps) == len(t32.steps) == MINI.num_steps
    for r32, r16 in zip(t32.steps, t16.steps, strict=True):
        assert r16.names() == r32.names() and r16.heads == r32.heads
        for place, fields in r32.places.items():
            for field, want in fields.items():
                got = r16.get(place, field)
                assert got.dtype == torch.float32, f"{place}.{field}"
                assert float((got - want).abs().max()) < TOLERANCE[field], f"{place}.{field}"


@pytest.mark.parametrize(
    ("variant", "dtype"), [("pi0", "float32"), ("all", "bfloat16"), ("mixture", "float32")]
)
def test_no_tensor_is_made_on_the_cpu_inside_the_model(variant, dtype, monkeypatch):
    """The meta device stands in for CUDA (this machine has none): a tensor the model made on the CPU meets the
    meta weights and raises, as it would on a GPU. Sampling with captures and interventions whose tensors the
    caller made on the CPU, and the training loss with guidance targets, run through. Meta tensors hold no
    data, so the few data-dependent answers (is a camera present, is the input finite) are True here. Two Euler
    steps: SDPA on meta tensors is slow (0.2 s a call)."""
    from guidedvla.losses import training_loss
    from guidedvla.observation import GuidanceTargets, Observation

    is_true, as_float = torch.Tensor.__bool__, torch.Tensor.__float__
    monkeypatch.setattr(torch.Tensor, "__bool__", lambda t: True if t.is_meta else is_true(t))
    monkeypatch.setattr(torch.Tensor, "__float__", lambda t: 1.0 if t.is_meta else as_float(t))
    monkeypatch.setattr(Observation, "check_finite", lambda self: None)
    model = place_model(guided(variant), "meta", dtype)
    obs = random_observation().to("meta")
    maps = torch.ones(2, MINI.num_cameras, MINI.tokens_per_view)
    intervene = [ScaleHeads("all", 0.5), ClampObjectMass(0.8, maps)]
    if model.guidance.uses_depth:
        width = model.depth_encoder.feature_dim
        intervene.append(MixDepth(0.5, seed=1, mean=torch.zeros(width), std=torch.ones(width)))
    capture = Capture(heads="all", head_outputs=True, steps="all")
    actions, trace = model.sample_actions(obs, num_steps=2, capture=capture, intervene=intervene)
    records = [v for r in trace.steps for f in r.places.values() for v in f.values()]
    assert {(t.device.type, t.dtype) for t in [actions, *records]} == {("meta", torch.float32)}
    targets = None
    if model.guidance.enabled:
        skills = torch.full((2, model.guidance.skill_num_classes), 0.1)
        targets = GuidanceTargets(maps, torch.ones(2, MINI.num_cameras, dtype=torch.bool), skills).to("meta")
    actions = torch.randn(2, MINI.action_horizon, MINI.action_dim)
    pad = torch.zeros(2, MINI.action_horizon, dtype=torch.bool, device="meta")
    assert training_loss(model, obs, actions, targets, action_is_pad=pad).total.is_meta


def _commands(tmp: Path) -> dict[str, tuple]:
    """Every command family that runs a model, with arguments that would otherwise start its work."""
    data = ["--data", "demo:data"]
    ckpt = ["--ckpt", "demo:guidedvla"]
    return {
        "inspect": (guidedvla_main, ["inspect", *ckpt, *data]),
        "eval": (guidedvla_main, ["eval", *ckpt, "--suite", "mt8", "--out", str(tmp / "eval.json")]),
        "train": (guidedvla_main, ["train", *data, "--out", str(tmp / "run")]),
        "train-depth": (guidedvla_main, ["train-depth", *data, "--out", str(tmp / "depth.safetensors")]),
        "probe report": (probe_main, ["report", *ckpt, *data, "--out", str(tmp / "report")]),
        "probe extract": (probe_main, ["extract", *ckpt, *data, "--session", str(tmp / "session")]),
        "sweep": (sweep_main, ["depth", *ckpt, *data, "--session", str(tmp / "sweep")]),
        "workbench": (workbench_main, ["--demo", "--port", "0"]),
    }


COMMANDS = list(_commands(Path("x")))


@NO_CUDA
@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_cuda_without_cuda_is_one_sentence(command, device, tmp_path, capsys):
    main, argv = _commands(tmp_path)[command]
    assert main([*argv, "--device", device]) == 2
    out, err = capsys.readouterr()
    assert err == NO_CUDA_LINE.replace("--device cuda", f"--device {device}") + "\n"
    assert list(tmp_path.iterdir()) == []  # refused while parsing: nothing started


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--device", "tpu", "'tpu' is not a device; pass auto, cpu, cuda or cuda:N"),
        ("--device", "cuda:x", "'cuda:x' is not a device"),
        ("--dtype", "float16", "'float16' is not a supported dtype; pass float32 or bfloat16"),
    ],
)
@pytest.mark.parametrize("command", ["inspect", "probe report", "sweep", "workbench"])
def test_bad_device_or_dtype_is_refused_by_its_type(command, flag, value, says, tmp_path, capsys):
    main, argv = _commands(tmp_path)[command]
    assert main([*argv, flag, value]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {flag}: {says}")


@NO_CUDA
def test_auto_is_the_cpu_without_cuda():
    assert device_arg("auto") == "cpu" and device_arg("cpu") == "cpu"


def _first_step(out: str) -> list[float]:
    return [float(v) for v in re.search(r"first step: \[([^\]]*)\]", out).group(1).split(",")]


def test_inspect_in_bfloat16_end_to_end(capsys):
    """`guidedvla inspect --device cpu --dtype bfloat16` on the demo checkpoint and a demo frame: the table, the
    skill distribution and an action chunk close to the float32 run's."""
    argv = ["inspect", "--ckpt", "demo:guidedvla", "--data", "demo:data", "--device", "cpu"]
    assert guidedvla_main([*argv, "--dtype", "float32"]) == 0
    f32 = capsys.readouterr().out
    assert guidedvla_main([*argv, "--dtype", "bfloat16"]) == 0
    bf16 = capsys.readouterr().out
    assert "(cpu, bfloat16) on episode 0 frame 0" in bf16 and "skill head distribution:" in bf16
    assert len(bf16.splitlines()) == len(f32.splitlines())  # the same table
    diff = max(abs(a - b) for a, b in zip(_first_step(bf16), _first_step(f32), strict=True))
    assert 0 < diff < 0.1


@NO_CUDA
def test_gpu_check_without_cuda_says_so_in_one_line():
    done = subprocess.run(
        ["bash", "scripts/gpu_check.sh"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2, done.stderr
    assert done.stdout.count("\n") == 1 and "no CUDA device is visible to torch" in done.stdout
