"""The real app in real headless Chromium, on a dataset and checkpoints written by the test: only the app's own
pages may open its websocket. (A researcher's session, every tab with two clients, runs on the shipped demo:
test_workbench_demo.py.)"""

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
