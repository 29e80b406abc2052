"""Scrub responsiveness of the workbench, measured in headless Chromium with the default settings (Live 3D on).

Latency of one scrub step: milliseconds from a keydown on the Frame slider to the page showing the new frame's
overlaid image (the status line names the frame and the image src has changed), measured in the page.
  (1) one client: first pass over the frames uncached (every overlay rendered for the first time), second pass
      the same frames again (overlay cache); targets median <= 60 ms, 95th percentile <= 150 ms;
  (2) two clients (two pages) scrubbing at the same time: each one's median against one client alone (the
      cached pass of (1), same run); target within 1.5x;
  (3) from opening the page (navigation start) to the first overlaid image, with the server started just
      before (its analysis of episode 0 starts with it, on an empty session); target <= 3 s.

    .venv/bin/python benchmarks/bench_workbench_scrub.py [--ckpt X --data D [--compare Y]] [--frames 50]
        [--no-3d] [--screenshot DIR]

Without --ckpt/--data it opens the shipped demo (`--demo`: demo:guidedvla vs demo:pi0 on demo:data). Prints JSON
with the numbers, the targets and which were met (exit 1 when one is not).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.e2e import browser  # noqa: E402

TARGETS = {"median_ms": 60.0, "p95_ms": 150.0, "two_clients_ratio": 1.5, "first_overlay_s": 3.0}
SETTLE_MS = 2000  # after the analysis: the 3D scene of the episode reaches the page


def summary(ms: list[float]) -> dict[str, float]:
    ms = sorted(ms)
    return {
        "median_ms": round(statistics.median(ms), 1),
        "p95_ms": round(ms[round(0.95 * (len(ms) - 1))], 1),
        "max_ms": round(ms[-1], 1),
        "over_1s": sum(m > 1000 for m in ms),
        "n": len(ms),
    }


def ready(page, no_3d: bool) -> None:
    """Wait for frame 0 and every analysis of episode 0 on an opened page, untick Live 3D if asked."""
    browser.wait_text(page, "frame 0 / ", timeout=60)
    page.wait_for_function(
        "() => { const t = document.body.innerText; return t.includes('analysed (') && !t.includes('analysing')"
        " && !t.includes('queued'); }",
        timeout=300_000,
        polling=200,
    )
    if no_3d:
        browser.click_tab(page, "3D")
        browser.check(page, "Live 3D")
        browser.click_tab(page, "Replay")
    page.wait_for_timeout(SETTLE_MS)


def home(page) -> None:
    page.evaluate(
        """() => { const t = [...document.querySelectorAll('label')].find(l => l.textContent === 'Frame');
             document.getElementById(t.htmlFor).querySelector('[role=slider]')
               .dispatchEvent(new KeyboardEvent('keydown', {key: 'Home', bubbles: true})); }"""
    )
    browser.wait_text(page, "frame 0 / ")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt")
    parser.add_argument("--data")
    parser.add_argument("--compare")
    parser.add_argument("--frames", type=int, default=50, help="scrub steps per pass (at most the episode's)")
    parser.add_argument(
        "--no-3d", action="store_true", help="untick 'Live 3D' on each page (2D overlays only)"
    )
    parser.add_argument("--screenshot", type=Path, help="save each page's 3D tab here after opening")
    args = parser.parse_args()
    if args.ckpt and args.data:
        app_args = ["--ckpt", args.ckpt, "--data", args.data] + (
            ["--compare", args.compare] if args.compare else []
        )
    else:
        app_args = ["--demo"]
    with tempfile.TemporaryDirectory(prefix="bench-scrub-") as tmp:
        scratch = Path(tmp)
        with (
            browser.serve(app_args + ["--session", str(scratch / "session")], log=scratch / "app.log") as url,
            browser.chromium(scratch / "chr") as a,
        ):
            camera = "front"
            browser.watch_first_overlay(a, camera)
            a.goto(url)
            first_overlay = browser.first_overlay_ms(a) / 1000
            ready(a, args.no_3d)
            text = a.inner_text("body")
            total = int(text.split("frame 0 / ")[1].split(" ")[0]) + 1
            steps = min(total - 1, args.frames)
            image = next(
                line.strip() for line in text.splitlines() if line.strip().startswith(f"{camera} · ")
            )
            if args.screenshot:
                args.screenshot.mkdir(parents=True, exist_ok=True)
                browser.click_tab(a, "3D")
                a.wait_for_timeout(1500)
                a.screenshot(path=args.screenshot / "3d_client_a.png")
                browser.click_tab(a, "Replay")
            cold = browser.scrub_latencies(a, steps, total, image)  # frames 1..steps: first renders
            home(a)
            warm = browser.scrub_latencies(a, steps, total, image)  # the same frames, overlays cached
            home(a)

            b = a.context.new_page()
            b.goto(url)
            ready(b, args.no_3d)
            for page in (a, b):
                browser.start_scrub(page, steps, total, image)
            both = [browser.scrub_result(page) for page in (a, b)]
    alone = statistics.median(warm)
    two = {
        "alone_median_ms": round(alone, 1),
        "client_a": summary(both[0]),
        "client_b": summary(both[1]),
        "ratios_to_alone": [round(statistics.median(ms) / alone, 2) for ms in both],
    }
    one = {"uncached": summary(cold), "cached": summary(warm)}
    met = {
        **{
            f"{k}_{q}": one[k][q] <= TARGETS[q]
            for k in ("uncached", "cached")
            for q in ("median_ms", "p95_ms")
        },
        "two_clients_ratio": max(two["ratios_to_alone"]) <= TARGETS["two_clients_ratio"],
        "first_overlay_s": first_overlay <= TARGETS["first_overlay_s"],
    }
    result = {
        "settings": {"app": " ".join(app_args), "live_3d": not args.no_3d, "steps_per_pass": steps},
        "one_client": one,
        "two_clients": two,
        "goto_to_first_overlay_s": round(first_overlay, 2),
        "targets": TARGETS,
        "met": met,
        "all_met": all(met.values()),
    }
    print(json.dumps(result, indent=2))
    return 0 if result["all_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
