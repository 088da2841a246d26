"""The workshop command: `bash scripts/go lab` starts JupyterLab on notebooks/ and it serves the seven notebooks."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_go_lab_serves_the_six_notebooks(tmp_path):
    pytest.importorskip("jupyterlab", reason="jupyterlab (the dev extra) is not installed")
    port, token = _free_port(), "ctnerf-test"
    env = dict(os.environ, VENV=sys.prefix, CTNERF_TMP=str(tmp_path))
    p = subprocess.Popen(["bash", str(ROOT / "scripts" / "go"), "lab", "--no-browser", f"--port={port}",
                          "--ServerApp.ip=127.0.0.1", f"--IdentityProvider.token={token}"],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        names, deadline = None, time.time() + 90
        while time.time() < deadline and names is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/contents?token={token}", timeout=5) as r:
                    names = sorted(x["name"] for x in json.load(r)["content"] if x["name"].endswith(".ipynb"))
            except OSError:
                if p.poll() is not None:
                    pytest.fail(f"JupyterLab exited: {p.stdout.read().decode()[-2000:]}")
                time.sleep(1)
        expected = sorted(x.name for x in (ROOT / "notebooks").glob("0[1-7]_*.ipynb"))
        assert len(expected) == 7 and names == expected, names
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=30)


def _code_cells(nb: Path) -> list[str]:
    return ["".join(c["source"]) for c in json.loads(nb.read_text())["cells"] if c["cell_type"] == "code"]


# the only functions a notebook may define: notebook 01's by-hand projection *is* its lesson (asserted equal to the
# package's), notebook 05's is the package's per-stage callback hook; everything else calls the package
ALLOWED_DEFS = {"01_geometry.ipynb": {"project_by_hand", "backproject_by_hand"},
                "05_window_global_ba.ipynb": {"on_stage"}}


@pytest.mark.parametrize("nb", sorted((ROOT / "notebooks").glob("0[1-7]_*.ipynb")), ids=lambda p: p.stem)
def test_notebooks_call_the_package(nb):
    """One shared setup cell (ctnerf_lite.nb.setup, which prints the preset), stripped outputs, no stage, box or
    split re-implemented in a notebook (no function definitions beyond the allowed ones, no hard-coded box)."""
    import ast

    cells = _code_cells(nb)
    raw = json.loads(nb.read_text())["cells"]
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in raw if c["cell_type"] == "code")
    assert any("PRESET, SMOKE = nb.setup()" in s for s in cells), "the shared setup cell"
    defs = set()
    for s in cells:
        body = "\n".join(x for x in s.splitlines() if not x.lstrip().startswith(("%", "!")))  # IPython magics
        defs |= {n.name for n in ast.walk(ast.parse(body)) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    assert defs == ALLOWED_DEFS.get(nb.name, set()), defs
    code = "\n".join(cells)
    for pasted in ("default_preset()", "SceneBox(", "i % 8", "copy.deepcopy", "torch.set_num_threads"):
        assert pasted not in code, pasted


def test_nb_setup_picks_the_preset_and_says_so(monkeypatch, capsys, tmp_path):
    import torch

    from ctnerf_lite import nb

    for value, preset in (("1", "smoke"), ("", "lite"), ("0", "lite")):
        monkeypatch.setenv("CTNERF_SMOKE", value)
        assert nb.setup(seed=3) == (preset, preset == "smoke")
        assert capsys.readouterr().out.startswith(f"preset: {preset}")
        a = torch.rand(3)
        nb.setup(seed=3)
        capsys.readouterr()
        assert torch.equal(a, torch.rand(3))  # seeded: a notebook prints the same numbers on every run
    assert nb.image_size(True) == (96, 72) and nb.image_size(False) == (160, 120)
    monkeypatch.setenv("CTNERF_NB_OUT", str(tmp_path / "keep"))
    d1, d2 = nb.work_dir("x"), nb.work_dir("x")
    assert d1 != d2 and d1.parent == tmp_path / "keep" and d1.is_dir() and not any(d1.iterdir())


def test_nb_setup_threads_respect_omp_num_threads(monkeypatch, capsys):
    """The test command runs notebooks in parallel workers and shares the cores out through OMP_NUM_THREADS."""
    import torch

    from ctnerf_lite import nb

    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        nb.setup(threads=2)
        assert torch.get_num_threads() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "1,2")  # OpenMP's nested form: the outer level counts
        nb.setup(threads=2)
        assert torch.get_num_threads() == 1
        for unset in ("", "abc", "0"):
            monkeypatch.setenv("OMP_NUM_THREADS", unset)
            nb.setup(threads=2)
            assert torch.get_num_threads() == min(2, os.cpu_count() or 1)
        monkeypatch.delenv("OMP_NUM_THREADS")
        nb.setup(threads=2)
        assert torch.get_num_threads() == min(2, os.cpu_count() or 1)
    finally:
        torch.set_num_threads(before)
        capsys.readouterr()
