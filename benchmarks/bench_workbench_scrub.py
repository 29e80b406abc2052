"""Scrub responsiveness, measured in the browser: milliseconds from a keydown on the Frame slider to the page
showing the new frame's overlaid image (status line names the frame and the image src has changed). First pass:
every overlay is rendered for the first time (uncached); second pass: the same frames again (overlay cache).
Target: median <= 100 ms.

    .venv/bin/python benchmarks/bench_workbench_scrub.py [--ckpt X --data D [--compare Y]] [--frames 40]

Without --ckpt/--data it uses the shipped demo (demo:guidedvla on demo:data) when installed, else a synthetic
dataset and random-weight checkpoints written to a temporary folder.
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


def inputs(args, scratch: Path) -> list[str]:
    if args.ckpt and args.data:
        out = ["--ckpt", args.ckpt, "--data", args.data]
        return out + (["--compare", args.compare] if args.compare else [])
    try:
        from guidedvla import demo

        return ["--ckpt", str(demo.resolve("demo:guidedvla")), "--data", str(demo.resolve("demo:data"))]
    except Exception:
        from tests.e2e.builders import checkpoints, synthetic_dataset

        data = synthetic_dataset(scratch / "data", episodes=1, length=args.frames)
        guided, _ = checkpoints(scratch / "ckpt")
        return ["--ckpt", str(guided), "--data", str(data)]


def summary(ms: list[float]) -> dict[str, float]:
    ms = sorted(ms)
    return {
        "median_ms": round(statistics.median(ms), 1),
        "p90_ms": round(ms[int(0.9 * (len(ms) - 1))], 1),
        "max_ms": round(ms[-1], 1),
        "n": len(ms),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt")
    parser.add_argument("--data")
    parser.add_argument("--compare")
    parser.add_argument("--frames", type=int, default=40, help="frames to scrub (synthetic episode length)")
    parser.add_argument("--no-3d", action="store_true", help="untick 'Live 3D' first (2D overlays only)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-scrub-") as tmp:
        scratch = Path(tmp)
        app_args = inputs(args, scratch) + ["--session", str(scratch / "session")]
        with (
            browser.serve(app_args, log=scratch / "app.log") as url,
            browser.chromium(scratch / "chr") as page,
        ):
            page.goto(url)
            browser.wait_text(page, "frame 0 / ", timeout=60)
            page.wait_for_function(
                "() => document.body.innerText.includes('analysed') && !document.body.innerText.includes('analysing')",
                timeout=300_000,
            )
            if args.no_3d:
                browser.click_tab(page, "3D")
                browser.check(page, "Live 3D")
                browser.click_tab(page, "Replay")
            page.wait_for_timeout(3000)  # let the 3D scene finish building (one upload per episode)
            text = page.inner_text("body")
            total = int(text.split("frame 0 / ")[1].split(" ")[0]) + 1
            steps = min(total - 1, args.frames)
            image = next(line.strip() for line in text.splitlines() if line.strip().startswith("front · "))
            cold = browser.scrub_latencies(page, steps, total, image)  # frames 1..steps: first renders
            page.evaluate(
                """() => { const t = [...document.querySelectorAll('label')].find(l => l.textContent === 'Frame');
                 document.getElementById(t.htmlFor).querySelector('[role=slider]')
                   .dispatchEvent(new KeyboardEvent('keydown', {key: 'Home', bubbles: true})); }"""
            )
            browser.wait_text(page, "frame 0 / ")
            warm = browser.scrub_latencies(page, steps, total, image)  # the same frames, overlays cached
    result = {
        "uncached": summary(cold),
        "cached": summary(warm),
        "uncached_over_cached_median": round(statistics.median(cold) / statistics.median(warm), 2),
        "target_median_ms": 100,
    }
    print(json.dumps(result, indent=2))
    return 0 if result["uncached"]["median_ms"] <= 100 else 1


if __name__ == "__main__":
    sys.exit(main())
