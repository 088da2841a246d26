import os
from pathlib import Path

import numpy as np
import pytest
import torch

from ctnerf_lite.nb import thread_cap

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CTNERF_SHARED_DATA", ROOT.parent / "shared" / "data"))

# two threads, or fewer where the test command runs workers side by side (it sets OMP_NUM_THREADS per worker)
torch.set_num_threads(min(2, thread_cap()))


def shared(name: str) -> Path:
    """Path of a sample set under ../shared/data, or skip the test with the reason."""
    p = SHARED / name
    if not p.is_dir():
        pytest.skip(f"sample data {p} is absent (it lives beside the repository, in ../shared/data)")
    return p


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CTNERF_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def orbit_small():
    """Synthetic orbit, 30 frames at 160x120: (images, depth, K, c2w)."""
    from data_tools.synth import make_scene

    return make_scene("orbit", 30, (160, 120))


@pytest.fixture(scope="session")
def free_small():
    from data_tools.synth import make_scene

    return make_scene("free", 30, (160, 120))


def rng(seed=0):
    return np.random.default_rng(seed)
