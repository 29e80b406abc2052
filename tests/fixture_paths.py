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
