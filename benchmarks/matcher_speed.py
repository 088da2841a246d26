"""Matching cost at real resolutions: features once per image, then matching per pair.  Prints a table.

    python benchmarks/matcher_speed.py [--data ../shared/data/llff_fern ../shared/data/dtu_scan24] [--width 400]
        [--matcher sift|lightglue]

SIFT: batched descriptor matching; lightglue (optional, ``bash scripts/go learned``): DISK features, LightGlue.

Per sequence: keypoints per image, detection time per image, matching time per pair (descriptors -> verified
matches, MAGSAC included) and the amortised cost per consecutive pair (detection of one new image + matching),
which is what an incremental run pays.
"""
import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctnerf_lite.matchers import (  # noqa: E402
    _FEATURES,
    MatcherUnavailable,
    disk_features,
    match_lightglue,
    match_sift,
    require,
    sift_features,
)
from data_tools import load_scene  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", nargs="+", default=[str(ROOT.parent / "shared" / "data" / n)
                                                  for n in ("llff_fern", "dtu_scan24", "middlebury_templeRing")])
    ap.add_argument("--width", type=int, default=400)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--matcher", default="sift", choices=["sift", "lightglue"])
    a = ap.parse_args()
    features, matcher = sift_features, match_sift
    if a.matcher == "lightglue":
        try:
            require("lightglue")
        except MatcherUnavailable as e:
            sys.exit(f"matcher_speed.py: {e}")
        features, matcher = disk_features, match_lightglue
    print(f"matcher: {a.matcher}")
    print(f"{'sequence':>24s} {'size':>9s} {'kp/img':>7s} {'detect s/img':>13s} {'match s/pair':>13s} "
          f"{'matches/pair':>13s} {'amortised s/pair':>17s}")
    for d in a.data:
        if not Path(d).is_dir():
            print(f"{Path(d).name:>24s}  absent")
            continue
        s = load_scene(d)
        s = s.subset(slice(0, a.pairs + 1))
        if s.size[0] > a.width:
            s = s.resized(width=a.width)
        _FEATURES.clear()
        t0 = time.perf_counter()
        kps = [len(features(im)[0]) for im in s.images]
        det = (time.perf_counter() - t0) / len(s)
        t0 = time.perf_counter()
        n = [len(matcher(s.images[i], s.images[i + 1])[0]) for i in range(len(s) - 1)]
        mt = (time.perf_counter() - t0) / (len(s) - 1)
        print(f"{Path(d).name:>24s} {s.size[0]:>4d}x{s.size[1]:<4d} {sum(kps) / len(kps):7.0f} {det:13.3f} "
              f"{mt:13.3f} {sum(n) / len(n):13.0f} {det + mt:17.3f}")


if __name__ == "__main__":
    main()
