"""Where the shared reference fixtures live: $GUIDEDVLA_FIXTURES, else a `shared/fixtures` beside or above the
checkout (the workplace layout is `<root>/main` next to `<root>/shared`)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def find_fixtures() -> Path | None:
    candidates = [os.environ.get("GUIDEDVLA_FIXTURES")]
    candidates += [str(p / "shared" / "fixtures") for p in (REPO, *REPO.parents)]
    for c in candidates:
        if c and (Path(c) / "pi0_reference").exists():
            return Path(c)
    return None


FIXTURES = find_fixtures()


def lerobot_v3_fixture() -> Path:
    """`fixtures/lerobot_v3` (the dataset lerobot 0.6.1 wrote), or skip the calling test module without it."""
    import pytest

    if FIXTURES is None:
        pytest.skip("shared/fixtures not found; set GUIDEDVLA_FIXTURES", allow_module_level=True)
    return FIXTURES / "lerobot_v3"
