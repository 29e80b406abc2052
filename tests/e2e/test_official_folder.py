"""Every command line opens an official GuidedVLA checkpoint folder (the reference fixture's weights and config,
a SentencePiece tokenizer trained offline, openpi norm stats) on a LIBERO-layout dataset written by the
project's writer, and shows the object heads where the official loss supervises them: in the origin attention
`expert.{l}.attn`, the depth heads in the branch `expert.{l}.branch`."""

import json

import numpy as np
import pytest

from guidedvla import cli
from probes import extract
from probes.cli import probe_main
from tests.e2e.builders import official_folder, synthetic_dataset
from tests.helpers import sentencepiece_model
from workbench import analysis, app
from workbench.state import View

OFFICIAL = "guidedvla_official_a"
GUIDED = (2, 3, 4, 5)  # the fixture's guided layers (its config.json)
LENGTH = 3  # frames per episode: the fixture model is tiny but reads 3 x 224 px


@pytest.fixture(scope="module")
def official(fixtures_dir, tmp_path_factory):
    """(dataset, folder with tokenizer.model, the same folder without one, that tokenizer's path)."""
    root = tmp_path_factory.mktemp("official")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH, libero=True)
    folder = official_folder(root / "official", fixtures_dir / OFFICIAL, data)
    bare = official_folder(root / "bare", fixtures_dir / OFFICIAL, data, tokenizer=False)
    return data, folder, bare, folder / "tokenizer.model"


def table_rows(text: str) -> list[tuple[int, str, int, str]]:
    """(layer, path, head, group) of each row of `guidedvla inspect`'s head table."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:4] == ["layer", "path", "head", "group"])
    rows = []
    for line in lines[start + 1 :]:
        cells = line.split()
        if not cells or not cells[0].isdigit():
            break
        rows.append((int(cells[0]), cells[1], int(cells[2]), cells[3]))
    return rows


def test_inspect_opens_an_official_folder_with_object_heads_in_the_origin_and_depth_in_the_branch(
    official, capsys
):
    data, _, bare, tokenizer = official
    # no tokenizer: the model still loads for a capture on a random observation (no data is read)
    assert cli.main(["inspect", "--ckpt", str(bare)]) == 0
    rows = table_rows(capsys.readouterr().out)
    for layer in GUIDED:
        assert {(h, g) for lay, p, h, g in rows if lay == layer and p == "attn"} == {
            (0, "object"), (1, "object"), (2, "free"), (3, "free"), (6, "skill"), (7, "skill")
        }
        assert {(h, g) for lay, p, h, g in rows if lay == layer and p == "branch"} == {(4, "depth"), (5, "depth")}
    # --tokenizer PATH: a dataset frame through the official serving pipeline
    assert cli.main(["inspect", "--ckpt", str(bare), "--tokenizer", str(tokenizer), "--data", str(data)]) == 0
    out = capsys.readouterr().out
    assert "episode 0 frame 0: 'pick up the black bowl" in out and table_rows(out) == rows


def test_probe_report_on_an_official_folder_measures_the_object_heads_in_the_origin_attention(
    official, tmp_path, capsys
):
    data, _, bare, tokenizer = official
    args = ["report", "--ckpt", str(bare), "--data", str(data), "--capture-steps", "first", "--quiet"]
    assert probe_main([*args, "--out", str(tmp_path / "without")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: official GuidedVLA checkpoint {bare} cannot read data: no PaliGemma tokenizer")
    assert "--tokenizer PATH" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1

    # the issue-19 sections, light: the head scan (a branch in every layer, over 3 x 224 px) has its own test at
    # one denoising step below; gradient x input of one step (IG's 3 x 8 gradients through SigLIP at 224 px took
    # 157 s here); a small SAE
    light = ["--headscan", "off", "--attribution", "gxi", "--attribution-mode", "step"]
    light += ["--sae-width", "16", "--sae-k", "2", "--sae-steps", "50"]
    assert probe_main([*args, *light, "--tokenizer", str(tokenizer), "--out", str(tmp_path / "report")]) == 0
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    attribution, sae = results["models"]["A"]["attribution"], results["models"]["A"]["sae"]
    assert attribution["randomisation"]["verdict"] and set(attribution["frames"][0]["totals"]) >= {"language"}
    assert sae["place"].startswith("skill.") and sae["fm_loss"]["sae"] > 0
    grounding = results["models"]["A"]["grounding"]
    places = {(r["layer"], r["head"]): r["place"] for r in grounding["per_head"] if r["group"] == "object"}
    assert {(layer, h): f"expert.{layer}.attn" for layer in GUIDED for h in (0, 1)}.items() <= places.items()
    assert grounding["object"]["heads"] == [0, 1] and grounding["object"]["layers"] == list(GUIDED)
    per_layer = {r["layer"]: r["places"] for r in grounding["per_layer"]}
    assert all(per_layer[layer] == [f"expert.{layer}.attn", f"expert.{layer}.branch"] for layer in GUIDED)


def test_the_head_scan_knocks_out_the_official_branch_heads_one_by_one(official, tmp_path):
    """Mode pi0 on an official checkpoint (a branch in every expert layer): one cell per branch head, and each
    group's cell over the guided layers; one frame at one denoising step keeps it cheap."""
    from probes.headscan import scan
    from sessions import Session

    data, folder, _, _ = official
    session = Session.open(tmp_path / "session", create=True)
    model = extract.load_model(session, folder)
    frames = extract.open_frames(data, model)
    result = scan(model, frames, session, episodes=[0], stride=LENGTH, num_steps=1, mode="pi0", workers=0)
    depth, heads = model.config.expert.depth, model.config.expert.num_heads
    assert result["frames"] == 1 and len(result["rows"]) == depth * heads
    assert {g["group"] for g in result["groups"]} >= {"object", "depth"}
    assert all(np.isfinite(r["to_original"]["mean"]) for r in result["rows"])
    assert max(r["to_original"]["mean"] for r in result["rows"]) > 0  # a branch head the chunk reads


def test_the_workbench_opens_an_official_folder_with_its_overlays_on_the_supervised_heads(official, tmp_path):
    """`guidedvla-workbench --ckpt FOLDER --data DIR` with the tokenizer beside the weights: the episode's
    analysis completes, the object heads 0, 1 are recorded from the origin, the depth heads from the branch,
    and the object, depth and what-if panels draw from the record (the depth overlay reads DA3's patch grid)."""
    data, folder, _, _ = official
    args = app.build_parser().parse_args(
        ["--ckpt", str(folder), "--data", str(data), "--port", "0", "--session", str(tmp_path / "session")]
    )
    wb = app.launch(args)
    try:
        assert wb.worker.wait_idle(300) and wb.record_complete(0, 0)
        rec, handle = wb.record(0, 0), wb.models[0]
        assert rec.layers == list(GUIDED) and handle.heads("object") == (0, 1)
        for i, layer in enumerate(rec.layers):
            assert [rec.places[i][h] for h in (0, 1)] == [f"expert.{layer}.attn"] * 2
            assert [rec.places[i][h] for h in (4, 5)] == [f"expert.{layer}.branch"] * 2
        assert rec.depth_attn.shape[-1] == 16  # DA3's 16 x 16 patches merged 4 x 4
        H, W = wb.episode(0).cameras["front"].shape[1:3]
        for group, cameras in (("object", (0, 1)), ("depth", (0,))):
            for cam in cameras:
                heat = wb.renderer.heat(0, cam, View(group=group))
                assert heat is not None and heat.shape == (H, W) and heat.max() > 0, (group, cam)
        # a what-if chunk in the dataset's 7 LIBERO action dims, the delta dims added to the frame's state
        chunk = analysis.sample(handle, 0, [1])
        np.testing.assert_allclose(chunk, rec.actions[1:2], rtol=1e-4, atol=1e-5)
        assert chunk.shape == (1, 50, 7)
    finally:
        wb.close()
        wb.server.stop()


def test_eval_refuses_an_official_libero_checkpoint_before_any_simulator_starts(official, tmp_path, capsys):
    _, folder, _, _ = official
    assert cli.main(["eval", "--ckpt", str(folder), "--tasks", "push", "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "reads 8 state dims and writes 7 action dims" in err and "LIBERO policy" in err
    assert not (tmp_path / "r.json").exists()


def test_the_model_cache_keeps_one_model_per_checkpoint_and_tokenizer(official, tmp_path):
    _, _, bare, tokenizer = official
    other = tmp_path / "other.model"
    other.write_bytes(sentencepiece_model(40))  # fewer pieces than the one beside the weights
    first = extract.load_model(None, bare, tokenizer)
    assert extract.load_model(None, bare, tokenizer) is first
    second = extract.load_model(None, bare, other)
    assert second is not first
    vocab = [json.loads(extract.model_extras(m)["processor"])["tokenizer"] for m in (first, second)]
    assert vocab[0] != vocab[1]
