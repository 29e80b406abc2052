"""The real app in real headless Chromium: open it on a dataset and two checkpoints, scrub the timeline and see the
overlay change, switch head group, run the linear skill probe, jump from a t-SNE point to its frame, toggle
compare, export an .rrd that `rerun rrd verify` accepts. Screenshots go to test-artifacts/e2e/."""

from __future__ import annotations

import contextlib
import functools
import http.server
import shutil
import threading
from pathlib import Path

import pytest

from tests.e2e import browser
from tests.e2e.builders import checkpoints, synthetic_dataset
from workbench import export

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "e2e"
LENGTH = 12
OPEN_WEBSOCKET = """async (url) => {  // what any page's script can try: open the app's websocket as viser does
  const ws = new WebSocket(url, ['viser-v' + VERSION]);
  return await new Promise(done => {
    ws.onopen = () => { ws.close(); done('opened'); };
    ws.onclose = (event) => done('closed before opening, code ' + event.code);
  });
}"""

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if not Path(browser.CHROMIUM).exists():
        pytest.fail(f"{browser.CHROMIUM} is missing; run scripts/setup.sh (it installs Debian's chromium)")
    try:
        import playwright  # noqa: F401
    except ImportError:
        pytest.fail("playwright is missing; it is a dev dependency: pip install -e '.[dev]'")
    root = tmp_path_factory.mktemp("workbench")
    data = synthetic_dataset(root / "data", episodes=2, length=LENGTH)
    guided, pi0 = checkpoints(root / "ckpt")
    session = root / "session"
    shutil.rmtree(ARTIFACTS, ignore_errors=True)
    ARTIFACTS.mkdir(parents=True)
    args = ["--ckpt", str(guided), "--compare", str(pi0), "--data", str(data), "--session", str(session)]
    with browser.serve(args, log=ARTIFACTS / "app.log") as url:
        yield url, session


def test_researcher_session_in_the_browser(app, tmp_path):
    url, session = app
    external: list[str] = []
    with browser.chromium(tmp_path / "chromium") as page:
        page.on(
            "request",
            lambda r: (
                None
                if r.url.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:"))
                else external.append(r.url)
            ),
        )
        page.goto(url)
        browser.wait_text(page, f"frame 0 / {LENGTH - 1} shown")
        browser.wait_text(page, "guided: analysed")
        page.screenshot(path=ARTIFACTS / "01_opened.png")

        # scrub: the frame moves and the overlaid front image changes with it
        before = browser.image_src(page, "front · guided")
        browser.step_slider(page, "Frame", 3)
        browser.wait_text(page, f"frame 3 / {LENGTH - 1} shown")
        page.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=before)
        scrubbed = browser.image_src(page, "front · guided")
        assert scrubbed != before
        page.screenshot(path=ARTIFACTS / "02_scrubbed.png")

        # switch head group: object -> depth (depth tokens mapped onto the front image)
        browser.click_tab(page, "Heads")
        browser.select(page, "Head group", "depth")
        browser.wait_text(page, "depth heads [4, 5]")
        page.wait_for_function("(s) => document.querySelector(`img[src='${s}']`) === null", arg=scrubbed)
        page.screenshot(path=ARTIFACTS / "03_depth_heads.png")

        # the linear skill probe, run through probes from the page
        browser.click_tab(page, "Skill")
        browser.click_button(page, "Run linear skill probe")
        browser.wait_text(page, "linear skill probe done", timeout=45)
        assert "paper f-bar" in page.inner_text("body")
        page.screenshot(path=ARTIFACTS / "04_skill_probe.png")

        # t-SNE of the head outputs; a click on a point (plotly's click event) jumps to its episode and frame
        browser.click_tab(page, "t-SNE")
        browser.click_button(page, "Compute t-SNE of head outputs")
        browser.wait_text(page, "points: one per head", timeout=45)
        page.wait_for_function(
            "() => [...document.querySelectorAll('.js-plotly-plot')].some(d => d.__wbHooked)"
        )
        page.evaluate(
            """() => [...document.querySelectorAll('.js-plotly-plot')].find(d => d.__wbHooked)
                 .emit('plotly_click', {points: [{customdata: [1, 7, 0]}]})"""
        )
        browser.wait_text(page, f"episode 1 · frame 7 / {LENGTH - 1} shown")
        page.screenshot(path=ARTIFACTS / "05_tsne_jump.png")

        # compare: the second checkpoint's cameras appear beside the first, with numbers
        browser.click_tab(page, "Compare")
        browser.check(page, "Side by side")
        browser.wait_text(page, "front · guided | pi0")
        browser.wait_text(page, "action chunks differ by")
        page.screenshot(path=ARTIFACTS / "06_compare.png")

        # export the episode to .rrd; the page reports the verification, and we check the file ourselves
        browser.click_tab(page, "Export")
        browser.click_button(page, "Export episode to .rrd")
        browser.wait_text(page, "rrd verify: OK", timeout=45)
        browser.click_button(page, "Save keyframe grid PNGs")
        browser.wait_text(page, "_keyframes_object.png")
        page.screenshot(path=ARTIFACTS / "07_exported.png")
    recordings = list((session / "recordings").glob("*.rrd"))
    assert len(recordings) == 1
    ok, text = export.verify_rrd(recordings[0])
    assert ok, text
    grids = sorted(p.name.rsplit("_", 1)[-1] for p in (session / "figures").glob("*_keyframes_*.png"))
    assert grids == ["depth.png", "free.png", "object.png", "skill.png"]
    for grid in (session / "figures").glob("*.png"):
        shutil.copy(grid, ARTIFACTS / grid.name)
    assert external == []


@contextlib.contextmanager
def another_site(folder: Path):
    """A static web server for `folder` on another port of this machine: a different origin, same host."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", browser.free_port()), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        thread.join(timeout=5)


def test_a_page_from_another_origin_cannot_open_the_websocket(app, tmp_path):
    import viser

    url, _ = app
    ws_url = url.replace("http://", "ws://")
    script = OPEN_WEBSOCKET.replace("VERSION", repr(viser.__version__))
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "index.html").write_text("<html><body>another site</body></html>")
    with another_site(tmp_path / "site") as site, browser.chromium(tmp_path / "chromium") as page:
        page.goto(url)  # the app's own page: its script may open the websocket
        assert page.evaluate(script, ws_url) == "opened"
        page.goto(site + "/index.html")
        assert page.evaluate(script, ws_url).startswith("closed before opening")
    assert f"refused a connection from the web page at {site}" in (ARTIFACTS / "app.log").read_text()
