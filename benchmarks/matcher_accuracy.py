"""Matcher accuracy on the synthetic orbit against exact matches (ray cast).  Prints a table.

    python benchmarks/matcher_accuracy.py [--sizes 160x120 320x240] [--frames 30] [--methods sift dense]
"""
import argparse
import time

import numpy as np

from ctnerf_lite.ctnerf import select_sparse
from ctnerf_lite.matchers import MatcherUnavailable, match
from data_tools.synth import make_scene, true_matches


def evaluate(method, imgs, K, c2w, pairs):
    n, within2, within1, occl, secs = 0, 0, 0, 0, 0.0
    per_pair = []
    for i, j in pairs:
        t0 = time.perf_counter()
        q, p, c = match(imgs[i], imgs[j], method)
        secs += time.perf_counter() - t0
        q, p, c = select_sparse(q, p, c, 10000, 0.2)
        pt, _, vis = true_matches(q, K, c2w[i], c2w[j])
        e = np.linalg.norm(p - pt, axis=1)
        ok2 = vis & (e <= 2)
        n += len(q)
        within2 += ok2.sum()
        within1 += (vis & (e <= 1)).sum()
        occl += (~vis).sum()
        per_pair.append(ok2.mean() if len(q) else 0.0)
    return dict(kept=n / len(pairs), w2=within2 / max(n, 1), w1=within1 / max(n, 1), occl=occl / max(n, 1),
                worst=min(per_pair), ms=1e3 * secs / len(pairs))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["160x120", "320x240"])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--trajectory", default="orbit")
    ap.add_argument("--methods", nargs="+", default=["sift", "dense", "lightglue"])
    a = ap.parse_args()
    print(f"synthetic {a.trajectory}, {a.frames} frames, consecutive pairs; "
          f"kept = after select_sparse (N_m=10000, t_m=0.2)")
    print(f"{'size':>8s} {'method':>10s} {'kept/pair':>10s} {'<=2px':>7s} {'<=1px':>7s} {'occl':>6s} "
          f"{'worst pair <=2px':>17s} {'ms/pair':>8s}")
    for sz in a.sizes:
        w, h = map(int, sz.split("x"))
        imgs, _, K, c2w = make_scene(a.trajectory, a.frames, (w, h))
        pairs = [(i, i + 1) for i in range(a.frames - 1)]
        for m in a.methods:
            try:
                r = evaluate(m, imgs, K, c2w, pairs)
            except MatcherUnavailable as e:
                print(f"{sz:>8s} {m:>10s}  unavailable: {e}")
                continue
            print(f"{sz:>8s} {m:>10s} {r['kept']:10.0f} {r['w2']:7.1%} {r['w1']:7.1%} {r['occl']:6.1%} "
                  f"{r['worst']:17.1%} {r['ms']:8.0f}")


if __name__ == "__main__":
    main()
