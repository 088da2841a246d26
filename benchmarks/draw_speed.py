"""Seconds per iteration of global BA's correspondence terms against the number of edges (no data needed).

    python benchmarks/draw_speed.py [--edges 100 1000 10000] [--threads 1]

A long run's global BA draws from every directed edge among its registered frames.  N_s = n_s_total / len(E)
falls below one once there are more than n_s_total directed edges; ``draw_every_edge`` then takes one match from
each of them (2|E| correspondences, each a rendered ray, every iteration), the default one from each of n_s_total
edges picked at random.  This times one forward and backward pass of :meth:`Optimiser.correspondence_terms`
(the draw, the epipolar term and, with the paper's weight 1 (``--paper-schedule``), the rendered-depth
reprojection term: a rendered ray per correspondence) on random matches at the ``lite`` preset, both ways.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ctnerf_lite import get_config  # noqa: E402
from ctnerf_lite.ctnerf import Optimiser  # noqa: E402


def seconds_per_iteration(n_edges: int, every_edge: bool, reproj_weight: float, reps: int = 5) -> float:
    rng = np.random.default_rng(0)
    n_frames = max(3, int(np.sqrt(2 * n_edges)) + 2)
    cfg = get_config("lite").replace(draw_every_edge=every_edge, reproj_weight=reproj_weight)
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    opt = Optimiser(np.zeros((n_frames, 120, 160, 3), np.float32), K, cfg, None)
    edges = [(a, b) for a in range(n_frames) for b in range(a + 1, n_frames)][:n_edges]
    for e in edges:  # 100 matches each, near the image centre
        m = 100
        opt.pairs[e] = tuple(torch.as_tensor(x, dtype=torch.float32) for x in
                             (rng.uniform(40, 120, (m, 2)), rng.uniform(40, 120, (m, 2)), rng.uniform(0.3, 1, m)))
    times = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        loss, _ = opt.correspondence_terms(torch.zeros(()), edges, opt.alpha_incremental())
        loss.backward()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))  # the first builds the concatenated matches once per edge set


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--edges", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"seconds per iteration, {a.threads} thread(s), lite preset")
    print("| edges | directed | reprojection weight | every edge | n_s_total edges |")
    print("|---|---|---|---|---|")
    for w in (0.0, 1.0):
        for n in a.edges:
            t1, t2 = seconds_per_iteration(n, True, w), seconds_per_iteration(n, False, w)
            print(f"| {n} | {2 * n} | {w:g} | {t1:.4f} | {t2:.4f} |")

if __name__ == "__main__":
    main()
