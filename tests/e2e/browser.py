"""Driving the real app from the system's headless Chromium (Playwright, never `playwright install`): used by the
end-to-end tests and the scrub benchmark. Recipe and pitfalls: notes/workbench-ui.md, part B.

    with serve(["--ckpt", ..., "--data", ...]) as url, chromium(artifacts) as page:
        page.goto(url); wait_text(page, "frame 0 / 11 shown"); step_slider(page, "Frame", 3)
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

CHROMIUM = os.environ.get("GUIDEDVLA_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",  # WebGL still works through SwiftShader; --disable-software-rasterizer would kill it
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
URL_LINE = re.compile(r"GuidedVLA Workbench: (http://\S+)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(args: Sequence[str], timeout: float = 60.0, log: Path | None = None) -> Iterator[str]:
    """Run `guidedvla-workbench ARGS --port FREE` in a child process; yields its URL; stops it (by its pid).
    Its output goes to `log` (if given) as it comes."""
    port = free_port()
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.app", *args, "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    found: list[str] = []
    ready = threading.Event()

    def drain() -> None:
        with open(log, "w") if log else contextlib.nullcontext() as sink:
            for line in proc.stdout:
                if sink is not None:
                    sink.write(line)
                    sink.flush()
                match = URL_LINE.search(line)
                if match and not found:
                    found.append(match.group(1))
                    ready.set()
        ready.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        if not ready.wait(timeout) or not found:
            raise RuntimeError(f"the workbench did not start (exit code {proc.poll()}); see {log}")
        yield found[0]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        reader.join(timeout=5)


@contextlib.contextmanager
def chromium(scratch: Path, width: int = 1400, height: int = 1000):
    """A fresh headless Chromium profile (HOME and XDG dirs inside `scratch`); yields a Playwright page."""
    from playwright.sync_api import sync_playwright

    scratch.mkdir(parents=True, exist_ok=True)
    home = Path(tempfile.mkdtemp(prefix="chromium-home-", dir=scratch))
    env = {"PATH": "/usr/bin:/bin", "HOME": str(home), "XDG_CONFIG_HOME": f"{home}/config"}
    env["XDG_CACHE_HOME"] = f"{home}/cache"
    with sync_playwright() as p:
        # Playwright refuses --user-data-dir in args: the fresh profile goes here
        ctx = p.chromium.launch_persistent_context(
            str(home / "profile"),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            env=env,
            viewport={"width": width, "height": height},
        )
        try:
            yield ctx.pages[0]
        finally:
            ctx.close()


# --- page helpers (viser 1.1.1 DOM: each control is `<label for=ID>` with the control at #ID) ---------------

_CONTROL = """(label) => {
  const el = [...document.querySelectorAll('label')].find(l => l.textContent.trim() === label && l.htmlFor);
  return el ? document.getElementById(el.htmlFor) : null;
}"""


def wait_text(page, text: str, timeout: float = 30.0) -> None:
    page.wait_for_function(
        "(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout * 1000, polling=50
    )


def click_tab(page, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).click()


def click_button(page, text: str) -> None:
    page.get_by_role("button", name=text, exact=True).click()


def check(page, label: str) -> None:
    """Click the checkbox labelled `label` (matched as a whole; `:text-is()` misses labels with a hyphen)."""
    page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$")).first.click()


def select(page, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label`."""
    page.evaluate(f"(label) => ({_CONTROL})(label).click()", label)
    page.get_by_role("option", name=option, exact=True).click()


def step_slider(page, label: str, steps: int) -> None:
    """Move a slider by `steps` (keyboard on its thumb: a key without `code`, so the 3D camera ignores it)."""
    page.evaluate(
        f"""async ([label, steps]) => {{
          const thumb = ({_CONTROL})(label).querySelector('[role=slider]');
          const key = steps > 0 ? 'ArrowRight' : 'ArrowLeft';
          for (let i = 0; i < Math.abs(steps); i++) {{  // one key per render: the thumb reads its state
            thumb.dispatchEvent(new KeyboardEvent('keydown', {{key, bubbles: true}}));
            await new Promise(r => setTimeout(r, 80));
          }}
        }}""",
        [label, steps],
    )


def image_src(page, label: str) -> str:
    """The current src of the image element labelled `label` (viser puts the label text just before it)."""
    return page.evaluate(
        """(label) => {
          const t = [...document.querySelectorAll('p, div, span')].find(e => e.textContent.trim() === label
              && e.children.length === 0);
          let n = t; while (n && !n.querySelector('img')) n = n.parentElement;
          return n ? n.querySelector('img').src : null;
        }""",
        label,
    )


SCRUB_JS = """async ([label, image, steps, total]) => {
  const thumb = (CONTROL_FN)(label).querySelector('[role=slider]');
  // the status line and the image, found once; observed without reading the whole page on each mutation
  const status = [...document.querySelectorAll('div, p')]
      .filter(e => /frame \\d+ \\/ \\d+ shown/.test(e.textContent))
      .sort((a, b) => a.textContent.length - b.textContent.length)[0].parentElement.parentElement;
  const caption = [...document.querySelectorAll('p, div, span')].find(e => e.textContent.trim() === image
      && e.children.length === 0);
  let box = caption; while (box && !box.querySelector('img')) box = box.parentElement;
  const out = [];
  for (let k = 0; k < steps; k++) {
    const before = status.textContent.match(/frame (\\d+) \\//);
    const want = ((before ? +before[1] : 0) + 1) % total;
    const src0 = box.querySelector('img').src;
    const done = new Promise(res => {
      const check = () => status.textContent.includes('frame ' + want + ' / ') && box.querySelector('img').src !== src0;
      const o = new MutationObserver(() => { if (check()) { o.disconnect(); res(performance.now()); } });
      for (const target of [status, box])
        o.observe(target, {subtree: true, childList: true, characterData: true, attributes: true,
                           attributeFilter: ['src']});
    });
    const t0 = performance.now();
    const key = want === 0 ? 'Home' : 'ArrowRight';
    thumb.dispatchEvent(new KeyboardEvent('keydown', {key, bubbles: true}));
    out.push((await done) - t0);
    await new Promise(r => setTimeout(r, 60));
  }
  return out;
}""".replace("CONTROL_FN", _CONTROL)


def scrub_latencies(page, steps: int, total: int, image: str) -> list[float]:
    """Milliseconds, measured in the page, from a keydown on the Frame slider to the moment the status line
    names the new frame and the image labelled `image` has a new src: one per step."""
    return page.evaluate(SCRUB_JS, ["Frame", image, steps, total])


def start_scrub(page, steps: int, total: int, image: str) -> None:
    """`scrub_latencies` started without waiting, so several pages can scrub at the same time (Playwright's
    sync API waits on one page at a time); `scrub_result` collects it."""
    page.evaluate(
        "(args) => { window.__wbScrub = (SCRUB_FN)(args); }".replace("SCRUB_FN", SCRUB_JS),
        ["Frame", image, steps, total],
    )


def scrub_result(page) -> list[float]:
    """The latencies of the scrub `start_scrub` started on `page` (waits for it to finish)."""
    return page.evaluate("() => window.__wbScrub")


FIRST_OVERLAY_JS = """(camera) => {
  // from navigation start (performance.now() = 0): the first moment the image of `camera` changes while the
  // page says the frame shown has its overlay (the status line's "overlay:", or the primary checkpoint's
  // analysis line naming it analysed, or analysing with overlays). An image set in the same update as that
  // text counts; one set before it does not (that was the plain frame).
  const said = (text, name) => {
    const at = text.indexOf(name + ': analysing ');
    return text.includes(' shown · overlay:') || text.includes(name + ': analysed (')
        || (at >= 0 && text.slice(at, at + 80).includes('frames (overlays on'));
  };
  let box = null, src = null, name = null, saidAt = null;
  window.__wbFirstOverlay = new Promise(done => {
    new MutationObserver((_, observer) => {
      if (box === null) {
        const caption = [...document.querySelectorAll('p, div, span')].find(e => e.children.length === 0
            && e.textContent.trim().startsWith(camera + ' · '));
        let n = caption; while (n && !n.querySelector('img')) n = n.parentElement;
        if (!n) return;
        box = n; name = caption.textContent.trim().split(' · ')[1].split(' | ')[0];
      }
      const img = box.querySelector('img');
      const changed = img !== null && img.src !== src;
      if (changed) src = img.src;
      if (saidAt === null && said(document.body.textContent, name)) saidAt = performance.now();
      if (saidAt !== null && changed) { observer.disconnect(); done(performance.now()); }
    }).observe(document, {subtree: true, childList: true, characterData: true, attributes: true,
                          attributeFilter: ['src']});
  });
}"""


def watch_first_overlay(page, camera: str) -> None:
    """Before `page.goto`: have the page note when it first shows camera `camera`'s image with its overlay
    (`first_overlay_ms` reads it)."""
    page.add_init_script(f"({FIRST_OVERLAY_JS})({json.dumps(camera)})")


def first_overlay_ms(page, timeout: float = 120.0) -> float:
    """Milliseconds from the navigation's start to the first overlaid image (see `watch_first_overlay`)."""
    page.wait_for_function("() => window.__wbFirstOverlay !== undefined", timeout=timeout * 1000)
    return page.evaluate(
        "(ms) => Promise.race([window.__wbFirstOverlay, new Promise((_, no) => setTimeout("
        "() => no(new Error('no overlay shown')), ms))])",
        timeout * 1000,
    )
