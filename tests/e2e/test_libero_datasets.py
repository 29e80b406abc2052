"""Datasets as researchers have them: openpi's LIBERO layout (cameras `image` / `wrist_image`, 8-dim `state`,
7-dim `actions`, the GuidedVLA 16x16 patch-map columns or no annotations at all) as LeRobot v2.1 (PNG cells or
per-episode mp4) and v3.0, opened by `guidedvla inspect`, `guidedvla-probe report` and `guidedvla-workbench`
(in headless Chromium) with a tiny model whose processor comes from the dataset."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from guidedvla import cli as guidedvla_cli
from probes import cli as probes_cli
from tests.e2e import browser
from tests.e2e.builders import checkpoints
from tests.libero_layout import libero_episode, write_libero_v3, write_libero_v21

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "e2e-libero"
LENGTHS = (10, 8)
LAYOUTS = {  # name -> (writer, keyword arguments)
    "v21_png": (write_libero_v21, {"video": False, "annotations": True, "chunks_size": 1}),
    "v21_mp4_bare": (write_libero_v21, {"video": True, "annotations": False}),
    "v3_png": (write_libero_v3, {"video": False, "annotations": True}),
    "v3_mp4_bare": (write_libero_v3, {"video": True, "annotations": False}),
}

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("libero")
    episodes = [libero_episode(seed, length) for seed, length in enumerate(LENGTHS)]
    data = {name: write(root / name, episodes, **kwargs) for name, (write, kwargs) in LAYOUTS.items()}
    guided, _ = checkpoints(root / "ckpt")  # no saved processor: stats, cameras and dims from the dataset
    return data, guided


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_inspect_reads_a_libero_frame_and_prints_the_camera_mapping(bench, layout, capsys):
    data, guided = bench
    rc = guidedvla_cli.main(["inspect", "--ckpt", str(guided), "--data", str(data[layout]), "--frame", "3"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert f"cameras of {data[layout]}: front <- image, wrist <- wrist_image (inferred" in out
    assert "episode 0 frame 3: 'put the black bowl on the plate'" in out


def test_inspect_with_a_camera_mapping_that_names_a_missing_camera_is_one_line(bench, capsys):
    data, guided = bench
    argv = ["inspect", "--ckpt", str(guided), "--data", str(data["v21_png"]), "--cameras", "front=agentview"]
    assert guidedvla_cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'agentview', which is not a camera of" in err[0], err


@pytest.mark.parametrize("layout", ["v21_png", "v3_mp4_bare"])
def test_probe_report_on_a_libero_dataset(bench, layout, tmp_path):
    data, guided = bench
    out = tmp_path / "report"
    argv = ["report", "--ckpt", str(guided), "--data", str(data[layout]), "--out", str(out), "--quiet"]
    assert probes_cli.probe_main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["dataset"]["version"] == ("v2.1" if layout.startswith("v21") else "v3.0")
    assert results["dataset"]["cameras"] == {
        "observation.images.front": "image",
        "observation.images.wrist": "wrist_image",
    }
    model = results["models"]["A"]
    assert model["extraction"]["frames"] == sum(LENGTHS)
    if layout == "v21_png":  # the 16x16 patch maps resampled onto the model's 4x4 grid: a real mass, not chance
        assert 0 < model["grounding"]["mask_fraction"] < 0.5
        assert 0 <= model["grounding"]["object"]["mass"] <= 1
    else:
        assert "observation.object_mask" in json.dumps(model["missing"])


def test_workbench_in_chromium_on_a_v21_video_dataset_without_annotations(bench, tmp_path):
    data, guided = bench
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    args = [
        "--ckpt",
        str(guided),
        "--data",
        str(data["v21_mp4_bare"]),
        "--cameras",
        "front=image,wrist=wrist_image",
        "--session",
        str(tmp_path / "session"),
    ]
    with (
        browser.serve(args, log=ARTIFACTS / "app.log") as url,
        browser.chromium(tmp_path / "chromium") as page,
    ):
        page.goto(url)
        browser.wait_text(page, f"episode 0 · frame 0 / {LENGTHS[0] - 1} shown")
        browser.wait_text(page, "guided: analysed", timeout=60)
        frame_line = re.search(r"frame 0 / \d+ shown · ([^\n]*)", page.inner_text("body")).group(1)
        assert frame_line.startswith("overlay: "), frame_line  # attention overlays need no masks
        before = browser.image_src(page, "front · guided")
        browser.step_slider(page, "Frame", 4)
        browser.wait_text(page, "frame 4 / ")
        page.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=before)
        browser.click_tab(page, "Heads")
        browser.select(page, "Head group", "skill")
        browser.wait_text(page, "skill heads [")
        page.screenshot(path=ARTIFACTS / "v21_mp4_bare.png")
    log = (ARTIFACTS / "app.log").read_text()
    assert "cameras of" in log and "front <- image, wrist <- wrist_image (from --cameras)" in log
    assert "Traceback" not in log, log


def test_workbench_on_a_v21_dataset_with_patch_maps_measures_mass_and_draws_the_mask(bench, tmp_path):
    """The annotated v2.1 dataset through a browserless page: the 16x16 patch maps become the mask outline at
    the camera's resolution and the object mass in the Compare tab, at the frame on screen."""
    from tests.e2e.builders import open_workbench
    from tests.helpers import wait_for
    from tests.workbench.pages import Page

    data, guided = bench
    wb = open_workbench(data["v21_png"], [guided, guided], tmp_path / "session")
    page = Page(wb.server.get_port())
    try:
        assert wait_for(lambda: len(wb.views()) == 1, 30)
        (ui,) = wb.views()
        assert ui.models[0].missing == {"depth": "no depth in this dataset (observation.depth)"}
        assert wait_for(lambda: all(wb.record_complete(m, 0) for m in range(2)), 120)
        episode = ui.episode()
        assert set(episode.masks) == {"front", "wrist"} and episode.masks["front"].shape == (LENGTHS[0], 64, 64)
        assert episode.masks["front"][3].any()  # the patch map of frame 3, painted over its 4x4-pixel cells
        page.set(ui.panels["replay"].frame, 3)
        assert wait_for(lambda: ui.view.frame == 3)
        table = ui.panels["compare"].numbers.content
        assert wait_for(lambda: re.search(r"\| guided \| 0\.\d{3} \|", ui.panels["compare"].numbers.content)), table
    finally:
        page.close()
        wb.close()
        wb.server.stop()
