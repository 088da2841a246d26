"""The ablation table (paper Table 3's direction) on one synthetic sequence, through the real command line.

    .venv/bin/python benchmarks/ablation.py [--out runs/ablation] [--preset smoke] [--jobs 2]

Writes a 16-frame synthetic orbit (12 deg steps, 128x96, exact depth), runs CT-NeRF and each ablation with the
paper's protocol (--test-every 8: frames 7 and 15 held out), then prints ``ctnerf-lite table --all-frames`` over
the run folders (every frame's pose judged, as papers count them; image metrics on the held-out views after
test-time pose optimisation).  Finished runs are reused.  No assertions: the README quotes the table.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "ctnerf_lite.cli"]

ROWS = [  # (folder name, extra run arguments): the default, one lever off at a time, older choices, the baselines
    ("ctnerf", []),
    ("no-reproj", ["--no-reproj"]),
    ("no-tracking", ["--no-tracking"]),
    ("no-window", ["--no-window"]),
    ("no-global", ["--no-global"]),
    ("no-final-ba", ["--set=polish_iters=0"]),  # no Levenberg-Marquardt bundle adjustment after post optimisation
    ("one-round-ba", ["--set=polish_rounds=1"]),  # that bundle adjustment solved once, not re-triangulated in rounds
    ("no-reregister", ["--set=reregister=false"]),  # frames failing the checks are not placed again before it
    ("paper-schedule", ["--paper-schedule"]),
    # the default before the tracks' sparse BA: the paper's rendered-depth L_rp (weight 0.3) beside the epipolar term
    ("rendered-depth", ["--set=tracks=false", "--set=ba_weight=0", "--set=ds_weight=0", "--set=reproj_weight=0.3"]),
    ("cf-nerf", ["--method", "cf-nerf"]),
    ("barf", ["--method", "barf"]),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "runs" / "ablation"))
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    out = Path(a.out)
    data = out / "scene"
    if not (data / "transforms.json").is_file():
        subprocess.run(CLI + ["synth", str(data), "--frames", "16", "--size", "128x96", "--arc-deg", "192"],
                       check=True)
    threads = max(1, 2 // a.jobs)

    def one(row):
        name, extra = row
        d = out / a.preset / name
        if (d / "transforms.json").is_file():
            return name, 0
        args = ["run", str(data), "--out", str(d), "--preset", a.preset, "--test-every", "8",
                f"--set=threads={threads}", *extra]
        if (d / "checkpoint.pt").is_file():
            args.append("--resume")
        p = subprocess.run(CLI + args, capture_output=True, text=True)
        (out / a.preset).mkdir(parents=True, exist_ok=True)
        (out / a.preset / f"{name}.log").write_text(p.stdout + p.stderr)
        return name, p.returncode

    with ThreadPoolExecutor(a.jobs) as ex:
        for name, code in ex.map(one, ROWS):
            print(f"{name}: exit {code}", file=sys.stderr)
    folders = [str(out / a.preset / n) for n, _ in ROWS if (out / a.preset / n / "checkpoint.pt").is_file()]
    return subprocess.run(CLI + ["table", *folders, "--data", str(data), "--all-frames",
                                 "--csv", str(out / f"ablation_{a.preset}.csv")]).returncode


if __name__ == "__main__":
    sys.exit(main())
