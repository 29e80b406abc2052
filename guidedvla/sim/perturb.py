"""Perturbations: LIBERO-Plus's seven dimensions plus scene clutter, each a named knob with levels 0..3.

A condition is a set of (knob, level) pairs, written `camera:2` or `camera:1+lighting:2`; `none` is the plain
scene. Every random draw a knob makes comes from its own stream, seeded by (episode seed, knob), so a perturbed
reset differs from the plain reset of the same seed only in what that knob touches:

| knob        | touches                                    | level L                                          |
|-------------|--------------------------------------------|--------------------------------------------------|
| camera      | front camera pose (wrist camera untouched) | azimuth 4-8L deg, elevation +-4L deg, dist +-6L% |
| robot_init  | hand start position                        | offset 0.3-1 x (4, 4, 3)L cm per axis            |
| language    | instruction text only                      | 1 held-out paraphrase, 2 + prefix, 3 + suffix    |
| lighting    | light colour, intensity, direction         | intensity x(1 +- 0.15-0.25L), tint +-0.08L       |
| texture     | table (L>=1), floor and walls (L>=3)       | 1 recolour, 2 + checkerboard, 3 + noise textures |
| noise       | sensor noise on RGB and depth              | RGB sigma 4L/255, depth sigma 3L mm              |
| layout      | object and goal placement                  | x/y range +50% per level, expert-solvable draws  |
| distractors | clutter objects on the table               | 2L primitives of random colour                   |
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from guidedvla.errors import UserError

KNOBS: tuple[str, ...] = (
    "camera",
    "robot_init",
    "language",
    "lighting",
    "texture",
    "noise",
    "layout",
    "distractors",
)
MAX_LEVEL = 3

# What each knob may change in a reset's outputs; tests hold the knobs to this.
KNOB_TOUCHES: dict[str, frozenset[str]] = {
    "camera": frozenset({"rgb.front", "depth", "mask.front"}),
    "robot_init": frozenset({"rgb.front", "rgb.wrist", "depth", "mask.front", "mask.wrist", "state"}),
    "language": frozenset({"instruction"}),
    "lighting": frozenset({"rgb.front", "rgb.wrist"}),
    "texture": frozenset({"rgb.front", "rgb.wrist"}),
    "noise": frozenset({"rgb.front", "rgb.wrist", "depth"}),
    "layout": frozenset({"rgb.front", "rgb.wrist", "depth", "mask.front", "mask.wrist"}),
    "distractors": frozenset({"rgb.front", "rgb.wrist", "depth", "mask.front", "mask.wrist"}),
}


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """A condition: knob -> level (1..3). The empty condition is the plain scene."""

    levels: tuple[tuple[str, int], ...] = ()

    def __post_init__(self):
        for knob, level in self.levels:
            if knob not in KNOBS:
                raise UserError(f"--perturb knob {knob!r} is unknown; choose from {', '.join(KNOBS)}")
            if not 1 <= level <= MAX_LEVEL:
                raise UserError(f"--perturb {knob}:{level}: levels run from 1 to {MAX_LEVEL}")

    def level(self, knob: str) -> int:
        return dict(self.levels).get(knob, 0)

    @property
    def name(self) -> str:
        return "+".join(f"{k}:{v}" for k, v in self.levels) or "none"

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        """`none`, `camera:2` or `camera:1+lighting:2` (a bare knob means level 1)."""
        text = text.strip()
        if text in ("", "none"):
            return cls()
        levels = {}
        for part in text.split("+"):
            knob, _, level = part.strip().partition(":")
            try:
                levels[knob] = int(level) if level else 1
            except ValueError:
                raise UserError(f"--perturb {part!r}: the level after ':' must be an integer 1..3") from None
        return cls(tuple(sorted(levels.items(), key=lambda kv: KNOBS.index(kv[0]) if kv[0] in KNOBS else -1)))


NONE = Perturbation()


def parse_conditions(text: str | None, *, all_levels_for_bare: bool) -> list[Perturbation]:
    """A comma-separated list of conditions. With `all_levels_for_bare`, a bare knob (`lighting`) stands for
    each of its levels 1..3 in turn (eval sweeps); otherwise it means level 1."""
    if not text:
        return []
    out: list[Perturbation] = []
    for item in (i.strip() for i in text.split(",") if i.strip()):
        if all_levels_for_bare and item in KNOBS:
            out += [Perturbation(((item, lv),)) for lv in range(1, MAX_LEVEL + 1)]
        else:
            out.append(Perturbation.parse(item))
    return out


def knob_rng(seed: int, knob: str) -> np.random.Generator:
    """The random stream of one knob in one episode, independent of every other knob."""
    return np.random.default_rng([int(seed), zlib.crc32(knob.encode())])


# --- the knobs' draws (pure functions of rng and level; the env applies them) ---


def camera_offsets(rng: np.random.Generator, level: int) -> tuple[float, float, float]:
    """(d_azimuth deg, d_elevation deg, distance factor)."""
    u = rng.uniform(-1, 1, size=3)
    # at least half the level's magnitude in azimuth so level 1 is always visible
    az = np.sign(u[0] or 1) * (0.5 + 0.5 * abs(u[0])) * 8.0 * level
    return float(az), float(u[1] * 4.0 * level), float(1.0 + u[2] * 0.06 * level)


def hand_offset(rng: np.random.Generator, level: int) -> np.ndarray:
    u = rng.uniform(-1, 1, size=3)
    u[np.abs(u) < 0.3] = 0.3 * np.sign(u[np.abs(u) < 0.3] + 1e-9)
    return u * np.array([0.04, 0.04, 0.03]) * level


def paraphrase(rng: np.random.Generator, level: int, held_out: tuple[str, ...]) -> str:
    text = held_out[int(rng.integers(len(held_out)))]
    if level >= 2:
        text = ["please ", "now ", "robot, ", "could you "][int(rng.integers(4))] + text
    if level >= 3:
        text = text + [" right away", " carefully", " for me", " when ready"][int(rng.integers(4))]
    return text


def light_params(rng: np.random.Generator, level: int, n_lights: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(per-light diffuse multiplier [n,3], direction jitter [n,3], headlight factor)."""
    intensity = 1.0 + np.sign(rng.uniform(-1, 1)) * rng.uniform(0.15, 0.25) * level
    tint = rng.uniform(-0.08, 0.08, size=(n_lights, 3)) * level
    jitter = rng.normal(0, 0.15 * level, size=(n_lights, 3))
    return np.clip(intensity + tint, 0.05, 3.0), jitter, float(np.clip(intensity, 0.2, 2.5))


def rgb_noise(rng: np.random.Generator, level: int, rgb: np.ndarray) -> np.ndarray:
    noisy = rgb.astype(np.float32) + rng.normal(0.0, 4.0 * level, size=rgb.shape).astype(np.float32)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def depth_noise(rng: np.random.Generator, level: int, depth: np.ndarray) -> np.ndarray:
    return (depth + rng.normal(0.0, 0.003 * level, size=depth.shape)).astype(np.float32)


def texture_image(rng: np.random.Generator, level: int, shape: tuple[int, int, int]) -> np.ndarray:
    """A replacement texture: level 2 a random two-colour checkerboard, level 3 coloured noise."""
    h, w, c = shape
    if level >= 3:
        coarse = rng.integers(0, 256, size=(h // 32 + 1, w // 32 + 1, c), dtype=np.uint8)
        return np.repeat(np.repeat(coarse, 32, axis=0), 32, axis=1)[:h, :w]
    colours = rng.integers(0, 256, size=(2, c), dtype=np.uint8)
    cells = int(rng.integers(4, 12))
    yy, xx = np.mgrid[0:h, 0:w]
    checker = ((yy * cells // h + xx * cells // w) % 2).astype(np.int64)
    return colours[checker]
