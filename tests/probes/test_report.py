"""The scripted probe report and the console scripts, end to end on a tiny dataset written to disk."""

from __future__ import annotations

import html
import json
import math
import re
import subprocess
import sys

import pytest

from guidedvla.checkpoint import save_checkpoint
from guidedvla.model import Pi0Model
from probes.cli import probe_main, sweep_main
from probes.report import Sections, build_report
from sessions import Session
from tests.fixture_paths import REPO
from tests.helpers import MINI, guided, perturb_weights
from tests.probes.test_probes import write_dataset


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    data = write_dataset(root / "data", episodes=3, length=7)
    ours = guided("all")
    perturb_weights(ours)
    save_checkpoint(root / "guidedvla.safetensors", ours)
    mixture = guided("mixture")
    perturb_weights(mixture, seed=5)
    save_checkpoint(root / "mixture.safetensors", mixture)
    return root, data


def documented_keys() -> tuple[set[str], set[str]]:
    """Keys named in the first column of the README's results.json tables: (top level, per model)."""
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Probe reports: `results.json`") :].split("\n## ")[0]
    top, per_model = section.split("Per model")
    return tuple(set(re.findall(r"^\| `([a-z_.AB]+)`", t, flags=re.M)) for t in (top, per_model))


# the issue-19 sections, light enough for CI: one scanned frame per episode, IG of one denoise step
LIGHT = Sections(headscan_stride=7, attribution_frames=(1, 5), attribution_mode="step", attribution_ig_steps=8,
                 sae_width=16, sae_k=2, sae_steps=50)  # fmt: skip


def numbers(node):
    """Every number in a JSON tree."""
    if isinstance(node, dict):
        return [x for v in node.values() for x in numbers(v)]
    if isinstance(node, list):
        return [x for v in node for x in numbers(v)]
    return [node] if isinstance(node, int | float) and not isinstance(node, bool) else []


def test_report_writes_html_figures_and_the_documented_keys(setup):
    root, data = setup
    session = Session.open(root / "out" / "session", create=True)
    cell = session.cell("object-finetune", {"level": 0.5, "checkpoint": "x"})
    assert cell.claim()
    cell.finish(
        {
            "factor": "object",
            "mode": "finetune",
            "level": 0.5,
            "success": 0.6,
            "successes": 6,
            "episodes": 10,
            "ci": [0.31, 0.83],
            "quality": {"value": 0.48, "metric": "object mass in mask"},
        }
    )
    results = build_report(
        root / "guidedvla.safetensors",
        data,
        root / "out",
        compare=root / "mixture.safetensors",
        keyframe_episode=1,
        progress=False,
        sections=LIGHT,
    )
    on_disk = json.loads((root / "out" / "results.json").read_text())
    assert on_disk["models"]["A"]["grounding"] == json.loads(json.dumps(results["models"]["A"]["grounding"]))
    top, per_model = documented_keys()
    assert {"schema", "models.A", "sweeps"} <= top and {
        "grounding.per_head",
        "skill_probe",
        "headscan.rows",
        "attribution.randomisation",
        "sae.fm_loss",
    } <= per_model
    for key, root_node in [(k, on_disk) for k in top] + [(k, on_disk["models"]["A"]) for k in per_model]:
        node = root_node
        for part in key.split("."):
            assert part in node, f"documented key {key!r} missing from results.json"
            node = node[part]
    assert all(math.isfinite(x) for x in numbers(on_disk))
    assert on_disk["models"]["A"]["checkpoint"]["variant"] == "all"
    assert on_disk["models"]["B"]["checkpoint"]["variant"] == "mixture"
    assert on_disk["models"]["A"]["keyframes"] == {"episode": 1, "frames": [0, 1, 2, 3, 4, 5, 6]}
    assert [r["level"] for r in on_disk["sweeps"]["object-finetune"]] == [0.5]
    page = (root / "out" / "report.html").read_text()
    figures = [*on_disk["models"]["A"]["figures"].values(), *on_disk["models"]["B"]["figures"].values()]
    figures += list(on_disk["figures"]["sweeps"].values())
    assert len(figures) == 13 and all((root / "out" / f).stat().st_size > 1000 for f in figures)
    sources = re.findall(r'(?:src|href)="([^"]*)"', page)
    # self-contained: every image is inline, nothing is fetched
    assert len(sources) == 13 and all(s.startswith("data:image/png;base64,") for s in sources)
    assert page.count("every head (64)") == 2 and page.count("<h3>Causal head scan (zero knockout") == 2
    for m in on_disk["models"].values():
        scan, attribution, sae = m["headscan"], m["attribution"], m["sae"]
        # the head scan: every head of the 8 x 8 expert, ranked, on the report's own episodes, one frame each
        assert scan["episodes"] == [0, 1, 2] and scan["frames"] == 3 and len(scan["rows"]) == 64
        ranked = [r["to_original"]["mean"] for r in scan["rows"]]
        assert ranked == sorted(ranked, reverse=True) and ranked[0] > 0
        assert all(r["to_original"]["ci95"][0] <= r["to_original"]["mean"] <= r["to_original"]["ci95"][1]
                   for r in scan["rows"])  # fmt: skip
        assert {g["group"] for g in scan["groups"]} == {"object", "skill", "depth", "free"}
        assert (root / "out" / scan["folder"] / "headscan.json").is_file()
        # attribution: the two frames asked for, a total per camera, language and state, the check's verdict
        assert [f["frame"] for f in attribution["frames"]] == [1, 5] and attribution["episode"] == 1
        assert set(attribution["frames"][0]["totals"]) == {"image/front", "image/wrist", "language", "state"}
        assert len(attribution["frames"][0]["top_tokens"]) == 5
        check = attribution["randomisation"]
        assert check["passed"] == (check["random"] < check["control"])
        assert check["verdict"].startswith("Model randomisation: ") and html.escape(check["verdict"]) in page
        assert (root / "out" / attribution["folder"] / "attribution.json").is_file()
        # the SAE on the skill heads of the last guided layer, from the report's records (3 episodes x 7 frames x
        # 10 steps), with the labels this dataset has
        assert sae["place"] == "skill.5" and sae["tokens"]["train"] + sae["tokens"]["test"] == 3 * 7 * 10
        assert 0 < sae["variance_explained"]["train"] <= 1 and sae["dead"]["training"] <= 16
        assert set(sae["top_features"]) == {"skill", "object_mass"}  # one task: no task correlation, said so
        assert sae["missing"] == {"task": "one task only ('push the bright square'), so no task correlation"}
        assert all(1 <= len(rows) <= 5 for rows in sae["top_features"].values())
        assert (root / "out" / sae["folder"] / "sae.safetensors").is_file()
    assert (
        page.count("<h3>Attribution (ig, step)") == 2 and page.count("<h3>Sparse autoencoder on skill.5") == 2
    )
    assert (
        page.count(
            "one task only (&#x27;push the bright square&#x27;), so no task correlation: the SAE&#x27;s"
        )
        == 2
    )


def test_probe_cli_prints_a_user_error_in_one_line(setup, capsys, tmp_path):
    root, data = setup
    rc = probe_main(
        [
            "report",
            "--ckpt",
            str(tmp_path / "missing.safetensors"),
            "--data",
            str(data),
            "--out",
            str(tmp_path / "o"),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error: ") and "does not exist" in err and "\n" not in err
    rc = probe_main(
        [
            "extract",
            "--ckpt",
            str(root / "guidedvla.safetensors"),
            "--data",
            str(data),
            "--session",
            str(tmp_path / "s"),
            "--episodes",
            "5",
            "--quiet",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "episode 5 is out of range" in err and "\n" not in err


def test_sweep_script_rejects_bad_levels_without_a_traceback(setup, tmp_path):
    root, data = setup
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from probes.cli import sweep_main; sys.exit(sweep_main())",
            "object",
            "--ckpt",
            str(root / "guidedvla.safetensors"),
            "--data",
            str(data),
            "--levels",
            "0.5,2",
            "--session",
            str(tmp_path / "s"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("error: sweep levels must be") and sweep_main is not None


def test_a_step_the_extraction_does_not_record_is_refused_before_any_work(setup, tmp_path, capsys):
    root, data = setup
    common = ["report", "--ckpt", str(root / "guidedvla.safetensors"), "--data", str(data)]
    for extra, words in (
        (["--step", "foo"], "must be first, mean or a denoising step index"),
        (["--step", "3", "--capture-steps", "first"], "drop --capture-steps first"),
        (["--step", "12"], "past the 10 denoising steps"),
    ):
        assert probe_main([*common, "--out", str(tmp_path / "out"), *extra, "--quiet"]) == 2
        assert words in capsys.readouterr().err
    assert not (tmp_path / "out" / "session" / "cache").exists()  # nothing was extracted


def test_report_sections_refuse_bad_flags_before_any_work_and_off_drops_them(setup, tmp_path, capsys):
    root, data = setup
    common = ["report", "--ckpt", str(root / "guidedvla.safetensors"), "--data", str(data), "--quiet"]
    for extra, words in (
        (["--headscan", "off", "--headscan-stride", "3"], "--headscan-stride configures the section that "
         "--headscan off leaves out; drop one of them"),
        (["--headscan-top-k", "2"], "--headscan-top-k and --headscan-scenes go together: pass both, or neither"),
        (["--attribution", "off", "--attribution-frames", "1"], "--attribution-frames configures the section"),
        (["--attribution-frames", "1,x"], "--attribution-frames '1,x' must be frame indices like 10,40"),
        (["--attribution-frames", "2,7"], "--attribution-frames 7 is out of range: keyframe episode 0 has frames"),
        (["--sae-place", "off", "--sae-k", "2"], "--sae-k configures the section that --sae-place off leaves out"),
        (["--sae-k", "9", "--sae-width", "8"], "--sae-k 9 must lie in 1..--sae-width (8)"),
        (["--sae-place", "expert.99.residual"], "expert layer 99 is not among the model's layers 0..7"),
    ):  # fmt: skip
        assert probe_main([*common, "--out", str(tmp_path / "bad"), *extra]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and words in err and "\n" not in err, (extra, err)
    assert not (tmp_path / "bad" / "session" / "cache").exists()  # refused before any extraction
    # what a section asks of the compared checkpoint B is checked before A's extraction too
    save_checkpoint(tmp_path / "pi0.safetensors", Pi0Model(MINI).eval())
    compare = ["--compare", str(tmp_path / "pi0.safetensors"), "--headscan", "pi0"]
    assert probe_main([*common, "--out", str(tmp_path / "bad"), *compare]) == 2
    assert "this checkpoint has none (a plain" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "session" / "cache").exists()
    # every section off: the report is the attention-map one (the records read back from the first test's session)
    off = [
        "--headscan",
        "off",
        "--attribution",
        "off",
        "--sae-place",
        "off",
        "--session",
        str(root / "out" / "session"),
    ]
    assert probe_main([*common, "--out", str(tmp_path / "off"), *off]) == 0
    model = json.loads((tmp_path / "off" / "results.json").read_text())["models"]["A"]
    assert not {"headscan", "attribution", "sae"} & set(model) and set(model["figures"]) == {
        "heads", "tsne", "skills", "keyframes"
    }  # fmt: skip
    page = (tmp_path / "off" / "report.html").read_text()
    assert (
        "Causal head scan" not in page
        and "Model randomisation" not in page
        and "Sparse autoencoder" not in page
    )
    assert not list((tmp_path / "off").glob("*_A"))  # no section folders
