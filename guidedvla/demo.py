"""The demo assets shipped with the package: trained tiny pi0 and GuidedVLA checkpoints, the frozen depth
encoder, and a few annotated episodes, so a fresh install can open the workbench and run the probe report
without training. `demo:NAME` resolves wherever a checkpoint or dataset path is accepted.

    demo:pi0        the pi0 baseline (stage 1 + stage 2 without guidance)
    demo:guidedvla  GuidedVLA (object + skill + depth heads), same data and budget
    demo:depth      the frozen depth encoder the depth heads read
    demo:data       a few annotated suite episodes (LeRobot v3)

`scripts/build_demo.sh` rebuilds all of them from scratch (docs/results.md says how long it takes).
"""

from __future__ import annotations

from pathlib import Path

from guidedvla.errors import UserError

ASSETS = Path(__file__).parent / "assets" / "demo"
DEMO_FILES = {
    "pi0": "pi0.safetensors",
    "guidedvla": "guidedvla.safetensors",
    "depth": "depth_encoder.safetensors",
    "data": "episodes",
}


def resolve(name_or_path: str | Path) -> Path:
    """`demo:NAME` -> the shipped asset's path; anything else is returned as a Path unchanged."""
    text = str(name_or_path)
    if not text.startswith("demo:"):
        return Path(name_or_path)
    name = text[len("demo:") :]
    if name not in DEMO_FILES:
        raise UserError(
            f"unknown demo asset {text!r}; choose one of {', '.join('demo:' + k for k in DEMO_FILES)}"
        )
    path = ASSETS / DEMO_FILES[name]
    if not path.exists():
        raise UserError(
            f"demo asset {text} is missing from this install ({path}); rebuild it with scripts/build_demo.sh"
        )
    return path
