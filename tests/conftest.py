import os
from pathlib import Path

# one torch thread per test process (and for the processes tests start): `make test` runs two test processes on
# a 2-core machine, where two threads each spin against each other; the suite's numbers are those of one thread
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

from tests.fixture_paths import FIXTURES  # noqa: E402


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    if FIXTURES is None:
        pytest.skip("reference fixtures (shared/fixtures) not found; set GUIDEDVLA_FIXTURES")
    return FIXTURES


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
