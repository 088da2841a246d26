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


def made_once(tmp_path_factory, name: str, make):
    """``make()``'s arrays, made once for the whole test session however many pytest-xdist workers it has: the
    first worker to ask renders them into the session's shared temporary folder (under a file lock), the others
    read that file.  make() -> tuple of arrays; returns the same tuple (read back from the .npz, bit for bit)."""
    from filelock import FileLock

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # each worker has its own base folder; their parent is shared
        root = root.parent
    path = root / f"{name}.npz"
    with FileLock(str(path) + ".lock"):
        if not path.is_file():
            arrays = make()
            np.savez(path, *arrays)
        with np.load(path) as z:
            return tuple(z[f"arr_{k}"] for k in range(len(z.files)))


@pytest.fixture(scope="session")
def orbit_small(tmp_path_factory):
    """Synthetic orbit, 30 frames at 160x120: (images, depth, K, c2w)."""
    from data_tools.synth import make_scene

    return made_once(tmp_path_factory, "orbit_small", lambda: make_scene("orbit", 30, (160, 120)))


@pytest.fixture(scope="session")
def free_small(tmp_path_factory):
    """Synthetic free (handheld) path, 30 frames at 160x120: (images, depth, K, c2w)."""
    from data_tools.synth import make_scene

    return made_once(tmp_path_factory, "free_small", lambda: make_scene("free", 30, (160, 120)))


# Module fixtures too costly to build twice: pytest-xdist (``--dist loadgroup``, which the test command passes) keeps
# every test that uses one of them on one worker, which builds it once.  Their tests still run beside the others.
ONE_WORKER_FIXTURES = ("run_dir", "fitted10")


def pytest_collection_modifyitems(items):
    for item in items:
        for name in ONE_WORKER_FIXTURES:
            if name in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}.{name}"))
                break


def rng(seed=0):
    return np.random.default_rng(seed)
