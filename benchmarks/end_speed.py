"""Seconds of a finished run's end-of-run work, measured again at its final state: the final bundle adjustment and
the final registration verdict, piece by piece.  What grows with a long sequence's length (tracks through a
hundred frames, thousands of edges); prints figures, asserts nothing.

    python benchmarks/end_speed.py RUN_DIR [RUN_DIR ...] [--threads 1]

For each run folder (``ctnerf-lite run`` output with its checkpoint): the final BA over the frames that passed
(:meth:`Optimiser.lm_ba`, as the polish runs it: rounds, noise, inliers; its own ``seconds`` and its reduced
camera system's), then :func:`quality_from_state` under cProfile with the cumulative seconds of each check.  The
poses the BA finds are not written anywhere.
"""
import argparse
import cProfile
import json
import pstats
import time
from pathlib import Path

import numpy as np
import torch

from ctnerf_lite.cli import load_run
from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import quality_from_state
from ctnerf_lite.evaluation import restore

CHECKS = ["frame_quality", "connected_check", "multiview_check", "scale_check", "twoview_check", "parallax_check",
          "false_match_check"]


def cumulative(prof: cProfile.Profile, names: list) -> dict:
    """Cumulative seconds of the functions of ctnerf.py named ``names`` (each summed over its calls)."""
    out = dict.fromkeys(names, 0.0)
    for (path, _, name), (_, _, _, ct, _) in pstats.Stats(prof).stats.items():
        if name in out and path.endswith("ctnerf.py"):
            out[name] += ct
    return {k: round(v, 1) for k, v in out.items()}


def measure(run: Path) -> dict:
    scene, state = load_run(run)
    rep = json.loads((run / "report.json").read_text())
    frames = sorted(r["frame"] for r in rep["per_frame"] if r["registered"])
    opt = restore(state, torch.as_tensor(np.asarray(scene.images)), torch.as_tensor(np.asarray(scene.Ks)))
    row = {"run": run.name, "frames": len(scene), "registered": len(frames), "edges": len(opt.edges)}
    T = opt.edge_tracks()
    row.update(tracks=T.n, observations=len(T.frame), longest_track=int(torch.bincount(T.track).max()) if T.n else 0)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    entry = opt.lm_ba(frames, "polish") if len(frames) >= 2 else {}
    prof.disable()
    row.update(final_ba_s=round(time.perf_counter() - t0, 1), ba_rounds=entry.get("rounds"),
               ba_steps=entry.get("steps"),
               **{f"{k}_s": v for k, v in cumulative(prof, ["_reduced_camera_system", "pose_uncertainty"]).items()})
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    recs = quality_from_state(state, scene.Ks, get_config(state["config"].get("preset", "lite")))
    prof.disable()
    row.update(verdict_s=round(time.perf_counter() - t0, 1), passed=sum(r["registered"] for r in recs),
               **{f"{k}_s": v for k, v in cumulative(prof, CHECKS).items()})
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    for run in a.runs:
        print(json.dumps(measure(run)))


if __name__ == "__main__":
    main()
