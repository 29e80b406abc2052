"""`guidedvla-workbench --demo` in real headless Chromium: the shipped checkpoints (demo:guidedvla vs demo:pi0)
and episodes open, the analysis of the first episode finishes, scrubbing changes the overlaid frame, and the
panels that read every episode (the linear skill probe, t-SNE) run on the shipped 2-camera model's 3 slots."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidedvla.demo import ASSETS
from tests.e2e import browser

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "e2e-demo"

pytestmark = pytest.mark.e2e


def test_demo_opens_and_scrubs(tmp_path):
    if not (ASSETS / "guidedvla.safetensors").exists():
        pytest.fail(f"the demo assets are missing from {ASSETS}; rebuild them with scripts/build_demo.sh")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    args = ["--demo", "--session", str(tmp_path / "session")]
    with (
        browser.serve(args, log=ARTIFACTS / "app.log") as url,
        browser.chromium(tmp_path / "chromium") as page,
    ):
        page.goto(url)
        browser.wait_text(page, "pick-place")  # the first demo episode, with its instruction
        browser.wait_text(page, "frame 0 / ", timeout=60)
        browser.wait_text(page, "guidedvla: analysed", timeout=120)
        before = browser.image_src(page, "front · guidedvla")
        browser.step_slider(page, "Frame", 5)
        browser.wait_text(page, "frame 5 / ")
        page.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=before)
        assert browser.image_src(page, "front · guidedvla") != before
        page.screenshot(path=ARTIFACTS / "demo_scrubbed.png")

        browser.click_tab(page, "Skill")
        browser.click_button(page, "Run linear skill probe")
        browser.wait_text(page, "linear skill probe done", timeout=240)
        assert "paper f-bar" in page.inner_text("body")
        browser.click_tab(page, "t-SNE")
        browser.click_button(page, "Compute t-SNE of head outputs")
        browser.wait_text(page, "points: one per head", timeout=180)
        page.screenshot(path=ARTIFACTS / "demo_tsne.png")
