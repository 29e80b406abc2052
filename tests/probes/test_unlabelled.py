"""The probe report and the sweeps on datasets without our annotation columns (a plain LeRobot dataset: no object
masks, skill ids, depth or suite vocabulary; and the partial cases, masks without skill ids and skill ids without
masks): each section that needs a label is one sentence naming the missing column, the head ranking falls back to
label-free measures and says so, and a sweep whose quality needs a column refuses before any work."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from probes.cli import probe_main, sweep_main
from probes.report import Sections, build_report
from tests.e2e.builders import checkpoints, synthetic_dataset

NO_MASKS = "no object masks in this dataset (observation.object_mask.front, observation.object_mask.wrist)"
NO_SKILL = "no skill ids in this dataset (observation.skill_id)"
NO_DEPTH = "no depth in this dataset (observation.depth)"
TYPES = ("image", "language", "state", "action")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return checkpoints(tmp_path_factory.mktemp("ckpt"))  # (guided "all" with a skill head, plain pi0)


def dataset(tmp_path, annotations):
    return synthetic_dataset(tmp_path / "data", episodes=3, length=6, annotations=annotations)


# the issue-19 sections, light (one scanned frame per episode, IG of one step, a small SAE): they need no labels
# but the SAE's correlations, which these tests check are left out and said so
LIGHT = Sections(headscan_stride=7, attribution_frames=(1,), attribution_mode="step", attribution_ig_steps=8,
                 sae_width=16, sae_k=2, sae_steps=50)  # fmt: skip
SAE_ONLY = Sections(headscan=None, attribution=None, sae_width=16, sae_k=2, sae_steps=50)
OFF = ["--headscan", "off", "--attribution", "off", "--sae-place", "off"]


def test_report_without_annotations_names_the_columns_and_ranks_heads_without_labels(ckpts, tmp_path, capsys):
    guided, pi0 = ckpts
    data = dataset(tmp_path, False)
    results = build_report(guided, data, tmp_path / "out", compare=pi0, progress=False, sections=LIGHT)
    on_disk = json.loads((tmp_path / "out" / "results.json").read_text())
    json.dumps(on_disk, allow_nan=False)  # every number finite: no NaN standing in for a missing label
    html = (tmp_path / "out" / "report.html").read_text()
    for model in results["models"].values():
        assert model["missing"] == {"object": NO_MASKS, "skill": NO_SKILL, "depth": NO_DEPTH}
        assert model["grounding"] == {"missing": NO_MASKS}
        assert model["skill_probe"] == {"missing": NO_SKILL}
        ranking = model["head_ranking"]
        assert ranking["by"] == "attention entropy over the joint keys, lowest first"
        assert ranking["because"] == NO_MASKS
        heads = model["attention"]["per_head"]
        entropies = [row["entropy"] for row in heads]
        assert entropies == sorted(entropies) and [r["entropy"] for r in ranking["top"]] == entropies[:5]
        # 8 heads of 8 layers: every head that attends the joint keys (depth heads of guided layers do not)
        assert len(heads) >= 8 * 6 and {r["group"] for r in heads} >= {"object", "skill", "free"}
        for row in heads:
            masses = [row[f"mass_{t}"] for t in TYPES]
            assert all(0.0 <= m <= 1.0 for m in masses) and math.isclose(sum(masses), 1.0, abs_tol=1e-4)
            # the per-camera masses (from the image-patch record) add up to the image-token mass
            assert set(row["mass_camera"]) == {"front", "wrist"}
            assert math.isclose(sum(row["mass_camera"].values()), row["mass_image"], abs_tol=5e-3)
            # 2 cameras x 16 patches + 48 prompt tokens + state + 10 actions keys at most
            assert 0.0 < row["entropy"] <= math.log(2 * 16 + 48 + 1 + 10)
        assert [g["group"] for g in model["attention"]["per_group"]][:2] == ["object", "skill"]
        assert (tmp_path / "out" / model["figures"]["heads"]).stat().st_size > 1000
        # the causal sections need no labels; the SAE's label correlations are left out with their sentences
        assert model["headscan"]["rows"] and model["attribution"]["frames"]
        assert model["sae"]["missing"]["skill"] == NO_SKILL and model["sae"]["missing"]["object"] == NO_MASKS
        assert "skill" not in model["sae"]["top_features"] and "object_mass" not in model["sae"]["top_features"]
    guided_model, pi0_model = results["models"]["A"], results["models"]["B"]
    assert guided_model["skill_head"] == {"missing": NO_SKILL}
    assert pi0_model["skill_head"] is None  # no skill head: nothing to score, no label involved
    # the skill head's distribution is drawn without labels; a model without one has no timeline to draw
    assert "skills" in guided_model["figures"] and "skills" not in pi0_model["figures"]
    assert len(set(entropies)) > 1
    for sentence in (
        f"{NO_MASKS}: object grounding needs them.",
        f"{NO_MASKS}: the ranking needs no labels.",
        f"{NO_SKILL}: the skill probes and the head&#x27;s score need them.",
        f"{NO_DEPTH}: the keyframes show no depth rows.",
    ):
        assert html.count(sentence) == 2, sentence
    assert "Heads ranked by attention entropy over the joint keys, lowest first" in html
    # the console script says the same in its summary line (reading the records back from the session)
    args = ["report", "--ckpt", str(guided), "--data", str(data), "--out", str(tmp_path / "cli"), "--quiet"]
    assert probe_main([*args, *OFF, "--session", str(tmp_path / "out" / "session")]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith(f"A all: {NO_MASKS}, heads ranked by attention entropy"), line


def test_report_with_masks_but_no_skill_ids(ckpts, tmp_path):
    guided, _ = ckpts
    data = dataset(tmp_path, ["mask"])
    model = build_report(guided, data, tmp_path / "out", progress=False, sections=SAE_ONLY)["models"]["A"]
    assert set(model["sae"]["missing"]) == {"skill"} and "object_mass" in model["sae"]["top_features"]
    assert model["missing"] == {"skill": NO_SKILL, "depth": NO_DEPTH}
    assert model["head_ranking"]["by"] == "object mass inside the mask, highest first"
    assert model["head_ranking"]["because"] is None
    masses = [row["mass"] for row in model["grounding"]["per_head"]]
    assert masses == sorted(masses, reverse=True) and model["grounding"]["frames"] == 18
    assert [r["mass"] for r in model["head_ranking"]["top"]] == masses[:5]
    assert model["skill_probe"] == model["skill_head"] == {"missing": NO_SKILL}
    assert model["attention"]["per_head"]  # the label-free measures are there beside the grounding


def test_report_with_skill_ids_but_no_masks(ckpts, tmp_path):
    guided, _ = ckpts
    data = dataset(tmp_path, ["skill"])
    model = build_report(guided, data, tmp_path / "out", progress=False, sections=SAE_ONLY)["models"]["A"]
    assert set(model["sae"]["missing"]) == {"object"} and "skill" in model["sae"]["top_features"]
    assert model["missing"] == {"object": NO_MASKS, "depth": NO_DEPTH}
    assert model["grounding"] == {"missing": NO_MASKS}
    assert model["head_ranking"]["because"] == NO_MASKS
    rows = model["skill_probe"]["rows"]
    assert rows[0]["features"] == "paper f-bar" and np.isfinite(rows[0]["logreg"]["accuracy"])
    assert 0.0 <= model["skill_head"]["soft_accuracy"] <= 1.0


@pytest.mark.parametrize(
    ("factor", "annotations", "sentence"),
    [
        ("object", ["skill", "depth"], NO_MASKS),
        ("skill", ["mask", "depth"], NO_SKILL),
        ("depth", ["mask", "skill"], NO_DEPTH),
        ("object", False, NO_MASKS),
    ],
)
def test_a_sweep_refuses_a_dataset_without_its_column_before_any_work(
    ckpts, tmp_path, capsys, factor, annotations, sentence
):
    guided, _ = ckpts
    data = dataset(tmp_path, annotations)
    session = tmp_path / "session"
    rc = sweep_main([factor, "--ckpt", str(guided), "--data", str(data), "--session", str(session)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith(f"error: the {factor} sweep cannot measure ") and sentence in err
    assert "\n" not in err and "Traceback" not in err
    assert not session.exists()  # refused before the session was opened: no cell, no model loaded
