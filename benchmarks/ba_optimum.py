"""Where does the final sparse bundle adjustment's optimum lie?  Run folders with ground truth.  Prints a table.

    python benchmarks/ba_optimum.py RUN_DIR [RUN_DIR ...] [--set polish_inlier_sigma=5 ...]

For each finished run, over the frames its report registers: the run's mean rotation error; the final BA
(:meth:`Optimiser.lm_ba`, the polish's rounds, on the run's own tracks) solved again from the run's poses; and the
same BA started from the ground truth (Sim(3)-aligned into the run's frame).  When the BA started at the truth moves
away from it, the error is in the tracks (false or biased matches that pass its inlier gate), not in the basin the
incremental chain left the poses in; ``--set`` shows how a robustness setting moves that optimum.  On real data the
"ground truth" is the dataset's own calibration or reconstruction (DTU, templeRing: calibrated; LLFF: COLMAP's).
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ctnerf_lite.cli import load_run, parse_value
from ctnerf_lite.ctnerf import align_sim3, build_tracks, pose_errors, track_noise_px
from ctnerf_lite.evaluation import restore


def _parse_set(items: list) -> dict:
    """FIELD=VALUE strings -> {field: value} (values parsed as the CLI's --set parses them)."""
    return {k: parse_value(v) for k, _, v in (kv.partition("=") for kv in items)}


def optimum(run: Path, changes: dict) -> dict:
    """The run's error, and the final BA's from its poses and from the truth, on its registered frames."""
    scene, state = load_run(run)
    if scene.c2w is None:
        raise SystemExit(f"{run}: the data has no ground-truth poses")
    rep = json.loads((run / "report.json").read_text())
    frames = [r["frame"] for r in rep["per_frame"] if r["registered"]]
    gt = np.asarray(scene.c2w, np.float64)
    row = {"case": run.name, "frames": len(frames)}
    for start in ("run", "truth"):
        opt = restore(state, torch.as_tensor(np.asarray(scene.images)), torch.as_tensor(np.asarray(scene.Ks)))
        opt.cfg = opt.cfg.replace(**changes)
        P = opt.poses().detach().double().numpy()
        if start == "run":
            row["run"] = pose_errors(P[frames], gt[frames])["rot_mean"]
        else:  # the truth in the run's world frame and scale, so the gauge frame and the tracks' units agree
            G = align_sim3(gt[frames], P[frames]).apply_c2w(gt)
            for k in range(len(G)):
                opt.poses.set(k, torch.tensor(G[k], dtype=torch.float32))
        if start == "truth":
            T = build_tracks(opt.pairs, opt.edges)
            row["sigma_truth"] = track_noise_px(T, opt.poses().detach(), opt.Ks, frames, opt.cfg.track_max_px,
                                                opt.cfg.track_min_angle_deg)
        opt.lm_ba(frames, "polish")
        row[f"from_{start}"] = pose_errors(opt.poses().detach().double().numpy()[frames], gt[frames])["rot_mean"]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="config fields for the BA")
    a = ap.parse_args()
    torch.set_num_threads(2)
    changes = _parse_set(a.set)
    print(f"final sparse BA (lm_ba, polish rounds) on each run's tracks{'; ' + str(changes) if changes else ''}")
    print(f"{'case':>20s} {'frames':>6s} {'noise at truth px':>17s} {'run (deg)':>9s} {'BA from run':>11s} "
          f"{'BA from truth':>13s}")
    for run in a.runs:
        r = optimum(run, changes)
        print(f"{r['case']:>20s} {r['frames']:6d} {r['sigma_truth']:17.3f} {r['run']:9.3f} {r['from_run']:11.3f} "
              f"{r['from_truth']:13.3f}", flush=True)


if __name__ == "__main__":
    main()
