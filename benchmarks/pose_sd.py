"""How well does the final BA's covariance predict the poses' errors?  Run folders with ground truth.  Prints a table.

    python benchmarks/pose_sd.py RUN_DIR [RUN_DIR ...]

For each finished run, over the frames its report registers: each link's (a frame and the registered frame before
it) predicted rotation 1-sigma (:func:`ctnerf_lite.ctnerf.pose_uncertainty`, from the run's checkpoint: the tracks
and poses the final BA ended on, so runs made before report.json carried it are measured too) against the true
error of that relative rotation, which needs no alignment.  The covariance knows only the match noise; the ratio
true / predicted says how much error comes on top (biased or false matches that pass the gates, a field that
pulls).  On real data the "truth" is the dataset's own calibration or reconstruction.
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ctnerf_lite.cli import UsageError, load_run
from ctnerf_lite.ctnerf import build_tracks, pose_uncertainty, rotation_error_deg
from ctnerf_lite.evaluation import restore


def calibration(run: Path) -> dict:
    """Predicted and true relative rotation errors of the run's consecutive registered frames."""
    scene, state = load_run(run)
    if scene.c2w is None:
        raise SystemExit(f"{run}: the data has no ground-truth poses")
    rep = json.loads((run / "report.json").read_text())
    frames = sorted(r["frame"] for r in rep["per_frame"] if r["registered"])
    row = {"case": run.name, "frames": len(frames)}
    if len(frames) < 3:
        return row
    opt = restore(state, torch.as_tensor(np.asarray(scene.images)), torch.as_tensor(np.asarray(scene.Ks)))
    fixed = opt.gauge_frame if opt.gauge_frame in frames else frames[0]
    P = opt.poses().detach()
    sd = pose_uncertainty(build_tracks(opt.pairs, opt.edges), P, opt.Ks, frames, fixed, opt.cfg)
    E, G = P.double().numpy()[:, :3, :3], np.asarray(scene.c2w, np.float64)[:, :3, :3]
    links = list(zip(frames[:-1], frames[1:]))
    true = np.array([rotation_error_deg((E[a].T @ E[b])[None], (G[a].T @ G[b])[None])[0] for a, b in links])
    pred = np.array([np.nan if sd[b]["rel_rot_sd_deg"] is None else sd[b]["rel_rot_sd_deg"] for _, b in links])
    ratio = true / np.maximum(pred, 1e-12)  # nan where the covariance gave no bound (listed apart)
    worst = int(np.nanargmax(ratio))
    return {**row, "sd_median": float(np.nanmedian(pred)), "sd_max": float(np.nanmax(pred)),
            "err_median": float(np.median(true)), "err_max": float(true.max()),
            "ratio_median": float(np.nanmedian(ratio)), "ratio_p90": float(np.nanpercentile(ratio, 90)),
            "unbounded": [b for (_, b), x in zip(links, pred) if np.isnan(x)],
            "worst": f"{links[worst][0]}-{links[worst][1]}: {true[worst]:.3f} / {pred[worst]:.4f}"}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(2)
    print("each link's relative rotation: the final BA's predicted 1-sigma (match noise only) against its true error")
    print(f"{'case':>20s} {'frames':>6s} {'sigma med / max (deg)':>22s} {'true med / max (deg)':>21s} "
          f"{'true/sigma med / p90':>21s}  worst link (true / sigma)")
    for run in a.runs:
        try:
            r = calibration(run)
        except UsageError as e:  # not finished, or not a run folder: say so and go on with the others
            print(f"{run.name:>20s}  {e}", flush=True)
            continue
        if "sd_median" not in r:
            print(f"{r['case']:>20s} {r['frames']:6d}  (fewer than 3 registered frames)", flush=True)
            continue
        print(f"{r['case']:>20s} {r['frames']:6d} {r['sd_median']:10.4f} / {r['sd_max']:.4f} "
              f"{r['err_median']:10.3f} / {r['err_max']:.3f} {r['ratio_median']:11.1f} / {r['ratio_p90']:.1f}  "
              f"{r['worst']}{'  no bound: ' + str(r['unbounded']) if r['unbounded'] else ''}", flush=True)


if __name__ == "__main__":
    main()
