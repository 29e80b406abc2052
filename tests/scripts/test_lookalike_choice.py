"""scripts/lookalike_choice.py: one real closed-loop episode of the shipped pi0 on a look-alike task."""

import importlib.util
import re

from tests.fixture_paths import REPO

SCRIPT = REPO / "scripts" / "lookalike_choice.py"


def test_one_episode_reports_the_closest_approach_to_every_puck(capsys):
    spec = importlib.util.spec_from_file_location("lookalike_choice", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["demo:pi0", "--task", "push", "--episodes", "1", "--replan-every", "25"]) == 0
    line, summary = capsys.readouterr().out.strip().splitlines()
    m = re.fullmatch(
        r"seed 100000: (success|fail   ) nearest=(\S+) +obj=([\d.]+) lookalike0=([\d.]+) lookalike1=([\d.]+)",
        line,
    )
    assert m, line
    dists = {"obj": float(m[3]), "lookalike0": float(m[4]), "lookalike1": float(m[5])}
    assert m[2] == min(dists, key=dists.get) and all(0 <= d < 1.0 for d in dists.values())
    assert re.fullmatch(
        r"push: closest to the named puck in [01]/1 episodes; [01] of the [01] failures .*", summary
    )
