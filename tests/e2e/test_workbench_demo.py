"""`guidedvla-workbench --demo` in real headless Chromium, exactly as `make demo` opens it (the shipped
demo:guidedvla vs demo:pi0 on the demo episodes): two browser clients at once, every tab.

What a researcher does first, and what must hold while doing it:
- each client has its own view: one client's scrubbing, episode and head group never move the other's;
- the status line says what is on screen (no "analysed" without overlays; queued / analysing with progress);
- the skill probe and a t-SNE click run on the shipped model (its 3 camera slots, 2 cameras in the data);
- a sweep runs as a listed job while scrubbing and an export go on, and it can be cancelled;
- a head scan, an attribution with its randomisation check and an SAE run from their tabs, and the SAE steers the
  what-if.
Screenshots of each tab go to test-artifacts/e2e-demo/.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from guidedvla.demo import ASSETS
from tests.e2e import browser
from workbench import export

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "e2e-demo"
FRAME = re.compile(r"episode (\d+) · frame (\d+) / (\d+) shown · ([^\n]*)")

pytestmark = pytest.mark.e2e


def shown(page) -> tuple[int, int, str]:
    """(episode, frame, what the images show) as the page's status line says."""
    match = FRAME.search(page.inner_text("body"))
    assert match, page.inner_text("body")[:500]
    return int(match.group(1)), int(match.group(2)), match.group(4)


def status_lines(page) -> dict[str, str]:
    """Each checkpoint's analysis line of the status ("guidedvla: analysing 3/53 frames ...")."""
    text = page.inner_text("body")
    return {
        name: line
        for name in ("guidedvla", "pi0")
        for line in text.splitlines()
        if line.startswith(name + ": ")
    }


def fill(page, label: str, text: str) -> None:
    """Type `text` into the text box labelled `label` (as the page's own input events do)."""
    page.evaluate(
        """([label, text]) => {
          const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === label);
          let row = l, input = null;
          for (let i = 0; row && !input && i < 6; i++, row = row.parentElement)
            input = row.querySelector('input[type=text], input:not([type]), textarea');
          const proto = input instanceof HTMLTextAreaElement ? HTMLTextAreaElement : HTMLInputElement;
          Object.getOwnPropertyDescriptor(proto.prototype, 'value').set.call(input, text);
          input.dispatchEvent(new Event('input', {bubbles: true}));
        }""",
        [label, text],
    )


def select_first_feature(page) -> None:
    """Pick the first feature (after "none") of the what-if's "SAE feature" dropdown."""
    page.evaluate(
        """() => {
          const l = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === 'SAE feature');
          let row = l, input = null;
          for (let i = 0; row && !input && i < 6; i++, row = row.parentElement) input = row.querySelector('input');
          input.click();
        }"""
    )
    page.get_by_role("option").filter(has_not_text="none").first.click()


def status_contradicts_screen(page) -> str | None:
    """Why the frame line and the analysis lines disagree, or None: an analysed episode shows its overlay, and a
    frame shown without an overlay is not among the frames the status says have one (the analysis goes on
    screen first, so those are runs of frames, not a prefix)."""
    _, frame, drawn = shown(page)
    primary = status_lines(page)["guidedvla"]
    if "analysed (" in primary and not drawn.startswith("overlay: "):
        return f"{primary!r} but frame {frame} shows {drawn!r}"
    if drawn.startswith("no overlay yet"):
        if "analysed (" in primary:
            return f"{primary!r} but frame {frame} shows {drawn!r}"
        runs = re.search(r"overlays on frames? ([^)]*)\)", primary)
        for run in runs.group(1).split(" and ")[0].split(", ") if runs else []:
            lo, _, hi = run.partition("-")
            if int(lo) <= frame <= int(hi or lo):
                return f"{primary!r} but frame {frame} shows {drawn!r}"
    return None


def assert_status_matches_screen(page, timeout: float = 5.0) -> None:
    """The two lines agree once the page has taken in the messages in flight (the status and the frame arrive
    as separate updates, so a read between them can see one of them only)."""
    deadline = time.monotonic() + timeout
    while (why := status_contradicts_screen(page)) is not None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert why is None, why


def test_demo_two_clients_every_tab(tmp_path):
    if not (ASSETS / "guidedvla.safetensors").exists():
        pytest.fail(f"the demo assets are missing from {ASSETS}; rebuild them with scripts/build_demo.sh")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    session = tmp_path / "session"
    with (
        browser.serve(["--demo", "--session", str(session)], log=ARTIFACTS / "app.log") as url,
        browser.chromium(tmp_path / "chromium") as a,
    ):
        external: list[str] = []  # the page loads nothing from outside this machine
        local = ("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")
        a.context.on("request", lambda r: None if r.url.startswith(local) else external.append(r.url))
        a.goto(url)
        browser.wait_text(a, "pick-place")  # the first demo episode, with its instruction
        browser.wait_text(a, "guidedvla: analysed", timeout=120)
        assert_status_matches_screen(a)
        assert shown(a)[2] == "overlay: object heads"
        before = browser.image_src(a, "front · guidedvla")
        browser.step_slider(a, "Frame", 5)
        browser.wait_text(a, "frame 5 / ")
        a.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=before)
        a.screenshot(path=ARTIFACTS / "01_replay.png")

        # a second client opens on its own view (episode 0, frame 0), not on the first one's frame 5
        b = a.context.new_page()
        b.goto(url)
        browser.wait_text(b, "2 clients connected")
        browser.wait_text(b, "episode 0 · frame 0 / ")
        browser.wait_text(a, "2 clients connected")
        browser.select(b, "Episode", "1: push [none] expert ok (65 f)")
        browser.wait_text(b, "episode 1 · frame 0 / ")
        assert_status_matches_screen(
            b
        )  # a new episode: queued / analysing, no overlay claimed before it exists
        browser.click_tab(b, "Heads")
        browser.select(b, "Head group", "depth")
        browser.wait_text(b, "depth heads [")
        browser.step_slider(b, "Frame", 2)
        browser.wait_text(b, "episode 1 · frame 2 / ")
        assert shown(a)[:2] == (0, 5) and shown(a)[2] == "overlay: object heads"  # a did not move
        browser.click_tab(a, "Heads")
        assert "object heads [" in a.inner_text("body") and "depth heads [" not in a.inner_text("body")
        browser.wait_text(b, "guidedvla: analysed", timeout=180)
        assert_status_matches_screen(b)
        b.screenshot(path=ARTIFACTS / "02_second_client_depth_heads.png")
        a.screenshot(path=ARTIFACTS / "03_heads.png")

        browser.click_tab(a, "3D")
        a.wait_for_timeout(1500)
        a.screenshot(path=ARTIFACTS / "04_3d.png")

        # a sweep starts as a job; scrubbing and an export go on beside it
        browser.click_tab(a, "Sweeps")
        fill(a, "Levels", "0, 1")
        browser.click_button(a, "Launch sweep")
        browser.click_tab(a, "Jobs")
        browser.wait_text(a, "sweep depth-inference")
        a.wait_for_function(
            "() => /sweep depth-inference[^\\n]*running/.test(document.body.innerText)", timeout=30_000
        )
        a.screenshot(path=ARTIFACTS / "05_jobs_sweep_running.png")
        browser.click_tab(a, "Replay")
        browser.step_slider(a, "Frame", 3)
        browser.wait_text(a, "episode 0 · frame 8 / ", timeout=10)
        browser.click_tab(a, "Export")
        browser.click_button(a, "Export episode to .rrd")
        browser.wait_text(a, "rrd verify: OK", timeout=120)
        browser.click_button(a, "Save keyframe grid PNGs")
        browser.wait_text(a, "_keyframes_object.png", timeout=120)
        a.screenshot(path=ARTIFACTS / "06_export.png")
        browser.click_tab(a, "Jobs")
        assert re.search(r"sweep depth-inference[^\n]*running", a.inner_text("body")), (
            "the sweep finished first"
        )
        sweep_id = re.search(r"\n?(\d+)\s+sweep depth-inference", a.inner_text("body")).group(1)
        fill(a, "Job to cancel (#)", sweep_id)
        browser.click_button(a, "Cancel job")
        browser.wait_text(a, f"cancelling job #{sweep_id}")
        browser.click_tab(a, "Sweeps")
        a.screenshot(path=ARTIFACTS / "07_sweeps.png")

        browser.click_tab(a, "What if")
        browser.select(a, "Zero head group", "object")
        browser.click_button(a, "Recompute action chunk")
        browser.wait_text(a, "mean |Δa| per step", timeout=60)
        a.screenshot(path=ARTIFACTS / "08_whatif.png")

        browser.click_tab(a, "Compare")
        browser.check(a, "Side by side")
        browser.wait_text(a, "front · guidedvla | pi0")
        browser.wait_text(a, "action chunks differ by", timeout=60)
        a.screenshot(path=ARTIFACTS / "09_compare.png")

        browser.click_tab(a, "Skill")
        browser.click_button(a, "Run linear skill probe")
        browser.wait_text(a, "linear skill probe done", timeout=300)
        assert "paper f-bar" in a.inner_text("body")
        a.screenshot(path=ARTIFACTS / "10_skill_probe.png")

        browser.click_tab(a, "t-SNE")
        browser.click_button(a, "Compute t-SNE of head outputs")
        browser.wait_text(a, "points: one per head", timeout=300)
        a.wait_for_function("() => [...document.querySelectorAll('.js-plotly-plot')].some(d => d.__wbHooked)")
        a.evaluate(
            """() => [...document.querySelectorAll('.js-plotly-plot')].find(d => d.__wbHooked)
                 .emit('plotly_click', {points: [{customdata: [3, 7, 0]}]})"""
        )
        browser.wait_text(a, "episode 3 · frame 7 / ")
        a.screenshot(path=ARTIFACTS / "11_tsne_jump.png")
        assert shown(b)[:2] == (1, 2)  # the jump moved a only

        # knockout scan of the episode on screen (every 20th frame), then a heat-map cell's numbers
        browser.click_tab(a, "Head scan")
        browser.step_slider(a, "Frame stride", 12)
        browser.click_button(a, "Run head scan")
        browser.wait_text(a, "head scan done: mode zero, ", timeout=240)
        assert "(stride 20) of episode 3" in a.inner_text("body")
        a.wait_for_function(
            "() => [...document.querySelectorAll('.js-plotly-plot')].some(d => d.__wbHeadScan)"
        )
        a.evaluate(
            """() => [...document.querySelectorAll('.js-plotly-plot')].find(d => d.__wbHeadScan)
                 .emit('plotly_click', {points: [{customdata: [1, 4]}]})"""
        )
        browser.wait_text(a, "layer 1 head 4")
        a.screenshot(path=ARTIFACTS / "12_head_scan.png")

        # attribution of the frame on screen, with the model-randomisation check
        browser.click_tab(a, "Attribution")
        browser.select(a, "Attribution method", "gxi")
        browser.check(a, "Model-randomisation check")
        browser.click_button(a, "Attribute this frame")
        browser.wait_text(a, "attribution done: episode 3 frame 7, gxi", timeout=180)
        browser.wait_text(a, "model-randomisation check ")
        assert browser.image_src(a, "front · gxi · episode 3 frame 7") is not None
        assert "token strip:" in a.inner_text("body")
        a.screenshot(path=ARTIFACTS / "13_attribution.png")

        # a small SAE on the skill heads of two episodes; its top frame; steering it in what-if
        browser.click_tab(a, "Features")
        fill(a, "SAE episodes", "2")
        fill(a, "SAE steps", "200")
        browser.click_button(a, "Train SAE")
        browser.wait_text(a, "trained SAE skill.", timeout=300)
        browser.wait_text(a, "feature ")
        top = re.search(r"#1: episode (\d+) frame (\d+)", a.inner_text("body"))
        assert top, a.inner_text("body")[-2000:]
        browser.click_button(a, "#1")
        browser.wait_text(a, f"episode {top.group(1)} · frame {top.group(2)} / ")
        a.screenshot(path=ARTIFACTS / "14_features.png")
        browser.click_tab(a, "What if")
        browser.select(a, "Zero head group", "none")
        select_first_feature(a)
        fill(a, "Steer value", "5")
        browser.click_button(a, "Recompute action chunk")
        browser.wait_text(a, "edits: SAE feature ", timeout=60)
        a.screenshot(path=ARTIFACTS / "15_whatif_sae.png")
        b.close()
        browser.wait_text(a, "1 client connected")
    assert external == []
    (recording,) = (session / "recordings").glob("*.rrd")
    ok, text = export.verify_rrd(recording)  # checked here too, not only as the page reports it
    assert ok, text
    grids = sorted(p.name.rsplit("_", 1)[-1] for p in (session / "figures").glob("*_keyframes_*.png"))
    assert grids == ["depth.png", "free.png", "object.png", "skill.png"]
