"""Field fitted with ground-truth poses on the synthetic orbit: held-out PSNR and depth error.  Prints a table.

    python benchmarks/fit_quality.py [--preset smoke] [--size 96x72] [--iters 2000]
"""
import argparse
import time

import numpy as np
import torch

from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import bounds_from_depth, depth_error, fit_field, psnr, render_image, split_frames, ssim
from data_tools.synth import make_scene


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--size", default="96x72")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    W, H = map(int, a.size.split("x"))
    imgs, deps, K, c2w = make_scene("orbit", 30, (W, H))
    cfg = get_config(a.preset)
    train, test = split_frames(30, 8)  # the paper's protocol, as the runs use it
    Im, P, Kt = torch.tensor(imgs), torch.tensor(c2w), torch.tensor(K)
    box, near, far = bounds_from_depth(deps, c2w, K)  # the scene's own extent (its depth is known)
    t0 = time.perf_counter()
    field, _ = fit_field(Im[train], P[train], Kt, cfg, box, near, far, a.iters, lr=1e-2)
    secs = time.perf_counter() - t0
    print(f"synthetic orbit {W}x{H}, {len(train)} training views with GT poses, preset {a.preset} field, "
          f"{a.iters} iterations in {secs:.1f} s")
    print(f"{'view':>5s} {'PSNR dB':>8s} {'SSIM':>6s} {'depth med rel':>14s} {'depth mean rel':>15s}")
    rows = []
    for i in test:
        r = render_image(field, P[i], Kt, W, H, box, near, far, cfg.n_samples)
        e = depth_error(r["depth"], torch.tensor(deps[i]))
        rows.append((psnr(r["rgb"], Im[i]), ssim(r["rgb"], Im[i]), e["abs_rel_median"], e["abs_rel_mean"]))
        print(f"{i:5d} {rows[-1][0]:8.2f} {rows[-1][1]:6.3f} {rows[-1][2]:14.3f} {rows[-1][3]:15.3f}")
    m = np.mean(rows, 0)
    print(f"{'mean':>5s} {m[0]:8.2f} {m[1]:6.3f} {m[2]:14.3f} {m[3]:15.3f}")


if __name__ == "__main__":
    main()
