"""The command-line and API boundary: every path argument resolves `demo:NAME` and is checked while parsing,
outputs are checked writable before any work, bad numbers and non-finite inputs are one sentence (exit 2)."""

import json

import pytest
import torch

from guidedvla.checkpoint import load_checkpoint, save_checkpoint
from guidedvla.cli import main
from guidedvla.demo import resolve
from guidedvla.errors import UserError
from guidedvla.sim.tasks import resolve_tasks
from probes.cli import probe_main, sweep_main
from tests.helpers import guided, random_observation


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(n in err for n in needles), err
    return err


def test_readme_eval_of_demo_pi0_runs_and_writes_its_results(tmp_path, capsys):
    out = tmp_path / "X" / "results.json"
    args = ["eval", "--ckpt", "demo:pi0", "--tasks", "drawer-open", "--episodes", "1", "--max-steps", "3"]
    assert main([*args, "--workers", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["config"]["ckpt"] == str(resolve("demo:pi0")) and len(result["episodes"]) == 1


def test_train_from_demo_names_builds_the_instruction_vocabulary_of_demo_data(tmp_path):
    """`--data demo:data` once gave a tokenizer of 4 words (the dataset's tasks were read from the unresolved
    name); `--init demo:pi0` and `--depth-encoder demo:depth` did not resolve at all."""
    out = tmp_path / "run"
    args = ["train", "--config", "smoke", "--data", "demo:data", "--out", str(out), "--init", "demo:pi0"]
    assert main([*args, "--variant", "all", "--depth-encoder", "demo:depth", "--stage2-steps", "1"]) == 0
    model, extras = load_checkpoint(out / "model.safetensors")
    vocab = json.loads(extras["processor"])["tokenizer"]["vocab"]
    assert {"open", "drawer", "press", "button"} <= set(vocab) and model.guidance.variant == "all"
    saved = json.loads((out / "run.json").read_text())
    assert saved["init"] == str(resolve("demo:pi0")) and saved["depth_encoder"] == str(resolve("demo:depth"))


def test_stage1_init_accepts_a_demo_checkpoint_and_a_finished_run_says_so(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--config", "smoke", "--data", "demo:data", "--out", str(out), "--variant", "pi0"]
    args += ["--stage1-init", "demo:pi0", "--stage1-steps", "1", "--stage2-steps", "0"]
    assert main(args) == 0
    assert json.loads((out / "run.json").read_text())["stage1_init"] == str(resolve("demo:pi0"))
    assert "wrote" in capsys.readouterr().out
    assert main(args) == 0  # the same settings again: nothing is trained, and the message does not say "wrote"
    assert "already trained with these settings" in capsys.readouterr().out


BAD_NUMBERS = [
    (["train", "--data", "demo:data", "--out", "{tmp}/r", "--batch-size", "0"], "--batch-size"),
    (["train", "--data", "demo:data", "--out", "{tmp}/r", "--lr", "nan"], "--lr"),
    (["train", "--data", "demo:data", "--out", "{tmp}/r", "--threads", "-1"], "--threads"),
    (["train", "--data", "demo:data", "--out", "{tmp}/r", "--stage1-steps", "-5"], "--stage1-steps"),
    (["train", "--data", "demo:data", "--out", "{tmp}/r", "--stage1-ema", "inf"], "--stage1-ema"),
    (["train-depth", "--data", "demo:data", "--out", "{tmp}/d.safetensors", "--steps", "0"], "--steps"),
    (
        ["eval", "--ckpt", "demo:pi0", "--tasks", "drawer-open", "--out", "{tmp}/r.json", "--episodes", "0"],
        "--episodes",
    ),
    (
        ["eval", "--ckpt", "demo:pi0", "--tasks", "drawer-open", "--out", "{tmp}/r.json", "--seed", "-1"],
        "--seed",
    ),
    (["inspect", "--ckpt", "demo:pi0", "--frame", "-2"], "--frame"),
    (["collect", "--tasks", "drawer-open", "--out", "{tmp}/c", "--episodes", "0"], "--episodes"),
    (["collect", "--tasks", "drawer-open", "--out", "{tmp}/c", "--episodes", "1", "--workers", "0"], "--workers"),
]


@pytest.mark.parametrize(("argv", "flag"), BAD_NUMBERS, ids=[f"{a[0]} {f}" for a, f in BAD_NUMBERS])
def test_bad_numbers_are_refused_while_parsing_in_one_sentence(argv, flag, tmp_path, capsys):
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    _one_line_error(capsys, flag)
    assert not list(tmp_path.iterdir())  # nothing was started


def test_probe_and_sweep_scripts_refuse_bad_numbers_and_paths_in_one_sentence(tmp_path, capsys):
    common = ["--ckpt", "demo:guidedvla", "--data", "demo:data"]
    assert probe_main(["report", *common, "--out", str(tmp_path / "o"), "--batch-size", "0"]) == 2
    _one_line_error(capsys, "--batch-size")
    assert probe_main(["extract", *common, "--session", str(tmp_path / "s"), "--threads", "0"]) == 2
    _one_line_error(capsys, "--threads")
    assert sweep_main(["object", *common, "--session", str(tmp_path / "s"), "--episodes", "0"]) == 2
    _one_line_error(capsys, "--episodes")
    assert (
        probe_main(["report", "--ckpt", "demo:pi0", "--data", str(tmp_path), "--out", str(tmp_path / "o")])
        == 2
    )
    _one_line_error(capsys, "--data", "is not a LeRobot dataset")
    assert not list(tmp_path.iterdir())


def test_an_unwritable_output_is_refused_before_any_work(tmp_path, capsys):
    """A path under a regular file cannot be created, even by root (who may write into read-only folders)."""
    (tmp_path / "somefile").write_text("")
    blocked = str(tmp_path / "somefile" / "out.json")
    assert main(["eval", "--ckpt", "demo:pi0", "--suite", "mt8", "--out", blocked]) == 2
    _one_line_error(capsys, "--out", "somefile is a file, not a folder")
    assert main(["train", "--data", "demo:data", "--out", str(tmp_path / "somefile" / "run")]) == 2
    _one_line_error(capsys, "--out", "cannot be created")
    assert main(["sim", "preview", "--out", str(tmp_path / "somefile")]) == 2
    _one_line_error(capsys, "--out", "is a file; pass a folder")
    assert probe_main(["report", "--ckpt", "demo:pi0", "--data", "demo:data", "--out", blocked]) == 2
    _one_line_error(capsys, "--out", "cannot be created")


def test_missing_inputs_and_unknown_demo_names_are_refused_while_parsing(tmp_path, capsys):
    assert (
        main(["eval", "--ckpt", str(tmp_path / "none.safetensors"), "--suite", "mt8", "--out", "r.json"]) == 2
    )
    _one_line_error(capsys, "--ckpt", "none.safetensors does not exist")
    assert (
        main(["train", "--data", "demo:data", "--out", str(tmp_path / "r"), "--depth-encoder", "demo:dpth"])
        == 2
    )
    _one_line_error(capsys, "--depth-encoder", "unknown demo asset 'demo:dpth'")
    assert not list(tmp_path.iterdir())


def test_a_suite_together_with_a_task_list_is_refused(tmp_path, capsys):
    with pytest.raises(UserError, match="--suite mt8 and --tasks drawer-open both choose tasks"):
        resolve_tasks("mt8", "drawer-open")
    args = ["eval", "--ckpt", "demo:pi0", "--suite", "mt8", "--tasks", "drawer-open"]
    assert main([*args, "--out", str(tmp_path / "r.json")]) == 2
    _one_line_error(capsys, "both choose tasks")
    assert [t.name for t in resolve_tasks("geometry")] == [
        "button-press-topdown",
        "peg-insert-side",
        "drawer-open",
    ]


@pytest.mark.parametrize("field", ["images", "state"])
def test_a_non_finite_observation_is_refused_naming_the_field(field):
    model = guided("all")
    obs = random_observation(model.config)
    getattr(obs, field)[0].view(-1)[5] = float("nan") if field == "images" else float("inf")
    with pytest.raises(UserError, match=f"observation.{field} holds NaN or infinite values"):
        model.sample_actions(obs)


def test_inspect_refuses_a_checkpoint_with_a_nan_weight_and_non_finite_actions(tmp_path, capsys):
    model = guided("all")
    with torch.no_grad():
        model.action_out_proj.weight[0, 0] = float("nan")
    save_checkpoint(tmp_path / "nan.safetensors", model)
    assert main(["inspect", "--ckpt", str(tmp_path / "nan.safetensors")]) == 2
    _one_line_error(capsys, "nan.safetensors tensor action_out_proj.weight holds NaN")
    with torch.no_grad():  # finite weights whose actions overflow float32
        model.action_out_proj.weight.fill_(3e38)
    save_checkpoint(tmp_path / "huge.safetensors", model)
    assert main(["inspect", "--ckpt", str(tmp_path / "huge.safetensors")]) == 2
    _one_line_error(capsys, "the action chunk", "holds NaN or infinite values")
