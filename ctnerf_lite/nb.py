"""The notebooks' shared setup cell, in one place.

    from ctnerf_lite import nb
    PRESET, SMOKE = nb.setup()     # prints which preset runs and why

``setup`` picks the preset (``smoke`` when ``CTNERF_SMOKE=1``, which the test command sets; else ``lite``), fixes
threads and seeds so a notebook prints the same numbers on every run, and sets figure defaults for a notebook
page.  ``image_size`` is the synthetic scenes' size for that preset, ``work_dir`` a fresh folder for a
notebook's runs (kept under $CTNERF_NB_OUT when set).
"""
from __future__ import annotations

import os
from pathlib import Path

from .config import default_preset


def thread_cap() -> int:
    """Most torch threads to use: OMP_NUM_THREADS where set (the test command sets it per worker), else the cores."""
    first = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()  # OpenMP allows a nested list: "4,2"
    return int(first) if first.isdigit() and int(first) > 0 else os.cpu_count() or 1


def setup(seed: int = 0, threads: int = 2) -> tuple[str, bool]:
    """Preset, threads, seeds and figure defaults for a notebook -> (preset name, smoke?)."""
    import matplotlib
    import numpy as np
    import torch

    preset = default_preset()
    smoke = preset == "smoke"
    torch.set_num_threads(max(1, min(threads, thread_cap())))
    torch.manual_seed(seed)
    np.random.seed(seed)
    matplotlib.rcParams.update({"figure.dpi": 90, "axes.grid": False, "image.interpolation": "nearest",
                                "font.size": 9})
    print(f"preset: {preset}" + ("  (CTNERF_SMOKE=1: small and fast settings)" if smoke else
                                 "  (set CTNERF_SMOKE=1 for the small, fast settings the tests use)"))
    return preset, smoke


def image_size(smoke: bool) -> tuple[int, int]:
    """(W, H) of the notebooks' synthetic scenes: 96x72 in smoke mode, 160x120 otherwise."""
    return (96, 72) if smoke else (160, 120)


def work_dir(name: str) -> Path:
    """A fresh folder for a notebook's runs and files: under $CTNERF_NB_OUT when set (to keep and inspect them),
    else a new temporary folder."""
    import tempfile

    base = os.environ.get("CTNERF_NB_OUT")
    if base:
        Path(base).mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f"{name}_", dir=base or None))
