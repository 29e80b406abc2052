"""The Head scan and Attribution tabs on a real viser server, real checkpoints, a real dataset and a real session:
a scan from the panel fills the heat map with the numbers `probes.headscan.scan` gives, a second one reads the
session's cells, a heat-map cell's numbers, pi0 mode refused on a plain pi0, the closed loop of the top head;
attribution overlays at each camera image's size, the token strip over the instruction's tokens, and bad input
told in one sentence with nothing run."""

from __future__ import annotations

import html

import numpy as np
import pytest

from probes import attribution as attr
from probes.headscan import scan
from tests.e2e import builders
from tests.e2e.builders import checkpoints, synthetic_dataset
from workbench.render import DISPLAY_SIZE

LENGTH = 6


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("scan-attr")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH)
    return root, data, checkpoints(root / "ckpt")


def page(setup, which: int, name: str):
    root, data, ckpts = setup
    wb = builders.open_workbench(data, [ckpts[which]], root / name)
    view = wb.attach(wb.server)  # the panels on the server's own handles: one view, driven without a browser
    assert view.wait_idle(120)
    return wb, view


@pytest.fixture(scope="module")
def ui(setup):
    wb, view = page(setup, 0, "session")
    yield view
    wb.close()
    wb.server.stop()


def click(ui, button) -> None:
    button.value = True  # a click: runs the button's handler
    assert ui.wait_idle(120)


def test_a_scan_fills_the_heat_map_with_the_scans_numbers_and_a_second_reads_the_cache(ui):
    panel, handle = ui.panels["headscan"], ui.models[0]
    panel.stride.value, panel.scope.value = 3, "this episode"
    ui.go_to(1, 2)
    click(ui, panel.run)
    first = panel.scanned
    assert first["episodes"] == [1] and first["frames"] == 2 and first["timing"]["cells_cached"] == 0
    cells = first["timing"]["cells_computed"]
    job = ui.jobs.jobs()[-1]  # its progress counted every knockout (cell x frame) of the scan
    assert job.title == "head scan (zero, every 3 frames)" and job.done == job.total == cells * 2
    assert f"head scan done: mode zero, 2 frames (stride 3) of episode 1: {cells} cells computed" in (
        panel.result.content
    )
    click(ui, panel.run)
    again = panel.scanned
    assert again["timing"] == {**again["timing"], "cells_computed": 0, "cells_cached": cells}
    assert f"0 cells computed, {cells} read from the session cache" in panel.result.content
    # the heat map holds what `scan` returns for the same frames (read from the same session)
    direct = scan(handle.model, handle.frames, ui.session, episodes=[1], mode="zero", stride=3)
    (heat,) = panel.plot.figure.data
    assert [list(row) for row in heat.z] == direct["matrix"]["to_original"]
    top = direct["rows"][0]
    assert np.asarray(heat.customdata)[top["layer"], top["head"], :2].astype(int).tolist() == [
        top["layer"],
        top["head"],
    ]
    assert f"| 1 | {top['layer']} | {top['head']} | {top['group']} | {top['to_original']['mean']:.4f} [" in (
        panel.tables.content
    )
    assert all(f"| {g['group']} |" in panel.tables.content for g in direct["groups"])
    # a cell as a click types it: its numbers; text that is not two numbers: one sentence
    panel.pick.value = f"{top['layer']}:{top['head']}"
    assert panel.details.content.startswith(
        f"**layer {top['layer']} head {top['head']}** ({top['group']} head)"
    )
    assert f"rank 1 of {len(direct['rows'])}" in panel.details.content
    panel.pick.value = "2;x"
    assert panel.details.content == "Head (layer:head) takes two whole numbers, e.g. 2:5"


def test_pi0_mode_is_refused_on_a_plain_pi0_and_the_top_head_rolls_out_paired_from_the_panel(setup):
    wb, ui = page(setup, 1, "pi0-session")
    try:
        panel = ui.panels["headscan"]
        assert panel.mode.options == ("zero", "mean") and "has none (a plain pi0)" in panel.mode.hint
        panel.mode.value = "pi0"  # what a crafted page can send
        jobs = len(ui.jobs.jobs())
        click(ui, panel.run)
        said = html.unescape(panel.result.content)
        assert said == "Knockout mode = 'pi0' is not a value this page offers (one of zero, mean)"
        # the closed loop: offered on the suite's tasks ("push"), refused before a scan
        assert panel.suite_error is None and not panel.closed.disabled
        click(ui, panel.closed)
        assert panel.closed_result.content.startswith("run the head scan first")
        assert len(ui.jobs.jobs()) == jobs  # nothing was run
        # after a scan: the top head in closed loop on one scene of "push" (2 env steps), paired with the original
        panel.mode.value, panel.stride.value = "zero", LENGTH
        click(ui, panel.run)
        panel.top_k.value, panel.scenes.value, panel.cells.value, panel.max_steps = 1, 1, "top", 2
        click(ui, panel.closed)
        (row,) = panel.loop["rows"]
        top = panel.scanned["rows"][0]
        assert (row["layer"], row["head"], row["scenes"]) == (top["layer"], top["head"], 1)
        said = panel.closed_result.content
        assert said.startswith(
            "closed loop done: 1 head and 0 head groups of the zero scan, 1 scene per task"
        )
        assert f"| layer {top['layer']} head {top['head']} ({top['group']}) | 1 |" in said
    finally:
        wb.close()
        wb.server.stop()


def test_attribution_overlays_fit_each_camera_and_the_strip_shows_the_instructions_tokens(ui):
    panel, handle = ui.panels["attribution"], ui.models[0]
    panel.method.value, panel.ig_steps.value, panel.steps.value, panel.dims.value = "ig", 4, "0:5", "0,2"
    ui.go_to(0, 4)
    click(ui, panel.run)
    text = panel.result.content
    assert text.startswith("attribution done: episode 0 frame 4, ig, target the sum of steps 0:5, dims 0,2")
    assert "completeness: attributions sum to" in text and "% (4 steps)" in text
    assert "randomisation" not in text  # not without the box
    episode = ui.episode(0)
    assert list(panel.overlays) == handle.cameras
    for cam, image in zip(handle.cameras, panel.images, strict=True):
        rgb = episode.cameras[cam][4]
        assert panel.overlays[cam].shape == rgb.shape and not np.array_equal(panel.overlays[cam], rgb)
        factor = max(1, DISPLAY_SIZE // max(rgb.shape[:2]))
        assert image.image.shape[1] == rgb.shape[1] * factor and image.image.shape[0] > rgb.shape[0] * factor
    obs = attr.frame_observation(handle.frames, 0, [4])
    ids = obs.tokens[0, : int(obs.token_masks[0].sum())].tolist()
    words = attr.token_texts(handle.processor.tokenizer, ids)
    tokens, state = panel.tokens.figure.data
    ticks = [html.unescape(tick) for tick in panel.tokens.figure.layout.xaxis.ticktext]  # plotly reads HTML
    assert ticks == [*words, "state"] and len(tokens.y) == len(ids)
    assert state.x == (len(ids),) and "| state |" in panel.totals.content
    # the randomisation check in one sentence; no completeness for a method without it
    panel.method.value, panel.sanity.value, panel.signed.value = "rollout", True, True
    click(ui, panel.run)
    lines = panel.result.content.split("  \n")
    (check,) = [line for line in lines if "randomisation" in line]
    assert check.startswith("model-randomisation check ") and "ρ = " in check
    assert not any("completeness" in line for line in lines)


@pytest.mark.parametrize(
    ("field", "text", "says"),
    [
        ("steps", "0:x", "Horizon range '0:x' must be a horizon range A:B such as 0:5"),
        ("steps", "5:99", "Horizon range 5:99 is not a horizon range A:B with 0 <= A < B <= 10"),
        ("dims", "0,9", "Action dims [0, 9] must list action dims in 0..3"),
    ],
)
def test_bad_attribution_text_is_one_sentence_and_runs_nothing(ui, field, text, says):
    panel = ui.panels["attribution"]
    control = getattr(panel, field)
    old, jobs = control.value, len(ui.jobs.jobs())
    try:
        control.value = text
        click(ui, panel.run)
    finally:
        control.value = old
    assert len(ui.jobs.jobs()) == jobs
    said = html.unescape(panel.result.content)  # the panel writes it as literal text
    assert said.startswith(says) and "\n" not in said
