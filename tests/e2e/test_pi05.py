"""pi0.5 through every user-facing command: tiny pi0.5 checkpoints (guided "all" and plain) trained by `guidedvla
train` on expert episodes of the built-in suite, then `guidedvla inspect`, `guidedvla-probe report`, `guidedvla
eval` and `guidedvla-workbench` in real headless Chromium on them. pi0.5 has no state token (its state is text in
the prompt): every row the commands read is an action query."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from guidedvla import cli
from guidedvla.capture import Capture, place
from guidedvla.commands import inspect
from probes import extract
from probes.cli import probe_main
from sessions import Session
from tests.e2e import browser
from tests.e2e.builders import pi05_checkpoints, suite_dataset

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "e2e-pi05"


@pytest.fixture(scope="module")
def pi05(tmp_path_factory):
    """(dataset, guided checkpoint, plain checkpoint): two `push` episodes of the suite, tiny pi0.5 on them."""
    root = tmp_path_factory.mktemp("pi05")
    data = suite_dataset(root / "data")
    guided, plain = pi05_checkpoints(root / "ckpt", data)
    return data, guided, plain


def head_table(text: str) -> tuple[list[str], list[dict[str, str]]]:
    """The columns of `guidedvla inspect`'s head table and its rows as {column: cell} (empty cells left out)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:4] == ["layer", "path", "head", "group"])
    columns, rows = lines[start].split(), []
    for line in lines[start + 1 :]:
        if not line.split() or not line.split()[0].isdigit():
            break
        cells = [line[9 * i : 9 * i + 7].strip() for i in range(len(columns))]  # 7 wide, 2 apart
        rows.append({c: v for c, v in zip(columns, cells, strict=True) if v})
    return columns, rows


def test_inspect_on_a_tiny_pi05_prints_the_action_queries_attention_with_no_state_column(pi05, capsys):
    data, guided, plain = pi05
    model = extract.load_model(None, guided)
    for ckpt, layers in ((guided, set(model.guided_layers)), (plain, set(range(model.config.expert.depth)))):
        assert cli.main(["inspect", "--ckpt", str(ckpt), "--data", str(data), "--frame", "0"]) == 0
        out = capsys.readouterr().out
        assert "State: " in out.splitlines()[0]  # the prompt carries the discretised state
        columns, rows = head_table(out)
        assert "state" not in columns and {int(r["layer"]) for r in rows} == layers
        # an action query's attention over every key block it can reach: cameras, language, actions (no state)
        for r in (r for r in rows if "lang" in r):
            total = sum(float(v) for c, v in r.items() if c.startswith("cam") or c in ("lang", "actions"))
            assert total == pytest.approx(1.0, abs=3e-3), r

    # the numbers are the action queries' own: the table of a capture against the capture's action rows
    obs = extract.collate(extract.open_frames(data, model), [0]).observation
    with torch.no_grad():
        _, trace = model.sample_actions(obs, capture=Capture(heads="all"))
    layout = model.key_layout()
    record = trace.first
    for row in (r for r in inspect.head_table(model, record) if "lang" in r):
        where = place(row["layer"], row["path"])
        h = record.heads[f"{where}.pattern"].index(row["head"])
        probs = record.get(where, "pattern")[0, h, layout.action_rows]  # [action query, key]
        assert row["actions"] == pytest.approx(float(probs[:, layout.actions].sum(-1).mean()), abs=1e-6)
        assert row["cam0"] == pytest.approx(float(probs[:, layout.camera(0)].sum(-1).mean()), abs=1e-6)


def test_probe_report_on_a_tiny_pi05_reads_the_action_queries_as_its_record_rows(pi05, tmp_path):
    """results.json has the grounding and skill sections, and the cached record the report read holds, for the
    first frame, the object heads' attention averaged over exactly the 50 action queries of a direct capture."""
    data, guided, plain = pi05
    out = tmp_path / "report"
    args = ["report", "--ckpt", str(guided), "--compare", str(plain), "--data", str(data), "--out", str(out)]
    light = [
        "--headscan-stride",
        "40",
        "--attribution-ig-steps",
        "8",
        "--sae-width",
        "16",
        "--sae-steps",
        "50",
    ]
    assert probe_main([*args, *light, "--capture-steps", "first", "--quiet"]) == 0
    results = json.loads((out / "results.json").read_text())
    model_a = results["models"]["A"]
    # the issue-19 sections on a model with no state token: no state part in the attribution
    assert model_a["headscan"]["rows"] and "state" not in model_a["attribution"]["frames"][0]["totals"]
    assert model_a["sae"]["variance_explained"]["train"] > 0
    assert model_a["grounding"]["object"]["heads"] == [0, 1] and model_a["grounding"]["per_head"]
    assert model_a["skill_probe"]["rows"] and model_a["skill_head"]["frames"] > 0
    assert results["models"]["B"]["grounding"]["per_group"]

    model = extract.load_model(None, guided)
    frames = extract.open_frames(data, model)
    spec = extract.ExtractSpec(steps="first", seed=results["extraction"]["seed"])
    record = extract.extract_episode(model, frames, 0, Session.open(results["session"]), spec)
    layout = model.key_layout()
    assert not layout.state_token and layout.action_rows == slice(0, model.config.action_horizon)
    assert record.argmax.shape[-1] == model.config.action_horizon

    obs = extract.collate(frames, [0]).observation
    noise = extract.batch_noise(model, spec.seed, 0, [0])
    with torch.no_grad():
        _, trace = model.sample_actions(obs, noise=noise, capture=Capture(heads="object"))
    pattern, layers, heads = trace.first.stack("pattern")  # [layer, batch, head, query, key]
    direct = pattern[:, 0, :, layout.action_rows, layout.images].float().mean(-2)  # [layer, head, V*P]
    rows = record.rows(layers)
    recorded = record.attn[0, 0][rows][:, list(heads)].reshape(direct.shape)
    # stored as float16; a mean over the 49 queries after row 0 (a state row in pi0) differs by up to 1.6% here
    np.testing.assert_allclose(recorded.astype(np.float32), direct.numpy(), rtol=2e-3, atol=1e-5)


def test_integrated_gradients_of_a_tiny_pi05_are_complete_with_the_state_read_as_text(pi05, tmp_path, capsys):
    """pi0.5 reads its state as instruction tokens: the attribution has no state part (its gradient never reached
    the continuous state) and is still complete: the parts sum to f(x) - f(baseline)."""
    data, guided, _ = pi05
    out = tmp_path / "attribution"
    args = ["attribute", "--ckpt", str(guided), "--data", str(data), "--episode", "0", "--frame", "1"]
    assert probe_main([*args, "--method", "ig", "--ig-steps", "16", "--mode", "step", "--out", str(out)]) == 0
    (row,) = json.loads((out / "attribution.json").read_text())["frames"]
    assert set(row["totals"]) == {"image/front", "image/wrist", "language"}
    assert row["completeness_error"] < 0.01, row
    assert "completeness: sum" in capsys.readouterr().out


def test_eval_rolls_out_a_tiny_pi05_on_the_built_in_suite(pi05, tmp_path):
    _, guided, _ = pi05
    out = tmp_path / "results.json"
    args = ["eval", "--ckpt", str(guided), "--tasks", "push", "--episodes", "1", "--workers", "1"]
    assert cli.main([*args, "--max-steps", "6", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert [(e["task"], e["steps"]) for e in results["episodes"]] == [("push", 6)]


@pytest.mark.e2e
def test_the_workbench_on_a_tiny_pi05_in_the_browser(pi05, tmp_path):
    """Opens with an overlay, a scrub changes it, the linear skill probe and a what-if run; no page error."""
    if not Path(browser.CHROMIUM).exists():
        pytest.fail(f"{browser.CHROMIUM} is missing; run scripts/setup.sh (it installs Debian's chromium)")
    data, guided, _ = pi05
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    args = ["--ckpt", str(guided), "--data", str(data), "--session", str(tmp_path / "session")]
    errors: list[str] = []
    with (
        browser.serve(args, log=ARTIFACTS / "app.log") as url,
        browser.chromium(tmp_path / "chromium") as page,
    ):
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        browser.wait_text(page, "frame 0 / ", timeout=60)
        browser.wait_text(page, "guided05: analysed", timeout=60)
        before = browser.image_src(page, "front · guided05")
        browser.step_slider(page, "Frame", 3)
        browser.wait_text(page, "frame 3 / ")
        page.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=before)
        page.screenshot(path=ARTIFACTS / "pi05_scrubbed.png")

        browser.click_tab(page, "Skill")
        browser.click_button(page, "Run linear skill probe")
        browser.wait_text(page, "linear skill probe done", timeout=60)
        assert "paper f-bar" in page.inner_text("body")

        browser.click_tab(page, "What if")
        browser.select(page, "Zero head group", "object")
        browser.click_button(page, "Recompute action chunk")
        browser.wait_text(page, "edits: ScaleHeads")
        page.screenshot(path=ARTIFACTS / "pi05_whatif.png")
    assert errors == []
    assert "Traceback" not in (ARTIFACTS / "app.log").read_text()
