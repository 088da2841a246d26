"""Command line: ``ctnerf-lite synth | frames | info | demo | run | eval | table | export``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

CHECKPOINT_MAX_SHARE = 0.1  # at most this share of a run's time goes to writing checkpoint.pt (the end always)


class UsageError(Exception):
    """Bad input from the user (exit 2): the message names the option or file and the problem."""


class RunFailed(Exception):
    """The run could not finish or its result is not usable (exit 1)."""


def _size(s: str):
    try:
        w, h = (int(v) for v in s.lower().split("x"))
        return w, h
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 160x120, got '{s}'") from None


def cmd_synth(a) -> int:
    import time

    from data_tools.synth import write_synthetic

    t0 = time.perf_counter()
    if a.video_every:
        from data_tools.synth import write_synthetic_video

        out = write_synthetic_video(a.out, a.trajectory, a.frames, a.size, a.seed, a.ss, a.variant, a.arc_deg,
                                    every=a.video_every, blur_share=a.blur_share, sharpest=not a.no_sharpest)
        print(f"wrote {out / 'source.mp4'} ({a.frames * a.video_every} frames, {a.size[0]}x{a.size[1]}, "
              f"{a.trajectory}, {a.variant}, {a.blur_share:.0%} smeared) and its {a.frames} frames cut by frames "
              f"to {out} with their true poses in {time.perf_counter() - t0:.1f} s")
        return 0
    out = write_synthetic(a.out, a.trajectory, a.frames, a.size, a.seed, a.ss, a.variant, a.arc_deg)
    print(f"wrote {a.frames} frames ({a.size[0]}x{a.size[1]}, {a.trajectory}, {a.variant}) to {out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_frames(a) -> int:
    """A video -> an image folder for ``run``: the sharpest frame of every N (frames.json records which)."""
    import time

    from data_tools.video import BLUR_SHARE, extract_frames

    t0 = time.perf_counter()
    rec = extract_frames(a.video, a.out, every=a.every, fps=None if a.every else a.fps, sharpest=not a.no_sharpest,
                         width=a.width, max_frames=a.max_frames, ext=a.ext, start_s=a.start, end_s=a.end)
    rule = f"the sharpest of every {rec['every']}" if rec["sharpest"] else f"one in {rec['every']}"
    print(f"wrote {len(rec['frames'])} frames ({rule} of {rec['decoded_frames']}, {rec['size'][0]}x{rec['size'][1]}) "
          f"to {a.out} in {time.perf_counter() - t0:.1f} s")
    if rec["blurred"]:
        print(f"ctnerf-lite: warning: blurred, their window had no sharp frame ({len(rec['blurred'])} below "
              f"{100 * BLUR_SHARE:.0f} % of the median sharpness): {', '.join(rec['blurred'][:8])}"
              f"{' …' if len(rec['blurred']) > 8 else ''}; they may not register", file=sys.stderr)
    print(f"next: ctnerf-lite run {a.out} --out runs/NAME --fov-deg F   (F: the camera's horizontal field of view in "
          f"degrees; a video carries no focal length)")
    return 0


def cmd_info(a) -> int:
    from data_tools import load_scene

    print(load_scene(a.path, downscale=a.downscale, fov_deg=a.fov_deg).describe())
    return 0


def cmd_demo(a) -> int:
    """The README's main job: the default synthetic scene, its contact sheet, then CT-NeRF (lite) on it."""
    from ctnerf_lite.viz import contact_sheet
    from data_tools import load_scene
    from data_tools.synth import write_synthetic

    out = Path(a.out)
    data = out / "scene"
    if not (data / "transforms.json").is_file():
        write_synthetic(data, "orbit", 30, (160, 120), seed=0)
        print(f"generated the default scene (synthetic orbit, 30 frames, 160x120) in {data}")
    scene = load_scene(data)
    print(scene.describe())
    sheet = out / "contact_sheet.png"
    contact_sheet(scene.images, 6, scene.names, sheet)
    print(f"contact sheet: {sheet}")
    args = ["run", str(data), "--out", str(out / "ctnerf"), "--preset", a.preset]
    if (out / "ctnerf" / "checkpoint.pt").is_file():
        args.append("--resume")
    code = main(args)
    if code != 0 or a.no_figures:
        return code
    # what it did, as pictures: aligned cameras, per-frame errors, input | rendered | depth, the interpolated path
    return main(["eval", str(out / "ctnerf"), str(data), "--plots"])


def parse_value(v: str):
    import json

    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def config_from_args(a):
    from ctnerf_lite.config import PAPER_SCHEDULE, get_config

    over = dict(PAPER_SCHEDULE) if getattr(a, "paper_schedule", False) else {}
    over.update({"method": a.method, "matcher": a.matcher, "test_every": a.test_every, "device": a.device,
                 "seed": a.seed})
    for flag, field in (("no_reproj", "use_reproj"), ("no_tracking", "use_tracking"), ("no_window", "use_window"),
                        ("no_global", "use_global")):
        if getattr(a, flag):
            over[field] = False
    for name in ("edges", "track_init", "init_rot"):
        if getattr(a, name) is not None:
            over[name] = getattr(a, name)
    for kv in a.set or []:
        k, _, v = kv.partition("=")
        val = parse_value(v)
        over[k] = tuple(val) if isinstance(val, list) else val
    return get_config(a.preset, **over)


def write_log(path: Path, log: list):
    """log.jsonl: one JSON object per stage."""
    import json

    path.write_text("".join(json.dumps(e) + "\n" for e in log))


def frames_of(scene, stride: int = 1, max_frames: int | None = None):
    """The frames a run uses: every ``stride``-th of the sequence (a video thinned), then the first
    ``max_frames`` of those."""
    if stride > 1:
        scene = scene.subset(slice(0, None, stride))
    return scene.subset(slice(0, max_frames)) if max_frames else scene


def input_fingerprint(a, scene) -> dict:
    """What a checkpoint was made from: the resolved data path, the frame names, the size, a hash of the images
    and the reading options.  --resume refuses when any differs."""
    import hashlib

    import numpy as np

    h = hashlib.sha1(np.ascontiguousarray(scene.images).tobytes()).hexdigest()
    return {"data": str(Path(a.data).resolve()), "names": list(scene.names), "size": list(scene.size),
            "images_sha1": h, "width": a.width, "downscale": a.downscale, "max_frames": a.max_frames,
            "fov_deg": a.fov_deg, **({"stride": a.stride} if a.stride > 1 else {})}


def load_checkpoint(ck: Path) -> dict:
    """A checkpoint, loaded safely (weights_only: plain tensors and containers, never code)."""
    import torch

    try:
        state = torch.load(ck, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, empty, foreign or hostile files all end here
        raise UsageError(f"{ck}: cannot be read as a ctnerf-lite checkpoint ({type(e).__name__}); remove it to "
                         f"start again, or choose another --out") from None
    if not isinstance(state, dict) or not {"config", "done_frames", "poses", "field"} <= set(state):
        raise UsageError(f"{ck}: not a ctnerf-lite checkpoint (keys missing); remove it or choose another --out")
    return state


def rotation_sd_summary(per: list) -> dict:
    """How firmly the final BA's tracks fix the registered frames' rotations (1-sigma, loosest axis, from the match
    noise alone; :func:`ctnerf_lite.ctnerf.pose_covariance`): the median and largest over frames, to the frame
    before and to the gauge frame, and the same for the frames' positions (:func:`centre_sd_summary`).  {} when the
    run had no final BA."""
    import numpy as np

    reg = [r for r in per if r["registered"] and "rot_sd_deg" in r]
    rel = [r["rel_rot_sd_deg"] for r in reg if r.get("rel_rot_sd_deg") is not None]
    if not rel:
        return {}
    return {"rotation_sd_deg": {"relative_median": round(float(np.median(rel)), 4),
                                "relative_max": round(float(max(rel)), 4),
                                "to_gauge_max": round(float(max(r["rot_sd_deg"] or 0 for r in reg)), 4),
                                "unbounded": [r["frame"] for r in reg if r["rot_sd_deg"] is None],
                                "from": "the final BA's covariance under the tracks' match noise: a lower bound "
                                        "(on the development suite a link's true error is 2-10x it at the median, "
                                        "single links 10x and more)"},
            **centre_sd_summary(reg)}


def centre_sd_summary(reg: list) -> dict:
    """How firmly the final BA's tracks fix each registered frame's step from the frame before: the median and
    largest 1-sigma of its centre over the scene's depth (:func:`ctnerf_lite.ctnerf.centre_sd`).  {} without."""
    import numpy as np

    rel = [r["rel_centre_sd"] for r in reg if r.get("rel_centre_sd") is not None]
    if not rel:
        return {}
    return {"centre_sd": {"relative_median": round(float(np.median(rel)), 6), "relative_max": round(float(max(rel)), 6),
                          "unbounded": [r["frame"] for r in reg if "rel_centre_sd" in r and r["rel_centre_sd"] is None],
                          "unit": "share of the scene's median depth (the tracks' points from the cameras)"}}


def registration_report(scene, res) -> dict:
    """report.json: which frames were registered, and for the others why (frame_quality's records)."""
    from ctnerf_lite.ctnerf import uniform_background

    per = [{"name": scene.names[r["frame"]], **r} for r in res.quality]
    video = scene.meta.get("video")
    if video:  # frames cut from a video: where in it each one is
        for r in per:
            r.update({f"video_{k}": v for k, v in video["frames"].get(Path(scene.file_paths[r["frame"]]).name,
                                                                       {}).items()})
    bad = [r for r in per if not r["registered"]]
    return {"frames": len(scene), "registered": len(per) - len(bad),
            "unregistered": [{"name": r["name"], "frame": r["frame"], "reason": r["reason"]} for r in bad],
            "thresholds": {"min_matches": res.cfg.quality_min_matches,
                           "max_sampson_px": res.cfg.quality_max_sampson_px,
                           "warn_min_matches": res.cfg.warn_min_matches,
                           "contour_px": res.cfg.contour_px,
                           "contour_background": uniform_background(scene.images) if res.cfg.contour_px > 0
                           else "none"},
            "warnings": res.warnings,
            "parts": [{"part": n, "file": f"parts/{n}/transforms.json", "frames": [scene.names[k] for k in fr],
                       "frame_index": list(fr)} for n, (fr, _) in enumerate(res.parts, 1)],
            **rotation_sd_summary(per),
            **({"keyframes": [scene.names[k] for k in res.keyframes]} if res.keyframes is not None else {}),
            **({"video": video["video"]} if video else {}),
            "per_frame": per}


def write_outputs(out: Path, scene, res, cfg, metrics=None, report=None):
    """transforms.json (the registered frames only), report.json, log.jsonl, config.json, metrics.json."""
    import json

    from data_tools import save_transforms

    keep = res.registered if report is not None else list(range(len(scene)))
    save_transforms(out / "transforms.json", [scene.names[i] for i in keep], scene.Ks[keep], res.c2w[keep],
                    scene.size, file_paths=[scene.file_paths[i] for i in keep],
                    extra={"ctnerf": {"units": "median depth of the first frames = 1", "train": res.train,
                                      "test": res.test, "method": cfg.method, "preset": cfg.preset,
                                      "frames_in": len(scene), "frame_index": keep,
                                      **({"keyframes": res.keyframes} if res.keyframes is not None else {}),
                                      "unregistered": [scene.names[i] for i in range(len(scene)) if i not in keep]}})
    for old in sorted(out.glob("parts/*/transforms.json")):  # an earlier run's parts: never left to mislead
        old.unlink()
        if not any(old.parent.iterdir()):
            old.parent.rmdir()
    for n, (fr, c2w) in enumerate(res.parts if report is not None else [], 1):
        save_transforms(out / "parts" / str(n) / "transforms.json", [scene.names[i] for i in fr], scene.Ks[fr], c2w,
                        scene.size, file_paths=[scene.file_paths[i] for i in fr],
                        extra={"ctnerf": {"units": "this part's own (not tied to the main reconstruction's axes or "
                                                   "scale)", "part": n, "method": cfg.method, "preset": cfg.preset,
                                          "frames_in": len(scene), "frame_index": list(fr)}})
    if (out / "parts").is_dir() and not any((out / "parts").iterdir()):
        (out / "parts").rmdir()
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    write_log(out / "log.jsonl", res.log)
    if report is not None:
        (out / "report.json").write_text(json.dumps(report, indent=2))
    if metrics is not None:
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))


def evaluate_poses(res, gt_c2w) -> dict:
    """Pose errors against ground truth, Sim(3)-aligned on the registered training frames' centres.

    The headline errors are over the registered frames (as COLMAP's are over its registered images);
    ``rot_mean_all_deg`` includes the frames that failed the quality check; ``align_rot_sd_deg`` is how firmly
    the centres fix the alignment's rotation (:func:`ctnerf_lite.ctnerf.alignment_rotation_sd_deg`);
    ``rel_rot_mean_deg`` needs no alignment (:func:`ctnerf_lite.ctnerf.relative_rotation_errors_deg`).
    """
    import numpy as np

    from ctnerf_lite.ctnerf import align_sim3, alignment_rotation_sd_deg, pose_errors, relative_rotation_errors_deg

    reg = res.registered
    tr = [i for i in res.train if i in reg]
    posed = [i for i in range(len(res.c2w)) if np.isfinite(res.c2w[i]).all()]  # deferred frames have no pose
    if len(tr) < 3:  # too few registered frames to align on: align on all, the numbers say how bad it is
        tr = [i for i in res.train if i in posed]
    sim = align_sim3(res.c2w[tr], gt_c2w[tr])
    err = pose_errors(res.c2w, gt_c2w, align=sim)
    sd = alignment_rotation_sd_deg(res.c2w[tr], gt_c2w[tr], sim)  # how firmly those centres fix its rotation
    C = gt_c2w[:, :3, 3]
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    idx = np.array(reg if reg else posed, int)
    te = np.array([i for i in res.test if i in reg], dtype=int)
    return {"frames": len(res.c2w), "registered": len(reg),
            "rot_mean_deg": float(err["rot_deg"][idx].mean()),
            "rot_median_deg": float(np.median(err["rot_deg"][idx])),
            "rot_mean_all_deg": float(err["rot_deg"][posed].mean()),
            "trans_mean": float(err["trans"][idx].mean()),
            "trans_rel": float(err["trans"][idx].mean() / max(extent, 1e-12)), "extent": extent,
            "rot_mean_train_deg": float(err["rot_deg"][tr].mean()),
            "rot_mean_test_deg": float(err["rot_deg"][te].mean()) if len(te) else None,
            "rot_max_deg": float(err["rot_deg"][idx].max()),
            "align_rot_sd_deg": sd if np.isfinite(sd) else None,  # None: too few centres to tell
            "rel_rot_mean_deg": float(relative_rotation_errors_deg(res.c2w[idx], gt_c2w[idx]).mean())
            if len(idx) >= 2 else None,  # every pair of those frames, no alignment
            "rot_deg": [round(float(v), 4) if np.isfinite(v) else None for v in err["rot_deg"]],
            "trans": [round(float(v), 5) if np.isfinite(v) else None for v in err["trans"]],
            "parts": [part_errors(fr, c2w, gt_c2w[fr], extent) for fr, c2w in res.parts]}


def alignment_warning(metrics: dict) -> str | None:
    """The warning ``run`` prints when the registered centres fix the Sim(3) alignment's rotation loosely against the
    rotation errors it reports (:func:`evaluate_poses`' ``metrics``), else None.  The relative rotations are named
    where there are two registered frames to compare (with one, ``rel_rot_mean_deg`` is None)."""
    sd = metrics.get("align_rot_sd_deg")
    if not sd or sd <= max(0.5 * metrics["rot_mean_deg"], 0.1):
        return None
    rel = metrics.get("rel_rot_mean_deg")
    rel = (f"every pair's relative rotation, which needs no alignment: {rel:.2f} deg on average; " if rel is not None
           else "")
    return (f"warning: the registered frames' centres fix the Sim(3) alignment's rotation only to +- {sd:.2f} deg "
            f"(they lie close to a line or span little of the path): the rotation errors above say as much about "
            f"that fit as about the poses ({rel}`ctnerf-lite eval --align sim3-rot` also aligns the orientations)")


def part_errors(frames, c2w, gt_c2w, extent: float) -> dict:
    """A part's pose errors (:attr:`ctnerf_lite.ctnerf.Result.parts`), Sim(3)-aligned on its own centres (its axes and
    scale are its own): mean rotation error, centre error over the whole trajectory's ``extent``, the alignment's
    rotation 1-sigma (few centres fix it loosely) and every pair's relative rotation error (no alignment)."""
    import numpy as np

    from ctnerf_lite.ctnerf import alignment_rotation_sd_deg, pose_errors, relative_rotation_errors_deg

    err = pose_errors(c2w, gt_c2w)
    sd = alignment_rotation_sd_deg(c2w, gt_c2w, err["sim3"])
    return {"frames": list(frames), "rot_mean_deg": err["rot_mean"], "rot_max_deg": float(err["rot_deg"].max()),
            "trans_rel": float(err["trans_mean"] / max(extent, 1e-12)),
            "align_rot_sd_deg": sd if np.isfinite(sd) else None,
            "rel_rot_mean_deg": float(relative_rotation_errors_deg(c2w, gt_c2w).mean())}


def cmd_run(a) -> int:
    import os
    import time

    import numpy as np
    import torch

    from ctnerf_lite.ctnerf import DENSE_MIN_EIG, run, too_few_registered
    from ctnerf_lite.matchers import cached_match, upsample_factor
    from data_tools import load_scene

    cfg = config_from_args(a)
    out = Path(a.out)
    ck = out / "checkpoint.pt"
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if a.max_frames is not None and a.max_frames < cfg.n_init + 1:
        raise UsageError(f"--max-frames {a.max_frames}: must be at least N_init + 1 = {cfg.n_init + 1}")
    # validate everything before any work or any file is written
    if a.stride < 1:
        raise UsageError(f"--stride {a.stride}: must be at least 1")
    full = frames_of(load_scene(a.data, fov_deg=a.fov_deg), a.stride, a.max_frames)
    scene = full.resized(width=a.width, downscale=None if a.width is not None else a.downscale)
    if cfg.match_max_width and full.size[0] > max(cfg.match_max_width, scene.size[0]):
        full = full.resized(width=max(cfg.match_max_width, scene.size[0]))  # HD input: match at a bounded width
    from ctnerf_lite.ctnerf import split_frames

    n_train = len(split_frames(len(scene), cfg.test_every)[0])
    if n_train < cfg.n_init + 1:
        raise UsageError(f"{a.data}: {len(scene)} frames ({n_train} for training); CT-NeRF needs at least "
                         f"N_init + 1 = {cfg.n_init + 1} training frames")
    from ctnerf_lite.matchers import require

    require(cfg.matcher)  # a missing learned matcher is named now, not after the first frames
    from ctnerf_lite.ctnerf import estimate_background, resolve_background, uniform_background

    # 'auto' is decided once, here, so that --resume compares decided settings
    bg_name, bg_share = estimate_background(scene.images) if cfg.background == "auto" else (cfg.background, None)
    cfg = resolve_background(cfg.replace(background=bg_name), scene.images)
    fingerprint = input_fingerprint(a, scene)
    resume_state = None
    if ck.is_file():
        if not a.resume:
            raise UsageError(f"--out {out}: already holds a run; pass --resume to continue it or choose another --out")
        resume_state = load_checkpoint(ck)
        saved = resume_state["config"]
        diff = {k: (saved.get(k), v) for k, v in cfg.to_dict().items() if saved.get(k) != v and k != "device"}
        if diff:
            raise UsageError(f"--resume: the settings differ from the checkpoint's: {diff}")
        old = resume_state.get("fingerprint")
        if old is not None and old != fingerprint and not a.force_resume:
            what = [k for k in fingerprint if old.get(k) != fingerprint[k]]
            raise UsageError(f"--resume: {ck} was made from other input ({', '.join(what)} differ: "
                             f"{old.get('data')} vs {fingerprint['data']}); use another --out, or --force-resume")
        print(f"resuming from {ck} (frame {resume_state['done_frames']}, "
              f"{'finished' if resume_state['finished'] else 'in progress'})")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write there ({e.strerror})") from None
    sx = scene.size[0] / full.size[0]
    up = upsample_factor(full.size[0], cfg.match_upsample_below)
    print(f"{len(scene)} frames at {scene.size[0]}x{scene.size[1]} (matching at {full.size[0]}x{full.size[1]}"
          f"{f' x{up}' if up > 1 else ''}), preset {cfg.preset}, method {cfg.method}; "
          f"poses in the data are used for evaluation only")
    if bg_share is not None:
        print(f"background {cfg.background}: {100 * bg_share:.0f} % of the images' border "
              f"pixels are near white ({'composited on white' if cfg.white_bg else 'nothing composited'}; "
              f"--set background=white|black decides it)")
    colour = uniform_background(scene.images) if cfg.contour_px > 0 else "none"
    if colour != "none":
        print(f"contour band: a uniform {colour} background; the final BA leaves out matches within "
              f"{cfg.contour_px:g} px of it (--set contour_px=0 keeps them)")
    if cfg.device == "cpu" and scene.size[0] > 1024:
        print(f"note: training at {scene.size[0]} px wide on a CPU holds {scene.images.nbytes / 2**30:.1f} GiB of "
              f"images; the presets are measured at <= 400 px (--width 400)", file=sys.stderr)
    cache = out / "matches"

    def matcher(i, j):
        kw = {"upsample_below": cfg.match_upsample_below} if cfg.matcher in ("sift", "dense", "lightglue") else {}
        q, p, c = cached_match(full.images[i], full.images[j], cfg.matcher, cache_dir=cache, **kw)
        return q * sx, p * sx, c

    def dense_matcher(i, j):  # weak links' dense matches (cfg.dense_below), texture-checked
        q, p, c = cached_match(full.images[i], full.images[j], "dense", cache_dir=cache,
                               upsample_below=cfg.match_upsample_below, min_eig=DENSE_MIN_EIG)
        return q * sx, p * sx, c

    def judge_matcher(i, j):  # with --matcher dense the checks judge by SIFT matches (JUDGED_BY_SIFT)
        q, p, c = cached_match(full.images[i], full.images[j], "sift", cache_dir=cache,
                               upsample_below=cfg.match_upsample_below)
        return q * sx, p * sx, c

    last_write = {"end": 0.0, "took": 0.0}  # when the last checkpoint was written, and how long that took (s)

    def checkpoint(state):
        # A long run's checkpoint grows (300 frames: 70 MB); written after every frame it took a fifth of the
        # time. So after a frame it is written only once CHECKPOINT_MAX_SHARE of the time since the last write
        # covers the last write's cost; the finished state always is.
        since = time.perf_counter() - last_write["end"]
        if not state["finished"] and last_write["took"] > CHECKPOINT_MAX_SHARE * since:
            return
        t_write = time.perf_counter()
        tmp = ck.with_suffix(".tmp")
        state["fingerprint"] = fingerprint
        try:
            torch.save(state, tmp)
            os.replace(tmp, ck)
            write_log(out / "log.jsonl", state["log"])
            last_write["end"] = time.perf_counter()
            last_write["took"] = last_write["end"] - t_write
        except (OSError, RuntimeError) as e:  # torch reports a full disk as RuntimeError
            tmp.unlink(missing_ok=True)
            nospace = getattr(e, "errno", None) == 28 or "No space" in str(e) or "file write failed" in str(e)
            raise RunFailed(f"{ck}: could not write the checkpoint ("
                            f"{'no space left on the device' if nospace else e}); the previous checkpoint is "
                            f"intact, free some space and --resume") from None

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    t0 = time.perf_counter()
    try:
        res = run(scene.images, scene.Ks, cfg, matcher, dense_matcher=dense_matcher, judge_matcher=judge_matcher,
                  resume_state=resume_state,
                  checkpoint_fn=checkpoint, gt_depth=scene.depth, names=scene.names)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the last checkpoint is {ck}; continue with --resume", file=sys.stderr)
        return 130
    except FloatingPointError as e:
        msg = str(e).replace("the last checkpoint is intact", f"the last checkpoint in {ck} is intact"
                             if ck.is_file() else "no checkpoint was written yet")
        raise RunFailed(f"numerical failure: {msg} (check the settings, e.g. learning rates, near/far)") from None
    secs = time.perf_counter() - t0
    metrics = {"seconds": round(secs, 1)}
    report = registration_report(scene, res)
    if scene.c2w is not None:
        metrics.update(evaluate_poses(res, scene.c2w))
    write_outputs(out, scene, res, cfg, metrics, report)
    n, k = len(scene), report["registered"]
    msg = f"done in {secs:.0f} s: {k} of {n} frames registered -> {out / 'transforms.json'}"
    if scene.c2w is not None:
        if k >= 3:
            over = "Sim(3)-aligned, registered frames"
        elif k == 0:
            over = "every posed frame, Sim(3)-aligned on them: none registered"
        else:
            over = f"the {k} registered frames, Sim(3)-aligned on every posed frame: too few registered to align on"
        msg += (f"\nvs ground truth ({over}): mean rotation error "
                f"{metrics['rot_mean_deg']:.2f} deg, mean centre error {100 * metrics['trans_rel']:.2f} % of the "
                f"trajectory extent")
        sd = metrics["align_rot_sd_deg"]
        msg += f"; the centres fix the alignment's rotation to +- {sd:.2f} deg" if sd is not None else ""
    if res.keyframes is not None:
        msg += (f"\n{len(res.keyframes)} of {len(res.train)} training frames were keyframes (parallax >= "
                f"{cfg.keyframe_min_deg:g} deg between them); the frames between were registered on them")
    if report.get("rotation_sd_deg"):
        rs = report["rotation_sd_deg"]
        msg += (f"\nthe tracks fix each frame's rotation relative to the one before to +- {rs['relative_median']:.3f} "
                f"deg (median; largest {rs['relative_max']:.3f}): one sigma of the match noise, a lower bound (on the "
                f"development suite a link's true error is 2-10x it at the median)")
        if report.get("centre_sd"):
            cs = report["centre_sd"]
            msg += (f"; and its position to +- {100 * cs['relative_median']:.3f} % of the scene's depth (median; "
                    f"largest {100 * cs['relative_max']:.3f} %)")
    print(msg)
    loose = alignment_warning(metrics) if scene.c2w is not None else None
    if loose:
        print(loose, file=sys.stderr)
    if report["unregistered"]:
        names = ", ".join(f"{u['name']} ({u['reason']})" for u in report["unregistered"][:5])
        more = f" and {len(report['unregistered']) - 5} more" if len(report["unregistered"]) > 5 else ""
        print(f"warning: {n - k} of {n} frames could not be registered and are left out of transforms.json: "
              f"{names}{more}; see {out / 'report.json'}", file=sys.stderr)
    if report["parts"]:
        from ctnerf_lite.ctnerf import _span

        said = "; ".join(f"frames {_span(p['frame_index'])} -> {out / p['file']}" for p in report["parts"])
        n_parts = len(report["parts"])
        print(f"warning: the sequence was reconstructed in {n_parts + 1} parts that no link passing the checks ties "
              f"together: transforms.json holds the main one; the other{' ' + str(n_parts) if n_parts > 1 else ''}, "
              f"{'each ' if n_parts > 1 else ''}in axes and a scale of its own: {said}", file=sys.stderr)
    for w in report["warnings"][:5]:
        print(f"warning: {w['message']}", file=sys.stderr)
    if len(report["warnings"]) > 5:
        print(f"warning: {len(report['warnings']) - 5} more warnings in {out / 'report.json'}", file=sys.stderr)
    if too_few_registered(k, n, cfg.n_init):
        big = max(report["parts"], key=lambda p: len(p["frames"]), default=None)
        if big is not None and len(big["frames"]) > k:  # a model of more frames: say where it is
            from ctnerf_lite.ctnerf import _span

            more = (f"; its largest model is another part, frames {_span(big['frame_index'])} in axes and a scale of "
                    f"their own: {out / big['file']}")
        else:
            more = ""
        print(f"ctnerf-lite: error: {out}: the reconstruction failed: only {k} of {n} frames passed the "
              f"registration check (report.json lists why){more}", file=sys.stderr)
        return 1
    return 0


def load_run(out: Path, data: str | None = None):
    """The DATA of run folder ``out``, loaded as the run loaded it (its checkpoint's fingerprint), and the
    checkpoint (or None).  Refuses when the images differ from the run's."""
    import hashlib

    import numpy as np

    from data_tools import load_scene

    out = Path(out)
    if not (out / "transforms.json").is_file():
        raise UsageError(f"{out}: no transforms.json (not a finished ctnerf-lite run folder)")
    state = load_checkpoint(out / "checkpoint.pt") if (out / "checkpoint.pt").is_file() else None
    fp = (state or {}).get("fingerprint") or {}
    data = data or fp.get("data")
    if not data:
        raise UsageError(f"{out}: pass DATA (the run's checkpoint does not name it)")
    scene = frames_of(load_scene(data, fov_deg=fp.get("fov_deg")), fp.get("stride", 1), fp.get("max_frames"))
    scene = scene.resized(width=fp.get("width"), downscale=None if fp.get("width") else (fp.get("downscale") or 1))
    if fp.get("images_sha1"):
        h = hashlib.sha1(np.ascontiguousarray(scene.images).tobytes()).hexdigest()
        if h != fp["images_sha1"]:
            raise UsageError(f"{data}: not the images run {out} was made from (their hash differs)")
    return scene, state


def cmd_eval(a) -> int:
    import json

    from ctnerf_lite.evaluation import evaluate, summary_line

    scene, state = load_run(Path(a.out), a.data)
    if scene.c2w is None and not a.json:
        print(f"note: {a.data or 'DATA'} has no ground-truth poses: image metrics only", file=sys.stderr)
    try:
        if a.iters < 0 or not a.lr > 0:
            raise UsageError(f"--iters {a.iters} / --lr {a.lr}: need iters >= 0 and lr > 0")
        r = evaluate(Path(a.out), scene, a.align, a.test_init, a.iters, state=state, lr=a.lr,
                     frames="all" if a.all_frames else "registered")
    except ValueError as e:
        raise RunFailed(f"{a.out}: {e}") from None
    (Path(a.out) / "eval.json").write_text(json.dumps(r, indent=2))
    for k in ("test_note", "lpips_note", "images_note"):
        if r.get(k) and not a.json:
            print(f"note: {r[k]}", file=sys.stderr)
    if a.plots and not r.get("failed"):
        from ctnerf_lite.viz import eval_figures

        for path in eval_figures(Path(a.out), scene, r, state):
            print(f"figure: {path}", file=sys.stderr)
    print(json.dumps(r) if a.json else summary_line(r))
    return 1 if r.get("failed") else 0


def cmd_table(a) -> int:
    import json

    from ctnerf_lite.evaluation import evaluate, results_table

    rows = []
    for out in a.outs:
        cached = Path(out) / "eval.json"
        want = "all" if a.all_frames else "registered"
        r = json.loads(cached.read_text()) if cached.is_file() and not a.fresh else {}
        if r.get("align") != a.align or r.get("frames", "registered") != want:
            scene, state = load_run(Path(out), a.data)
            r = evaluate(Path(out), scene, a.align, state=state, frames=want)
            cached.write_text(json.dumps(r, indent=2))
        r["label"] = Path(out).name
        rows.append(r)
    md, csv = results_table(rows)
    print(md, end="")
    if a.csv:
        Path(a.csv).write_text(csv)
        print(f"csv: {a.csv}", file=sys.stderr)
    return 0


def cmd_export(a) -> int:
    from ctnerf_lite.evaluation import export

    if not (Path(a.out) / "transforms.json").is_file():
        raise UsageError(f"{a.out}: no transforms.json (not a finished ctnerf-lite run folder)")
    path = export(Path(a.out), a.format, Path(a.to))
    print(f"wrote {a.format} to {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from data_tools.synth import VARIANTS

    ap = argparse.ArgumentParser(prog="ctnerf-lite", description="CT-NeRF: incremental NeRF and poses from RGB only")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="render a synthetic sequence (nerfstudio folder with exact depth)")
    s.add_argument("out", help="a new folder: images/, depth/ (exact z-depth, .npy) and transforms.json")
    s.add_argument("--trajectory", default="orbit", choices=["orbit", "free", "forward", "walk"],
                   help="camera path: orbit (default), free (hand-held, 3-20 deg steps, roll), forward, walk (past the "
                        "objects, looking ahead)")
    s.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    s.add_argument("--size", type=_size, default=(160, 120), help="WxH, e.g. 160x120")
    s.add_argument("--seed", type=int, default=0,
                   help="shifts the textures and the orbit's phase and draws the free path (default 0)")
    s.add_argument("--ss", type=int, default=3, help="supersampling per axis (anti-aliasing)")
    s.add_argument("--variant", default="room", choices=list(VARIANTS),
                   help="scene: room (default), weak texture, repetitive texture, distant background, small objects "
                        "on a table, dark background (object-centric), light (lighting change along the path)")
    s.add_argument("--arc-deg", type=float, default=360.0, help="orbit span in degrees (frames are arc/N apart)")
    s.add_argument("--video-every", type=int, default=0,
                   help="write a video instead: FRAMES x N frames as OUT/source.mp4, some smeared, and the FRAMES "
                        "that `frames` keeps (the sharpest of every N) with their true poses")
    s.add_argument("--blur-share", type=float, default=0.5, help="with --video-every: share of frames smeared")
    s.add_argument("--no-sharpest", action="store_true", help="with --video-every: keep each window's first frame")
    s.set_defaults(fn=cmd_synth)
    f = sub.add_parser("frames", help="cut a video into an image folder for run (the sharpest frame of every N)")
    f.add_argument("video", help="a video file OpenCV can read (mp4, mov, avi, ...)")
    f.add_argument("out", help="a new or empty folder")
    f.add_argument("--fps", type=float, default=2.0, help="frames kept per second of video (default 2)")
    f.add_argument("--every", type=int, default=None, help="keep one frame of every N instead of --fps")
    f.add_argument("--no-sharpest", action="store_true", help="keep each window's first frame, not its sharpest")
    f.add_argument("--width", type=int, default=None, help="resize the frames to this width (default: the video's)")
    f.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    f.add_argument("--ext", choices=["png", "jpg"], default="png",
                   help="image format of the frames: png (default) or jpg")
    f.add_argument("--start", type=float, default=0.0, help="skip the video before this time (seconds)")
    f.add_argument("--end", type=float, default=None, help="stop at this time (seconds)")
    f.set_defaults(fn=cmd_frames)
    i = sub.add_parser("info", help="describe a scene folder")
    i.add_argument("path", help="a scene folder (any layout `run` reads) or a transforms.json")
    i.add_argument("--downscale", type=float, default=1, help="describe the scene at 1/N of its resolution")
    i.add_argument("--fov-deg", type=float, default=None, help="horizontal field of view for a plain image folder")
    i.set_defaults(fn=cmd_info)
    r = sub.add_parser("run", help="estimate every pose and a field from the images of DATA (RGB only)")
    r.add_argument("data", help="the images: nerfstudio/Blender transforms.json, LLFF, COLMAP, IDR/NeuS (DTU), "
                                "Middlebury, Free-Dataset, or a plain image folder (K from --fov-deg or the EXIF "
                                "focal length); known poses are used only for metrics.json, never for training")
    r.add_argument("--out", required=True, help="run folder: transforms.json, report.json, log.jsonl, checkpoint.pt "
                                                "(a new or empty folder, or --resume)")
    r.add_argument("--preset", default="lite", choices=["smoke", "lite", "paper_nerfbuster", "paper_free"],
                   help="named hyper-parameters: smoke (tests, seconds), lite (a CPU; default), paper_nerfbuster and "
                        "paper_free (the paper's, for a GPU)")
    r.add_argument("--method", default="ctnerf", choices=["ctnerf", "barf", "cf-nerf"],
                   help="ctnerf (default), or a baseline in the same harness: barf (every frame at once from identity, "
                        "photometric), cf-nerf (incremental, photometric, no window BA)")
    r.add_argument("--no-reproj", action="store_true", help="ablation: photometric loss only")
    r.add_argument("--no-tracking", action="store_true", help="ablation: skip the tracking stage")
    r.add_argument("--no-window", action="store_true", help="ablation: skip window BA")
    r.add_argument("--no-global", action="store_true", help="ablation: skip global BA")
    r.add_argument("--matcher", default="sift", choices=["sift", "dense", "lightglue", "roma"],
                   help="correspondences: sift (OpenCV; default), dense (DIS optical flow, checked by SIFT's epipolar "
                        "geometry), lightglue (DISK + LightGlue, "
                        "needs their weights), roma (needs its weights); missing weights are an error, never a "
                        "silent fallback")
    r.add_argument("--edges", choices=["neighbors", "near", "loop"], default=None,
                   help="frame pairs in the correspondence losses: neighbors (the paper), near (+ i-2, i-3), loop "
                        "(+ keyframes; the default)")
    r.add_argument("--track-init", choices=["previous", "pnp", "best"], default=None,
                   help="start of each new pose: previous (P_{i-1}, the paper), pnp (PnP-RANSAC on the rendered "
                        "depth), best (PnP or the essential-matrix rotation, the lower epipolar error; the default)")
    r.add_argument("--init-rot", choices=["fixed", "essential"], default=None,
                   help="rotations of the first N_init frames: fixed (identity, the paper) or essential (from the "
                        "essential matrix; the default)")
    r.add_argument("--paper-schedule", action="store_true",
                   help="the paper's choice for every beyond-the-paper lever (neighbour edges, P_{i-1} start, fixed "
                        "first rotations, no epipolar term, fixed bounds); explicit flags still win")
    r.add_argument("--test-every", type=int, default=0,
                   help="hold out every n-th frame as a test view, posed afterwards against the frozen field "
                        "(8: the paper's protocol; default 0: every frame trains, as a pose tool should)")
    r.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    r.add_argument("--seed", type=int, default=0, help="random seed; a CPU run is deterministic for a seed (default 0)")
    r.add_argument("--downscale", type=float, default=1, help="train at 1/N of the images' resolution (default 1)")
    r.add_argument("--width", type=int, default=None, help="train at this width, K scaled exactly (instead of "
                                                           "--downscale; 400 suits a CPU)")
    r.add_argument("--stride", type=int, default=1, help="use every N-th frame of the sequence (before --max-frames)")
    r.add_argument("--max-frames", type=int, default=None, help="use only the first N frames (after --stride)")
    r.add_argument("--fov-deg", type=float, default=None, help="horizontal field of view for a plain image folder")
    r.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    r.add_argument("--force-resume", action="store_true",
                   help="resume even though the input differs from the checkpoint's (you know why)")
    r.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override any config field")
    r.set_defaults(fn=cmd_run)
    e = sub.add_parser("eval", help="pose errors, test views after test-time pose optimisation, image metrics")
    e.add_argument("out", help="a run folder (transforms.json, checkpoint.pt)")
    e.add_argument("data", nargs="?", default=None, help="the run's DATA (default: the path its checkpoint names)")
    e.add_argument("--json", action="store_true", help="print one JSON object (the schema is in the README)")
    e.add_argument("--align", choices=["sim3", "sim3-rot"], default="sim3",
                   help="sim3: Sim(3) on the camera centres (BARF; default); sim3-rot: with one point along each "
                        "optical axis too (CF-NeRF)")
    e.add_argument("--test-init", choices=["run", "neighbor", "sim3"], default="run",
                   help="start of each test pose: run, the run's own (its matches; default); neighbor, the nearest "
                        "training frame (the paper's); sim3, its GT mapped by the alignment (BARF's)")
    e.add_argument("--iters", type=int, default=100, help="test-time pose optimisation iterations per test view")
    e.add_argument("--lr", type=float, default=3e-3, help="test-time pose learning rate")
    e.add_argument("--all-frames", action="store_true",
                   help="judge every frame's pose from the checkpoint, registration check ignored (as papers count)")
    e.add_argument("--plots", action="store_true", help="also write the figures (aligned cameras, renders, "
                                                        "per-frame errors, interpolated path) into OUT/figures")
    e.set_defaults(fn=cmd_eval)
    t = sub.add_parser("table", help="results table (paper layout) of several run folders")
    t.add_argument("outs", nargs="+", metavar="OUT", help="run folders, one row each")
    t.add_argument("--data", default=None, help="the runs' DATA (default: each checkpoint's)")
    t.add_argument("--align", choices=["sim3", "sim3-rot"], default="sim3",
                   help="sim3: Sim(3) on the camera centres (default); sim3-rot: with one point along each "
                        "optical axis too")
    t.add_argument("--csv", default=None, help="also write the table as CSV here")
    t.add_argument("--all-frames", action="store_true", help="every frame's pose from the checkpoints")
    t.add_argument("--fresh", action="store_true", help="evaluate again even where OUT/eval.json exists")
    t.set_defaults(fn=cmd_table)
    x = sub.add_parser("export", help="write a run's cameras as nerfstudio, COLMAP text or TUM")
    x.add_argument("out", help="a finished run folder")
    x.add_argument("--format", choices=["nerfstudio", "colmap", "tum"], required=True,
                   help="nerfstudio: transforms.json (OpenGL axes); colmap: a text model (cameras, images, empty "
                        "points3D); tum: a trajectory (t tx ty tz qx qy qz qw, camera to world)")
    x.add_argument("--to", required=True, help="output folder")
    x.set_defaults(fn=cmd_export)
    d = sub.add_parser("demo", help="the main job on the embedded default scene")
    d.add_argument("--out", default="runs/demo", help="folder for the scene (OUT/scene) and the run (OUT/ctnerf); "
                                                      "default runs/demo")
    d.add_argument("--preset", default="lite", choices=["smoke", "lite"], help="lite (default) or smoke (seconds)")
    d.add_argument("--no-figures", action="store_true", help="skip the evaluation figures at the end")
    d.set_defaults(fn=cmd_demo)
    return ap


def main(argv=None) -> int:
    """Run a subcommand; every user-facing failure is one line ``ctnerf-lite: error: <what>: <cause>`` with exit
    2 (bad input) or 1 (the run failed); ``--debug`` shows the traceback instead."""
    from ctnerf_lite.config import ConfigError
    from ctnerf_lite.matchers import MatcherUnavailable
    from data_tools import SceneError

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [x for x in argv if x != "--debug"]
    a = build_parser().parse_args(argv)

    try:
        return a.fn(a)
    except Exception as e:  # KeyboardInterrupt is not an Exception: cmd_run answers it with exit 130
        if debug:
            raise
        if isinstance(e, (SceneError, UsageError, ConfigError)):
            msg, code = str(e), 2
        elif isinstance(e, MatcherUnavailable):
            msg, code = f"--matcher {getattr(a, 'matcher', '')}: {e}", 2
        elif isinstance(e, RunFailed):
            msg, code = str(e), 1
        elif isinstance(e, OSError):
            msg, code = f"{e.filename or ''}: {e.strerror or e}", 1
        else:  # a bug: one line, and how to see more
            msg, code = f"internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", 1
        print(f"ctnerf-lite: error: {msg}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
