"""The development suite: every shared scene + harder synthetic variants, COLMAP beside each.

    python benchmarks/suite.py                      # lite preset, every case (tens of minutes on 2 cores)
    python benchmarks/suite.py --quick              # smoke preset, first 10 frames, small images (<= 10 min)
    python benchmarks/suite.py --only dtu_scan24 --only synth_weak
    python benchmarks/suite.py --scaling            # wall time / peak RSS vs frames and vs resolution
    python benchmarks/suite.py --list               # the cases and their commands
    python benchmarks/suite.py --reseed 1           # held-out: the synthetic cases with other seeds
    python benchmarks/suite.py --real-held-out      # held-out: the real scenes at strides / widths never tuned on

Each case runs ``ctnerf-lite run`` as a subprocess (its own wall time and peak RSS, measured by wait4) and,
when pycolmap is installed (``pip install -e '.[bench]'``), COLMAP on the same images at the same resolution
with the same intrinsics.  Prints one markdown table (worst case beside the mean) and writes ``suite.csv``
and ``suite.json`` in ``--out``.  "depth err." is the median over frames of ``depth_err_matched`` after each
frame's global BA (the field's rendered depth at matched pixels against the exact depth: synthetic cases only);
in brackets the same for the tracks' 3D points at their pixels (``depth_err_points``): where the points are right
and the rendered depth is not, the field is the limit.  Each frame's scale is the median of its depth ratios
(:func:`ctnerf_lite.ctnerf.depth_error_up_to_scale`); runs before f84ab13 took the ratio of the medians, which
read synth_walk_start's field (2.8-3.5 % off at the run's Sim(3) scale) as 26.6 % off.
Results of a case are reused when its command is unchanged (``--fresh`` reruns).  A default is chosen on this
table, never on one scene.

Add a case: append a ``Case`` to ``CASES`` (a shared folder with its reading options, or a synthetic
sequence: trajectory, variant, frames, size, seed) -- nothing else changes.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = Path(os.environ.get("CTNERF_SHARED_DATA", ROOT.parent / "shared" / "data"))


@dataclass
class Case:
    """One sequence of the suite."""

    name: str
    """Row name."""
    what: str
    """What makes it hard, in a few words."""
    shared: str | None = None
    """Folder under ../shared/data (real data); None for a synthetic case."""
    trajectory: str = "orbit"
    """Synthetic: orbit | free | forward."""
    variant: str = "room"
    """Synthetic: data_tools.synth.VARIANTS."""
    frames: int = 30
    """Synthetic: number of frames."""
    size: tuple = (160, 120)
    """Synthetic: (width, height)."""
    arc_deg: float = 360.0
    """Synthetic orbit: the span of the path in degrees (frames are arc / frames apart)."""
    seed: int = 1
    """Synthetic: seed (textures, path); never 0, the scene the project was first tuned on."""
    run_args: list = field(default_factory=list)
    """Extra ``ctnerf-lite run`` arguments (resolution, protocol)."""
    video_every: int = 0
    """Synthetic video (0: not one): ``frames x video_every`` source frames encoded as mp4 (with ``blur_share`` of
    them smeared by motion blur), cut by ``data_tools.video.extract_frames``, the sharpest of every video_every."""
    blur_share: float = 0.0
    """Synthetic video: the share of source frames smeared (in bursts of 4 on average; a random line kernel 3-6 %
    of the width long)."""
    video_sharpest: bool = True
    """Synthetic video: keep each window's sharpest frame (False: its first, as a fixed-rate cut keeps)."""


CASES = [
    Case("lego_orbit", "object on white, 14 deg steps, rising", shared="lego_orbit"),
    Case("templeRing", "real, dark background, 24 deg FOV", shared="middlebury_templeRing",
         run_args=["--width", "320"]),
    Case("templeRing_every3", "real, dark background, 23 deg steps", shared="middlebury_templeRing",
         run_args=["--width", "320", "--stride", "3"]),
    Case("lego_every2", "object on white, 29 deg steps, rising", shared="lego_orbit", run_args=["--stride", "2"]),
    Case("llff_fern", "real, forward-facing, foliage", shared="llff_fern", run_args=["--width", "400"]),
    Case("dtu_scan24", "real, rows over a sphere, per-frame K", shared="dtu_scan24"),
    Case("synth_orbit", "room orbit, 12 deg steps", seed=1),
    Case("synth_free", "handheld path, roll, 3-20 deg", trajectory="free", seed=2),
    Case("synth_weak", "weak texture, plain surfaces", variant="weak", seed=3),
    Case("synth_repetitive", "tiles and bricks", variant="repetitive", seed=4),
    Case("synth_distant", "walls 12x farther, free path", trajectory="free", variant="distant", seed=5),
    Case("synth_table", "small objects on a table", variant="table", seed=6),
    Case("synth_dark", "object-centric on black", variant="dark", seed=7),
    Case("synth_light", "light turns, exposure falls", trajectory="free", variant="light", seed=8),
    Case("synth_steps24", "24 deg steps (15 frames)", frames=15, seed=9),
    Case("synth_96x72", "low resolution 96x72", size=(96, 72), seed=10),
    Case("synth_320x240", "320x240, free path", trajectory="free", size=(320, 240), seed=11),
    Case("synth_protocol", "paper protocol: every 8th held out", seed=12, run_args=["--test-every", "8"]),
    Case("synth_smallsteps", "object on black, 2 deg steps (40 frames)", variant="dark", frames=40, arc_deg=80.0,
         seed=13),
    Case("synth_video", "room orbit as a video, 0.5 deg steps (48 frames)", frames=48, arc_deg=24.0, seed=14),
    Case("synth_walk", "walking ahead past the objects: forward motion", trajectory="walk", seed=15),
    # Added 2026-12-22 after a probe, failing (wrong, passed: 174 deg, exit 0; COLMAP 168 deg): a walk's slow start
    # toward a wall, whose pairs a homography explains as well as an essential matrix does
    # (benchmarks/RESULTS.md, *Probes*).
    Case("synth_walk_start", "a walk's slow start, a wall ahead (40 of 300 frames)", trajectory="walk", frames=300,
         seed=32, run_args=["--max-frames", "40"]),
    # Added 2026-12-24 with `ctnerf-lite frames`: a handheld video's smeared frames and its compression, the sharpest
    # frame of every 3 kept (a 320x240 probe with 4 deg a source frame: RESULTS.md, *Probes*)
    Case("synth_blurvideo", "a video, half its frames smeared, mp4: the sharpest of every 3", frames=30, seed=16,
         video_every=3, blur_share=0.5),
]


# Held out: the shared real scenes read at strides and widths that no default was chosen on (the development
# cases above read them otherwise).  They test that the choices carry to other real sequences: steps twice or
# three times as long, half the resolution.  Run with --real-held-out; never tune a default on them.
REAL_HELD_OUT = [
    Case("templeRing_every2", "real, dark background, 15 deg steps", shared="middlebury_templeRing",
         run_args=["--width", "320", "--stride", "2"]),
    Case("templeRing_160", "real, dark background, 160 px wide", shared="middlebury_templeRing",
         run_args=["--width", "160"]),
    Case("lego_every3", "object on white, 43 deg steps, rising", shared="lego_orbit", run_args=["--stride", "3"]),
    Case("lego_128", "object on white, 14 deg steps, 128 px wide", shared="lego_orbit", run_args=["--width", "128"]),
    Case("llff_fern_every2", "real, forward-facing, every 2nd frame", shared="llff_fern",
         run_args=["--width", "400", "--stride", "2"]),
    Case("llff_fern_200", "real, forward-facing, 200 px wide", shared="llff_fern", run_args=["--width", "200"]),
    Case("dtu_scan24_every2", "real, rows over a sphere, every 2nd view", shared="dtu_scan24",
         run_args=["--stride", "2"]),
    Case("dtu_scan24_192", "real, rows over a sphere, 192 px wide", shared="dtu_scan24", run_args=["--width", "192"]),
]


def quick_case(c: Case) -> Case:
    """The --quick version: the first 10 frames; real images at 160 px wide, synthetic ones at most 128 wide."""
    q = Case(**{**asdict(c), "run_args": list(c.run_args)})
    if c.shared:
        args = q.run_args
        if "--width" in args:
            k = args.index("--width")
            args = args[:k] + args[k + 2:]
        q.run_args = args + ["--width", "160"]
    elif c.size[0] > 128:
        q.size = (128, 96)
    q.run_args += ["--max-frames", "10"]
    return q


def data_path(c: Case, out: Path) -> Path | None:
    """The case's data folder, generating a synthetic one on first use (cached under out/data)."""
    if c.shared:
        p = SHARED / c.shared
        return p if p.is_dir() else None
    arc = f"_arc{c.arc_deg:g}" if c.arc_deg != 360 else ""
    vid = (f"_video{c.video_every}_blur{c.blur_share:g}{'' if c.video_sharpest else '_first'}" if c.video_every
           else "")
    p = out / "data" / f"{c.trajectory}_{c.variant}_{c.frames}_{c.size[0]}x{c.size[1]}{arc}{vid}_s{c.seed}"
    if c.video_every:
        if not (p / "transforms.json").is_file():
            write_video_case(c, p)
        return p
    if not (p / "transforms.json").is_file():
        from data_tools.synth import write_synthetic

        write_synthetic(p, c.trajectory, c.frames, c.size, c.seed, variant=c.variant, arc_deg=c.arc_deg)
    return p


def write_video_case(c: Case, p: Path) -> None:
    """A synthetic video case: ``data_tools.synth.write_synthetic_video`` (an mp4 with ``blur_share`` of its
    frames smeared in bursts, cut by ``extract_frames``, the truth of the frames kept beside them)."""
    import shutil

    from data_tools.synth import write_synthetic_video

    if p.exists():  # an earlier attempt that did not finish (the case's data is a cache): start again
        shutil.rmtree(p)
    write_synthetic_video(p, c.trajectory, c.frames, c.size, c.seed, variant=c.variant, arc_deg=c.arc_deg,
                          every=c.video_every, blur_share=c.blur_share, sharpest=c.video_sharpest)


def _opt(args: list, name: str):
    return args[args.index(name) + 1] if name in args else None


def scene_as_run(c: Case, data: Path):
    """The case's frames as ``ctnerf-lite run`` reads them with its arguments (--stride, --max-frames, --width)."""
    from ctnerf_lite.cli import frames_of
    from data_tools import load_scene

    m = _opt(c.run_args, "--max-frames")
    scene = frames_of(load_scene(data), int(_opt(c.run_args, "--stride") or 1), int(m) if m else None)
    w = _opt(c.run_args, "--width")
    return scene.resized(width=int(w)) if w else scene


def run_case(c: Case, preset: str, out: Path, fresh: bool, colmap: bool, threads: int,
             run_missing: bool = True, extra: list = (), tag: str = "") -> dict:
    data = data_path(c, out)
    row = {"case": c.name, "what": c.what, "preset": preset}
    if data is None:
        return {**row, "status": f"skipped: {SHARED / str(c.shared)} is absent"}
    run_dir = out / "runs" / (preset + (f"-{tag}" if tag else "")) / c.name
    cmd = [sys.executable, "-m", "ctnerf_lite.cli", "run", str(data), "--out", str(run_dir), "--preset", preset,
           *c.run_args, *extra]
    row["command"] = " ".join(["ctnerf-lite"] + cmd[3:])
    done = run_dir / "suite_row.json"
    if done.is_file() and not fresh:
        old = json.loads(done.read_text())
        if old.get("command") == row["command"] and (old.get("colmap_registered") is not None or not colmap):
            return {"depth_err": depth_error(run_dir), "depth_err_points": depth_error(run_dir, "depth_err_points"),
                    **old}
    if not run_missing:
        return {**row, "status": "not run yet"}
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    log = out / "logs"
    log.mkdir(parents=True, exist_ok=True)
    with open(log / f"{preset}_{c.name}.log", "w") as f:
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, ru = os.wait4(p.pid, 0)
    row["wall_s"] = round(time.perf_counter() - t0, 1)
    row["peak_rss_mb"] = round(ru.ru_maxrss / 1024)
    row["exit"] = os.waitstatus_to_exitcode(status)
    m = run_dir / "metrics.json"
    if m.is_file():
        met = json.loads(m.read_text())
        row.update(frames=met.get("frames"), registered=met.get("registered", met.get("frames")),
                   rot_mean=met.get("rot_mean_deg"), rot_median=met.get("rot_median_deg"),
                   trans_rel=met.get("trans_rel"), rot_max=met.get("rot_max_deg"), align_sd=met.get("align_rot_sd_deg"),
                   rel_rot=met.get("rel_rot_mean_deg"),
                   parts=[{"frames": len(p["frames"]), "rot_mean": p["rot_mean_deg"]} for p in met.get("parts", [])])
        row["status"] = "ok" if row["exit"] == 0 else f"exit {row['exit']}"
        row["depth_err"] = depth_error(run_dir)
        row["depth_err_points"] = depth_error(run_dir, "depth_err_points")
        if (row["registered"] or 0) < 3:  # a failed reconstruction has no error to report, only its failure
            row.update(rot_mean_all=row["rot_mean"], rot_mean=None, rot_median=None, trans_rel=None, align_sd=None,
                       rel_rot=None)
    else:
        tail = (log / f"{preset}_{c.name}.log").read_text().strip().splitlines()[-1:]
        row["status"] = f"failed (exit {row['exit']}): {tail[0][:120] if tail else ''}"

    scene = scene_as_run(c, data)
    row["size"] = f"{scene.size[0]}x{scene.size[1]}"
    row["frames"] = len(scene)
    if colmap:
        from colmap_baseline import errors, run_colmap

        try:
            r = run_colmap(scene, threads=threads)
            e = errors(r["c2w"], scene.c2w)
            row.update(colmap_registered=r["registered"], colmap_rot_mean=e["rot_mean"],
                       colmap_rot_median=e["rot_median"], colmap_trans_rel=e["trans_rel"], colmap_s=r["seconds"],
                       colmap_align_sd=e["align_sd"], colmap_rel_rot=e["rel_rot_mean"])
            est = _estimated(run_dir)
            if est is not None and r["registered"] >= 3:
                both = np.flatnonzero(np.isfinite(r["c2w"][:, 0, 0]))
                row["rot_mean_on_colmap_frames"] = errors(est, scene.c2w, both)["rot_mean"]
        except Exception as ex:  # COLMAP failing is a result too
            row.update(colmap_registered=0, colmap_error=str(ex)[:200])
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps(row, indent=1))
    return row


def rescore(c: Case, row: dict, preset: str, out: Path, tag: str = "") -> dict:
    """Judge a finished run again with the package's current registration check (its checkpoint holds the poses
    and the verified matches), and recompute the errors over the frames that pass.  The poses are not touched."""
    import torch
    from colmap_baseline import errors

    from ctnerf_lite.config import get_config
    from ctnerf_lite.ctnerf import compose_update, quality_from_state, too_few_registered

    run_dir = out / "runs" / (preset + (f"-{tag}" if tag else "")) / c.name
    ck = run_dir / "checkpoint.pt"
    if not ck.is_file() or row.get("exit") not in (0, 1):  # a run that crashed has nothing to judge
        return row
    state = torch.load(ck, map_location="cpu", weights_only=False)
    scene = scene_as_run(c, data_path(c, out))
    cfg = get_config(preset)
    q = quality_from_state(state, scene.Ks, cfg)
    reg = [r["frame"] for r in q if r["registered"]]
    c2w = compose_update(state["poses"]["base"], state["poses"]["xi"]).detach().double().numpy()
    c2w[sorted(state.get("deferred", {}))] = np.nan  # a deferred frame's pose is only a start, never a result
    e_all, e_reg = errors(c2w, scene.c2w), errors(c2w, scene.c2w, reg)
    row = dict(row, registered=len(reg), rot_mean_all=e_all["rot_mean"], rescored=True,
               unregistered=[r["frame"] for r in q if not r["registered"]])
    row.pop("parts", None)  # the other parts need the run's optimiser (their BA, their re-runs): not rescored
    # the exit status ctnerf-lite run would give with today's verdict
    row["exit"] = int(too_few_registered(len(reg), len(scene), state["config"].get("n_init", cfg.n_init)))
    row["status"] = "ok" if row["exit"] == 0 else "exit 1"
    row.update(rot_mean=e_reg["rot_mean"], rot_median=e_reg["rot_median"], trans_rel=e_reg["trans_rel"],
               align_sd=e_reg["align_sd"], rel_rot=e_reg["rel_rot_mean"])
    return row


def depth_error(run_dir: Path, key: str = "depth_err_matched"):
    """Median over the frames' global-BA log entries of ``depth_err_matched`` (the field's rendered depth at matched
    pixels against the ground truth, relative; ``key`` "depth_err_points": the tracks' points' depth at their
    pixels); None without ground-truth depth."""
    log = run_dir / "log.jsonl"
    if not log.is_file():
        return None
    e = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    v = [x[key] for x in e if x.get("stage") == "global" and key in x]
    return float(np.median(v)) if v else None


def _estimated(run_dir: Path):
    """The run's poses (OpenCV c2w, NaN for frames it did not register) from its transforms.json."""
    t = run_dir / "transforms.json"
    if not t.is_file():
        return None
    from data_tools.scene import gl_to_cv

    meta = json.loads(t.read_text())
    n = meta.get("ctnerf", {}).get("frames_in", len(meta["frames"]))
    c2w = np.full((n, 4, 4), np.nan)
    order = meta.get("ctnerf", {}).get("frame_index", list(range(len(meta["frames"]))))
    for k, fr in zip(order, meta["frames"]):
        c2w[k] = gl_to_cv(np.array(fr["transform_matrix"]))
    return c2w


def _f(v, fmt="{:.2f}"):
    return "—" if v is None else fmt.format(v)


ALIGN_SD_NOTE = 0.1
"""Degrees: below the table, the cases whose camera centres fix the Sim(3) alignment's rotation less firmly."""


def _points(r: dict) -> str:
    """The depth cell's second figure: the tracks' points' depth error beside the field's, where the log has it."""
    return f" ({_f(r['depth_err_points'], '{:.1%}')})" if r.get("depth_err_points") is not None else ""


def table(rows: list) -> str:
    head = ("| case | what | frames | size | registered | rot. mean / median (°) | centre err. | wall | peak RSS "
            "| depth err. (points) | COLMAP registered | COLMAP rot. mean / median (°) | COLMAP centre err. "
            "| ours on COLMAP's frames (°) |")
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        if "rot_mean" not in r and "registered" not in r:
            lines.append(f"| {r['case']} | {r['what']} | | | {r.get('status')} | | | | | | | | | |")
            continue
        reg = f"{r.get('registered')}/{r.get('frames')}"
        if r.get("rot_mean_all") is not None and r.get("registered") != r.get("frames"):
            reg += f" (all: {r['rot_mean_all']:.1f}°)"
        if r.get("status") != "ok":
            reg += f" ({r.get('status')})"
        for p in r.get("parts") or []:  # another model, of its own axes and scale (parts/<n>/transforms.json)
            reg += f"; + part of {p['frames']} at {p['rot_mean']:.2f}°"
        lines.append(
            f"| {r['case']} | {r['what']} | {r.get('frames')} | {r.get('size')} | {reg} | "
            f"{_f(r.get('rot_mean'))} / {_f(r.get('rot_median'))} | {_f(r.get('trans_rel'), '{:.2%}')} | "
            f"{_f(r.get('wall_s'), '{:.0f} s')} | {_f(r.get('peak_rss_mb'), '{:.0f} MB')} | "
            f"{_f(r.get('depth_err'), '{:.1%}')}{_points(r)} | "
            f"{'—' if r.get('colmap_registered') is None else str(r['colmap_registered']) + '/' + str(r['frames'])} | "
            f"{_f(r.get('colmap_rot_mean'))} / {_f(r.get('colmap_rot_median'))} | "
            f"{_f(r.get('colmap_trans_rel'), '{:.2%}')} | {_f(r.get('rot_mean_on_colmap_frames'))} |")
    ok = [r for r in rows if r.get("rot_mean") is not None]
    failed = [r["case"] for r in rows if r.get("frames") and r.get("rot_mean") is None and "registered" in r]
    if failed:
        lines.append(f"\n**Failed (fewer than 3 frames registered): {', '.join(failed)}.**")
    loose = [r for r in ok if (r.get("align_sd") or 0) >= ALIGN_SD_NOTE]
    if loose:  # the camera centres leave the alignment's rotation loose: part of the error is the fit's
        def one(r):
            col = f"; COLMAP's ± {r['colmap_align_sd']:.2f}°" if r.get("colmap_align_sd") is not None else ""
            rel = f", every pair's relative rotation {r['rel_rot']:.2f}°" if r.get("rel_rot") is not None else ""
            if r.get("colmap_rel_rot") is not None:
                rel += f" (COLMAP's {r['colmap_rel_rot']:.2f}°)"
            return f"{r['align_sd']:.2f}° in {r['case']} ({r['rot_mean']:.2f}° after it{rel}{col})"

        lines.append("\nThe centres fix the alignment's rotation only to ± " + ", ".join(one(r) for r in loose)
                     + " (one standard deviation, `alignment_rotation_sd_deg`): about that much of those rotation "
                       "errors can be the fit's. Relative rotations need no alignment but carry two frames' errors "
                       "(about √2 times one frame's where they are independent): compare them between methods.")
    if ok:
        rm = np.array([r["rot_mean"] for r in ok])
        worst = ok[int(rm.argmax())]
        lines.append(f"\n**{len(ok)} cases: mean of the mean rotation errors {rm.mean():.2f}°, "
                     f"median {np.median(rm):.2f}°, "
                     f"worst {rm.max():.2f}° ({worst['case']}); {sum(r <= 1.0 for r in rm)} of {len(ok)} at ≤ 1°.**")
        parts = [p for r in rows for p in r.get("parts") or []]
        if parts:
            pm = np.array([p["rot_mean"] for p in parts])
            lines.append(f"Other parts (models of their own axes and scale, `parts/<n>/transforms.json`; errors "
                         f"aligned on each): {len(parts)} in {sum(bool(r.get('parts')) for r in rows)} cases, "
                         f"{sum(p['frames'] for p in parts)} frames, mean {pm.mean():.2f}°, worst {pm.max():.2f}°.")
        cm = [r for r in ok if r.get("colmap_rot_mean") is not None]
        if cm:
            c = np.array([r["colmap_rot_mean"] for r in cm])
            lines.append(f"COLMAP: {len(cm)} cases reconstructed, mean {c.mean():.2f}°, worst {c.max():.2f}°; "
                         f"registered {sum(r['colmap_registered'] for r in cm)} of "
                         f"{sum(r['frames'] for r in cm)} frames.")
    return "\n".join(lines)


SCALING = [("frames", n, (96, 72)) for n in (30, 60, 120)] + [("size", 30, s) for s in ((160, 120), (320, 240))]
"""(what varies, frames, size): one free path; the 30-frame 96x72 run serves both rows."""


def scaling(preset: str, out: Path, fresh: bool, threads: int) -> str:
    """Wall time, peak RSS and time per stage vs frames (30, 60, 120) and vs resolution (96x72 .. 320x240), one
    case at a time (timings are only comparable alone on the machine)."""
    rows = []
    for kind, n, size in SCALING:
        c = Case(f"scale_{n}_{size[0]}", f"{kind}", trajectory="free", frames=n, size=size, seed=21)
        r = run_case(c, preset, out, fresh, False, threads)
        run_dir = out / "runs" / preset / c.name
        log = [json.loads(ln) for ln in (run_dir / "log.jsonl").read_text().splitlines()] \
            if (run_dir / "log.jsonl").is_file() else []
        per_frame = {}
        for e in log:
            if e["stage"] in ("track", "window", "global"):
                per_frame[e["frame"]] = per_frame.get(e["frame"], 0.0) + e["seconds"]
        st = {s: sum(e["seconds"] for e in log if e["stage"] == s)
              for s in ("init", "track", "window", "global", "post", "polish", "refit")}
        fr = sorted(per_frame)
        first, last = fr[:10], fr[-10:]
        r.update(stage_s=st, frame_s_first10=np.mean([per_frame[k] for k in first]) if first else None,
                 frame_s_last10=np.mean([per_frame[k] for k in last]) if last else None)
        rows.append((kind, n, size, r))
    lines = ["| vary | frames | size | wall | peak RSS | init / track / window / global / post (s) | "
             "s per added frame: "
             "first 10 / last 10 | rot. mean (°) |", "|---|---|---|---|---|---|---|---|"]
    for kind, n, size, r in rows:
        st = r.get("stage_s", {})
        lines.append(f"| {kind} | {n} | {size[0]}x{size[1]} | {_f(r.get('wall_s'), '{:.0f} s')} | "
                     f"{_f(r.get('peak_rss_mb'), '{:.0f} MB')} | "
                     + " / ".join(f"{st.get(s, 0):.0f}" for s in ("init", "track", "window", "global", "post"))
                     + f" | {_f(r.get('frame_s_first10'))} / {_f(r.get('frame_s_last10'))} | {_f(r.get('rot_mean'))} |")
    (out / f"scaling_{preset}.json").write_text(json.dumps([r for *_, r in rows], indent=1, default=str))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="the development suite (see the module docstring)")
    ap.add_argument("--preset", default=None, help="ctnerf-lite preset (default lite; smoke with --quick)")
    ap.add_argument("--only", action="append", help="run only this case (repeatable)")
    ap.add_argument("--quick", action="store_true", help="smoke preset, first 10 frames, small images: <= 10 min")
    ap.add_argument("--jobs", type=int, default=None,
                    help="cases in parallel, each with cores / jobs threads (default 1; 2 with --quick)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "suite"))
    ap.add_argument("--fresh", action="store_true", help="rerun cases whose results exist")
    ap.add_argument("--no-colmap", action="store_true", help="skip the COLMAP column")
    ap.add_argument("--scaling", action="store_true", help="the scaling table instead of the cases")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="config override passed to every run (compare a lever on the whole suite)")
    ap.add_argument("--tag", default="", help="name of this variant's run folder and tables (with --set)")
    ap.add_argument("--reseed", type=int, default=0, metavar="K",
                    help="held-out sequences: every synthetic case with seed + 100 K (new textures, path phase or "
                         "free path; the same kind of sequence), the real cases left out; run folder tag reseedK")
    ap.add_argument("--real-held-out", action="store_true",
                    help="held-out real sequences: the shared scenes at other strides and widths (REAL_HELD_OUT); "
                         "run folder tag realheldout")
    ap.add_argument("--rescore", action="store_true",
                    help="judge finished runs again with the current registration check (no rerun)")
    a = ap.parse_args(argv)
    preset = a.preset or ("smoke" if a.quick else "lite")
    out = Path(a.out) / ("quick" if a.quick else "full")
    a.jobs = a.jobs or (2 if a.quick else 1)
    threads = max(1, (os.cpu_count() or 2) // a.jobs)
    if a.scaling:
        print(scaling(preset, out, a.fresh, threads))
        return 0
    cases = [quick_case(c) if a.quick else c for c in CASES]
    if a.reseed:  # sequences no default was chosen on: the check that the suite's choices carry
        cases = [Case(**{**asdict(c), "seed": c.seed + 100 * a.reseed}) for c in cases if not c.shared]
        a.tag = "-".join(t for t in (f"reseed{a.reseed}", a.tag) if t)
    if a.real_held_out:
        cases = [quick_case(c) if a.quick else c for c in REAL_HELD_OUT]
        a.tag = "-".join(t for t in ("realheldout", a.tag) if t)
    if a.only:
        unknown = set(a.only) - {c.name for c in cases}
        if unknown:
            print(f"unknown case(s): {', '.join(sorted(unknown))}; see --list", file=sys.stderr)
            return 2
        cases = [c for c in cases if c.name in a.only]
    if a.list:
        for c in cases:
            print(f"{c.name:18s} {c.what:40s} run_args={c.run_args}")
        return 0
    sys.path.insert(0, str(Path(__file__).parent))
    from colmap_baseline import available

    colmap = not a.no_colmap and available()
    if not a.no_colmap and not colmap:
        print("note: pycolmap is not installed, so there is no COLMAP column (pip install -e '.[bench]')",
              file=sys.stderr)
    for c in cases:  # generate synthetic data up front (serially: it is numpy-bound)
        data_path(c, out)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max(1, a.jobs)) as ex:
        extra = [f"--set={kv}" for kv in a.set]
        rows = list(ex.map(lambda c: run_case(c, preset, out, a.fresh, colmap, threads, not a.rescore, extra, a.tag),
                           cases))
    if a.rescore:
        rows = [rescore(c, r, preset, out, a.tag) for c, r in zip(cases, rows)]
    md = table(rows)
    machine = (f"{os.cpu_count()} CPU cores, preset {preset}{' ' + ' '.join(a.set) if a.set else ''}, "
               f"{f'seeds + {100 * a.reseed} (held out), ' if a.reseed else ''}"
               f"{'real scenes at held-out strides / widths, ' if a.real_held_out else ''}"
               f"{time.strftime('%Y-%m-%d')}, "
               f"suite wall {time.perf_counter() - t0:.0f} s")
    print(f"{md}\n\n({machine})")
    out.mkdir(parents=True, exist_ok=True)
    name = preset + (f"-{a.tag}" if a.tag else "")
    (out / f"suite_{name}.json").write_text(json.dumps(rows, indent=1, default=str))
    keys = sorted({k for r in rows for k in r})
    with open(out / f"suite_{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    (out / f"suite_{name}.md").write_text(md + f"\n\n({machine})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
