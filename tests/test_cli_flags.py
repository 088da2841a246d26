"""Each `ctnerf-lite run` flag changes what the run does (not only that it runs), on a tiny scene with a few
iterations per stage; and a run killed mid-way (SIGKILL, as a lost machine) resumes through the CLI to the poses
of an uninterrupted run."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from ctnerf_lite.cli import main
from ctnerf_lite.ctnerf import rotation_error_deg
from data_tools.synth import write_synthetic

FAST = ["--preset", "smoke", "--set=beta_init=20", "--set=beta_track=3", "--set=beta_window=3",
        "--set=beta_global=3", "--set=beta_post=5", "--set=batch_rays=64", "--set=n_samples=8",
        # a 64x48 toy scene has too few matches for the registration checks (pairwise, multi-view, one-scale and
        # two-view, each tested on its own); the flags are what is tested here
        "--set=quality_min_matches=0", "--set=quality_max_sampson_px=1e9", "--set=defer=false",
        "--set=mv_check=false", "--set=scale_min_tracks=0", "--set=scale_max_ratio=0", "--set=twoview_max_ratio=0",
        "--set=polish_field_iters=5"]  # the final BA's field refit (100 by default) would be most of the iterations


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """7 frames of the room orbit at 64x48, 12 deg apart."""
    return write_synthetic(tmp_path_factory.mktemp("d") / "scene", "orbit", 7, (64, 48), ss=1, arc_deg=84.0)


def _run(tmp_path, capsys, data, name, *extra):
    out = tmp_path / name
    code = main(["run", str(data), "--out", str(out), *FAST, *map(str, extra)])
    capsys.readouterr()
    assert code == 0
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    tj = json.loads((out / "transforms.json").read_text())
    return out, log, tj


def _stages(log):
    return {e["stage"] for e in log}


def _losses(log):
    """The log's optimisation stages (the final bundle adjustment's and a deferral's lines carry no losses: NaN)."""
    return [e for e in log if np.isfinite(e["reproj"])]


def _c2w(tj):
    return np.array([f["transform_matrix"] for f in tj["frames"]])  # OpenGL axes; relative rotations are the same


def test_stage_flags_and_methods(data, tmp_path, capsys):
    """--no-tracking / --no-window / --no-global drop their stage from the log, --no-reproj zeroes the
    reprojection loss everywhere (and drops the final BA), --method barf is one joint stage, cf-nerf has no window
    BA and no reprojection term."""
    _, base, _ = _run(tmp_path, capsys, data, "base")
    assert {"init", "track", "window", "global", "post"} <= _stages(base)
    # the paper's L_rp is off by default (reproj_weight 0); switched on, it is logged, and --no-reproj zeroes it
    _, rp, _ = _run(tmp_path, capsys, data, "rp", "--set=reproj_weight=0.3")
    assert any(e["reproj"] > 0 for e in rp) and all(e["reproj"] == 0 for e in _losses(base))
    for flag, gone in (("--no-tracking", "track"), ("--no-window", "window"), ("--no-global", "global")):
        _, log, _ = _run(tmp_path, capsys, data, flag[2:], flag)
        assert gone not in _stages(log) and _stages(log) | {gone} == _stages(base), (flag, _stages(log))
    _, log, _ = _run(tmp_path, capsys, data, "noreproj", "--no-reproj", "--set=reproj_weight=0.3")
    # no correspondence term at all: no final bundle adjustment either (nor the re-registration before it, nor
    # its field refit), and every frame chained (no keyframes chosen)
    assert "reregister" in _stages(base)
    final = {"reregister", "polish", "polish_restart_centres", "polish_restart", "refit", "keyframes"}
    assert _stages(log) == _stages(base) - final
    assert all(e["reproj"] == 0 for e in _losses(log))
    _, log, tj = _run(tmp_path, capsys, data, "barf", "--method", "barf")
    assert _stages(log) == {"barf"} and tj["ctnerf"]["method"] == "barf"
    _, log, _ = _run(tmp_path, capsys, data, "cfnerf", "--method", "cf-nerf")
    assert "window" not in _stages(log) and all(e["reproj"] == 0 for e in _losses(log))


def test_start_flags(data, tmp_path, capsys):
    """--track-init previous starts every tracked frame from P_{i-1}, pnp from PnP; --init-rot fixed keeps the
    init frames' rotations at the first one's (they barely move in 20 iterations), essential starts them at the
    essential matrix's (12 deg apart, as the scene is)."""
    _, log, _ = _run(tmp_path, capsys, data, "prev", "--track-init", "previous")
    inits = [e["init"] for e in log if e["stage"] == "track"]
    assert len(inits) == 4 and all(s.startswith("previous") for s in inits), inits
    _, log, _ = _run(tmp_path, capsys, data, "pnp", "--track-init", "pnp")
    inits = [e["init"] for e in log if e["stage"] == "track"]
    assert sum(s.startswith("pnp") for s in inits) >= 3, inits
    # (without the final bundle adjustment, which would correct the fixed start: 8.7 deg with it)
    _, _, fixed = _run(tmp_path, capsys, data, "fixed", "--init-rot", "fixed", "--max-frames", "4",
                       "--set=polish_iters=0")
    _, _, ess = _run(tmp_path, capsys, data, "ess", "--init-rot", "essential", "--max-frames", "4",
                     "--set=polish_iters=0")
    rel = lambda tj: float(rotation_error_deg(_c2w(tj)[0, :3, :3], _c2w(tj)[1, :3, :3]))  # noqa: E731
    assert rel(fixed) < 3.0 and abs(rel(ess) - 12.0) < 2.0, (rel(fixed), rel(ess))


def test_size_seed_edges_and_split_flags(data, tmp_path, capsys):
    """--width and --downscale set the training resolution and scale K exactly; --seed changes the run and the
    same seed repeats it; --edges near adds (i-2, i) edges; --test-every 3 holds frames 2 and 5 out of training
    (every third counted from 1, so frame 0 trains) and poses them only at test time."""
    _, _, w32 = _run(tmp_path, capsys, data, "w32", "--width", "32")
    _, _, d2 = _run(tmp_path, capsys, data, "d2", "--downscale", "2")
    src = json.loads((data / "transforms.json").read_text())
    for tj in (w32, d2):
        assert (tj["w"], tj["h"]) == (32, 24)
        assert tj["fl_x"] == pytest.approx(src["fl_x"] / 2) and tj["cx"] == pytest.approx(src["cx"] / 2)
    _, log0, a = _run(tmp_path, capsys, data, "s0", "--seed", "0")
    _, log0b, b = _run(tmp_path, capsys, data, "s0b", "--seed", "0")
    _, log1, c = _run(tmp_path, capsys, data, "s1", "--seed", "1")
    assert np.array_equal(_c2w(a), _c2w(b)) and [e["photo"] for e in log0] == [e["photo"] for e in log0b]
    assert not np.allclose(_c2w(a), _c2w(c), atol=1e-6) and [e["photo"] for e in log0] != [e["photo"] for e in log1]
    out, _, _ = _run(tmp_path, capsys, data, "near", "--edges", "near")
    edges = {tuple(e) for e in torch.load(out / "checkpoint.pt", weights_only=False)["edges"]}
    assert {(k, k + 1) for k in range(6)} <= edges and any(j - i == 2 for i, j in edges), edges
    out, _, _ = _run(tmp_path, capsys, data, "nbrs", "--edges", "neighbors")
    assert {tuple(e) for e in torch.load(out / "checkpoint.pt", weights_only=False)["edges"]} == \
        {(k, k + 1) for k in range(6)}
    out, log, tj = _run(tmp_path, capsys, data, "split", "--test-every", "3")
    assert tj["ctnerf"]["test"] == [2, 5] and tj["ctnerf"]["train"] == [0, 1, 3, 4, 6]
    trained = {e["frame"] for e in log if e["stage"] in ("track", "window", "global")}
    assert not trained & {2, 5} and {e["frame"] for e in log if e["stage"] == "track_test"} == {2, 5}


def test_a_killed_run_resumes_through_the_cli(data, tmp_path):
    """SIGKILL once the checkpoint has frame 4 done; `run --resume` says where it resumes and ends with the poses of
    an uninterrupted run (to 1e-6)."""
    code = "import sys; from ctnerf_lite.cli import main; sys.exit(main(sys.argv[1:]))"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def cmd(out, *extra):
        return [sys.executable, "-c", code, "run", str(data), "--out", str(out), *FAST, *extra]

    full = tmp_path / "full"
    subprocess.run(cmd(full), env=env, check=True, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd(out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck, killed_at, t0 = out / "checkpoint.pt", None, time.time()
    while proc.poll() is None and time.time() - t0 < 300:
        if ck.is_file():
            try:
                done = torch.load(ck, weights_only=False)["done_frames"]
            except Exception:  # being replaced this instant
                done = 0
            if done >= 5:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                killed_at = done
                break
        time.sleep(0.05)
    assert killed_at is not None and killed_at < 7, "the run finished before it could be killed"
    assert not (out / "transforms.json").exists()  # it was killed before writing results
    r = subprocess.run(cmd(out, "--resume"), env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"resuming from {ck} (frame {killed_at}, in progress)" in r.stdout
    a = json.loads((full / "transforms.json").read_text())
    b = json.loads((out / "transforms.json").read_text())
    assert np.allclose(_c2w(a), _c2w(b), atol=1e-6)


def test_matching_resolution_is_capped_for_wide_input(data, tmp_path, capsys):
    """Above match_max_width the CLI matches at that width (HD video stays bounded in memory and time), never
    below the training width; at or below it, at the images' own resolution."""
    def matching_at(name, *extra):
        code = main(["run", str(data), "--out", str(tmp_path / name), *FAST, *extra])
        text = capsys.readouterr().out
        assert code == 0, text
        return text.split("(matching at ")[1].split(")")[0].split(" ")[0]

    assert matching_at("own", "--width", "32") == "64x48"
    assert matching_at("capped", "--width", "32", "--set=match_max_width=48") == "48x36"
    assert matching_at("not-below-training", "--width", "40", "--set=match_max_width=16") == "40x30"


def test_stride_thins_the_sequence_and_eval_reads_it_the_same(data, tmp_path, capsys):
    """--stride 2 on the 7-frame orbit runs on frames 0, 2, 4, 6 (24 deg apart): transforms.json names those
    images, and ``eval`` (the checkpoint's fingerprint) reads the same frames back; a plain run's checkpoint does
    not carry the key, so older checkpoints still resume."""
    out, _, tj = _run(tmp_path, capsys, data, "stride", "--stride", "2")
    names = [json.loads((data / "transforms.json").read_text())["frames"][k]["file_path"] for k in (0, 2, 4, 6)]
    assert [f["file_path"] for f in tj["frames"]] == names
    assert main(["eval", str(out), "--json", "--iters", "0"]) == 0
    assert json.loads(capsys.readouterr().out)["n_frames"] == 4
    fp = torch.load(out / "checkpoint.pt", weights_only=False)["fingerprint"]
    assert fp["stride"] == 2 and fp["names"] == [n.split("/")[-1].rsplit(".", 1)[0] for n in names]
