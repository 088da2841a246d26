"""The workshop command: `bash scripts/go lab` starts JupyterLab on notebooks/ and it serves the six notebooks."""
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
        expected = sorted(x.name for x in (ROOT / "notebooks").glob("0[1-6]_*.ipynb"))
        assert len(expected) == 6 and names == expected, names
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=30)
