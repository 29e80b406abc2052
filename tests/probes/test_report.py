"""The scripted probe report and the console scripts, end to end on a tiny dataset written to disk."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from guidedvla.checkpoint import save_checkpoint
from probes.cli import probe_main, sweep_main
from probes.report import build_report
from sessions import Session
from tests.fixture_paths import REPO
from tests.helpers import guided, perturb_weights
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
    )
    on_disk = json.loads((root / "out" / "results.json").read_text())
    assert on_disk["models"]["A"]["grounding"] == json.loads(json.dumps(results["models"]["A"]["grounding"]))
    top, per_model = documented_keys()
    assert {"schema", "models.A", "sweeps"} <= top and {
        "grounding.per_head",
        "skill_probe",
    } <= per_model
    for key, root_node in [(k, on_disk) for k in top] + [(k, on_disk["models"]["A"]) for k in per_model]:
        node = root_node
        for part in key.split("."):
            assert part in node, f"documented key {key!r} missing from results.json"
            node = node[part]
    assert on_disk["models"]["A"]["checkpoint"]["variant"] == "all"
    assert on_disk["models"]["B"]["checkpoint"]["variant"] == "mixture"
    assert on_disk["models"]["A"]["keyframes"] == {"episode": 1, "frames": [0, 1, 2, 3, 4, 5, 6]}
    assert [r["level"] for r in on_disk["sweeps"]["object-finetune"]] == [0.5]
    html = (root / "out" / "report.html").read_text()
    figures = [*on_disk["models"]["A"]["figures"].values(), *on_disk["models"]["B"]["figures"].values()]
    figures += list(on_disk["figures"]["sweeps"].values())
    assert len(figures) == 9 and all((root / "out" / f).stat().st_size > 1000 for f in figures)
    sources = re.findall(r'(?:src|href)="([^"]*)"', html)
    # self-contained: every image is inline, nothing is fetched
    assert len(sources) == 9 and all(s.startswith("data:image/png;base64,") for s in sources)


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
