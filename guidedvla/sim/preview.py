"""`guidedvla sim preview`: one picture grid per perturbation knob, to see what each level does.

Grid `<knob>.png`: one row per level (0 = plain), per seed the front and wrist views side by side, and under
each row the instruction the episode gets. `index.json` lists the grids and their rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from guidedvla.atomic import atomic_path, atomic_write_json
from guidedvla.sim.env import CAMERAS, SuiteEnv
from guidedvla.sim.perturb import KNOBS, MAX_LEVEL, NONE, Perturbation

CAPTION_PX = 14


def _row(frames, instructions: Sequence[str]) -> np.ndarray:
    tiles = np.concatenate([f.rgb[c] for f in frames for c in CAMERAS], axis=1)
    caption = Image.new("RGB", (tiles.shape[1], CAPTION_PX), "white")
    ImageDraw.Draw(caption).text((2, 1), " | ".join(instructions), fill="black")
    return np.concatenate([tiles, np.asarray(caption)], axis=0)


def preview(
    out: str | Path,
    task: str = "pick-place",
    seeds: Sequence[int] = (0, 1),
    knobs: Sequence[str] = KNOBS,
) -> list[Path]:
    """Write `<out>/<knob>.png` for each knob; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths, index = [], {}
    with SuiteEnv(task, NONE) as plain_env:
        for knob in knobs:
            rows = []
            for level in range(MAX_LEVEL + 1):
                condition = Perturbation(((knob, level),)) if level else NONE
                if knob == "distractors" and level:
                    env = SuiteEnv(task, condition)  # clutter bodies are part of the model
                else:
                    env = plain_env
                    env.set_perturbation(condition)
                frames, texts = [], []
                for seed in seeds:
                    frames.append(env.reset(seed))
                    texts.append(env.instruction)
                rows.append(_row(frames, texts))
                if env is not plain_env:
                    env.close()
            path = out / f"{knob}.png"
            with atomic_path(path) as tmp:
                Image.fromarray(np.concatenate(rows, axis=0)).save(tmp)
            paths.append(path)
            index[knob] = {
                "file": path.name,
                "task": task,
                "seeds": list(seeds),
                "rows": list(range(MAX_LEVEL + 1)),
            }
        plain_env.set_perturbation(NONE)
    atomic_write_json(out / "index.json", index)
    return paths
