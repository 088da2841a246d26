"""Evaluation of a run folder: the paper's protocol made explicit (``ctnerf-lite eval | table | export``).

The method's pieces (Sim(3) alignment, pose errors, rendering, test-time pose optimisation, PSNR / SSIM) live in
``ctnerf.py``; this module reads a run's OUT folder and its DATA, puts those pieces together in the order of the
paper's supplementary "Testing methods", and writes the JSON object, the results table and the exports.

Protocol, as the numbers are computed:
1. Pose errors over every frame with a ground-truth pose and an estimate ("registered": the frames written to
   transforms.json), after a Sim(3) fit of the camera centres (``align="sim3"``, BARF) or of the centres and one
   point along each optical axis (``"sim3-rot"``, CF-NeRF).  Rotation error in degrees, camera-centre error in
   ground-truth units and relative to the trajectory's extent, and BARF's world-to-camera translation error.
2. Test views (the held-out frames of ``--test-every``): each pose starts from the pose the run gave it (its
   matches to training frames, then tracking against the frozen field: ``test_init="run"``, the default), from
   the nearest training frame (``"neighbor"``, the paper's) or from its ground truth mapped into the run's frame
   by the inverse of that Sim(3) (``"sim3"``, BARF's), then test-time pose optimisation (only that pose moves,
   field frozen, photometric loss, ``iters`` Adam steps at ``lr``), then PSNR / SSIM (and LPIPS when its weights
   are installed) on the full image.  Without held-out frames the training views are measured and labelled
   ``train``, never ``test``.  Photometric test-time optimisation from a neighbour 12 degrees away converges
   only part of the way on a CPU-sized field (measured: 10-14 degrees left after 100 steps at 1e-3, 2-14 after
   300 at 3e-3; PSNR 18.2 -> 19.2-19.8): the start decides much of what a test PSNR means.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from .ctnerf import (
    Optimiser,
    Sim3,
    align_sim3,
    alignment_rotation_sd_deg,
    make_optimiser,
    pose_errors,
    psnr,
    relative_rotation_errors_deg,
    render_image,
    ssim,
)

# --------------------------------------------------------------------------------------------- estimates


def read_estimate(out: Path, names: list) -> tuple[np.ndarray, dict]:
    """The poses a run wrote (OUT/transforms.json, or a transforms.json path) matched to the DATA frames by name.

    -> (c2w [N,4,4] OpenCV axes, NaN for frames without an estimate, the file's ``ctnerf`` block or {}).
    Works for any nerfstudio transforms.json (COLMAP's, another tool's): frames are matched on the file stem.
    """
    from data_tools.scene import gl_to_cv

    path = Path(out) / "transforms.json" if Path(out).is_dir() else Path(out)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no transforms.json (is this a ctnerf-lite run folder?)")
    meta = json.loads(path.read_text())
    index = {Path(n).stem: k for k, n in enumerate(names)}
    c2w = np.full((len(names), 4, 4), np.nan)
    for fr in meta.get("frames", []):
        k = index.get(Path(fr["file_path"]).stem)
        if k is not None:
            c2w[k] = gl_to_cv(np.asarray(fr["transform_matrix"], np.float64))
    return c2w, meta.get("ctnerf", {})


def sim3_inverse(sim: Sim3) -> Sim3:
    """x_est = R^T (x_gt - t) / s: the similarity that maps ground truth into the run's frame."""
    return Sim3(1.0 / sim.s, sim.R.T, -sim.R.T @ sim.t / sim.s)


# --------------------------------------------------------------------------------------------- pose errors


def pose_report(est_c2w: np.ndarray, gt_c2w: np.ndarray, names: list, align: str = "sim3",
                train: list | None = None) -> dict:
    """Pose errors of the frames with a finite estimate after the chosen alignment (see the module docstring).

    est_c2w, gt_c2w [N,4,4] (NaN rows: no estimate); the alignment is fitted on ``train`` frames when given (held-out
    frames never choose it).  -> the pose part of the eval JSON (+ "sim3": the alignment used).
    """
    if align not in ("sim3", "sim3-rot"):
        raise ValueError(f"align must be 'sim3' or 'sim3-rot', got {align!r}")
    ok = np.flatnonzero(np.isfinite(est_c2w.reshape(len(est_c2w), -1)).all(1))
    fit = [i for i in ok if train is None or i in set(train)]
    if len(fit) < 3:
        raise ValueError(f"only {len(fit)} frames have an estimate: too few to align (3 needed)")
    sim = align_sim3(est_c2w[fit], gt_c2w[fit], with_rotation=align == "sim3-rot")
    # how firmly the centres fix that alignment's rotation (sim3 only: sim3-rot also fits the orientations)
    sd = alignment_rotation_sd_deg(est_c2w[fit], gt_c2w[fit], sim) if align == "sim3" else None
    e = pose_errors(est_c2w[ok], gt_c2w[ok], align=sim)
    C = gt_c2w[:, :3, 3]
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    per = [{"name": names[i], "rot_err_deg": None, "trans_err": None} for i in range(len(names))]
    for n, i in enumerate(ok):
        per[i].update(rot_err_deg=float(e["rot_deg"][n]), trans_err=float(e["trans"][n]),
                      trans_err_w2c=float(e["trans_w2c"][n]))
    return {"n_frames": len(names), "registered": int(len(ok)), "align": align,
            "rot_err_deg_mean": float(e["rot_deg"].mean()), "rot_err_deg_median": float(np.median(e["rot_deg"])),
            "trans_err_mean": float(e["trans"].mean()), "trans_err_rel_mean": float(e["trans"].mean() / extent),
            "trans_err_w2c_mean": float(e["trans_w2c_mean"]), "extent": extent, "align_rot_sd_deg": sd,
            "rel_rot_err_deg_mean": float(relative_rotation_errors_deg(est_c2w[ok], gt_c2w[ok]).mean()),
            "per_frame": per, "sim3": sim}


# --------------------------------------------------------------------------------------------- image metrics


def lpips_fn():
    """LPIPS (AlexNet) when the ``lpips`` package and its backbone weights are installed locally, else
    (None, one line naming what is missing).  Nothing is downloaded."""
    import os

    try:
        import lpips  # noqa: F401
    except ImportError:
        return None, "LPIPS not computed: the `lpips` package is not installed (pip install lpips, with its " \
                     "AlexNet weights in $TORCH_HOME/hub/checkpoints)"
    home = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch")) / "hub" / "checkpoints"
    if not any(home.glob("alexnet-*.pth")):
        return None, f"LPIPS not computed: the AlexNet backbone weights are not in {home} (nothing is downloaded)"
    import lpips

    net = lpips.LPIPS(net="alex", verbose=False)

    def f(a, b):  # [H,W,3] in [0,1]
        t = lambda x: x.permute(2, 0, 1)[None] * 2 - 1  # noqa: E731
        with torch.no_grad():
            return float(net(t(a), t(b)))

    return f, ""


def depth_rel_error(pred: torch.Tensor, gt: torch.Tensor, scale: float) -> float:
    """Median |s z_pred - z_gt| / z_gt over pixels with ground-truth depth (s: the run's units -> GT units)."""
    m = torch.isfinite(gt) & (gt > 0)
    if not m.any():
        return float("nan")
    return float(((pred[m] * scale - gt[m]).abs() / gt[m]).median())


def restore(state: dict, images, Ks) -> Optimiser:
    """The optimiser of a checkpoint (field, poses, bounds) over the run's training-resolution images."""
    from .config import Config

    saved = dict(state["config"])
    saved.setdefault("background", "white" if saved.get("white_bg") else "black")  # checkpoints before the field
    cfg = Config(**saved)
    opt = make_optimiser(images, Ks, cfg, matcher=None)
    opt.load_state_dict(state)
    return opt


def view_metrics(opt: Optimiser, scene, frames: list, sim: Sim3 | None, test_init: str = "run",
                 iters: int = 100, optimise: bool = True, lp=None, lr: float = 3e-3) -> dict:
    """Render ``frames`` after (optional) test-time pose optimisation and compare with the images.

    -> {"psnr", "ssim", "lpips", "psnr_before", "n", "per_frame": [...], "depth_rel_err_median"}.  ``psnr_before``
    is the same metric at the initial poses (what test-time optimisation bought).
    """
    W, H = scene.size
    rows, z_err = [], []
    train = [k for k in opt.active]
    for i in frames:
        if optimise:
            if test_init == "sim3":
                if sim is None or scene.c2w is None:
                    raise ValueError("--test-init sim3 needs ground-truth poses")
                start = sim3_inverse(sim).apply_c2w(scene.c2w[i:i + 1])[0]
            elif test_init == "neighbor":
                nb = min(train, key=lambda k: (abs(k - i), k))
                start = opt.poses([nb])[0].detach().double().numpy()
            elif test_init == "run":  # the pose the run gave the held-out frame (its matches, then tracking)
                start = opt.poses([i])[0].detach().double().numpy()
            else:
                raise ValueError(f"test_init must be 'run', 'neighbor' or 'sim3', got {test_init!r}")
            opt.poses.set(i, torch.as_tensor(start, dtype=torch.float32))
        img = torch.as_tensor(scene.images[i], dtype=torch.float32)

        def render():
            with torch.no_grad():
                return render_image(opt.field, opt.poses([i])[0], opt.Ks[i], W, H, opt.box, opt.near, opt.far,
                                    opt.cfg.n_samples, None, white_bg=opt.cfg.white_bg)

        before = psnr(render()["rgb"], img) if optimise else None
        if optimise and iters > 0:
            opt.test_time_pose(i, iters, lr)
        out = render()
        rec = {"frame": int(i), "name": scene.names[i], "psnr": psnr(out["rgb"], img), "ssim": ssim(out["rgb"], img),
               "lpips": lp(out["rgb"], img) if lp else None, "psnr_before": before}
        if scene.depth is not None and sim is not None:
            rec["depth_rel_err"] = depth_rel_error(out["depth"], torch.as_tensor(scene.depth[i]), sim.s)
            z_err.append(rec["depth_rel_err"])
        rows.append(rec)
    mean = lambda k: (float(np.mean([r[k] for r in rows])) if rows and rows[0][k] is not None else None)  # noqa
    return {"psnr": mean("psnr"), "ssim": mean("ssim"), "lpips": mean("lpips"), "psnr_before": mean("psnr_before"),
            "n": len(rows), "per_frame": rows,
            "depth_rel_err_median": float(np.nanmedian(z_err)) if z_err else None}


# --------------------------------------------------------------------------------------------- one run


def checkpoint_poses(state: dict) -> np.ndarray:
    """Every processed frame's pose in a checkpoint, registration check ignored (deferred frames: NaN)."""
    from .ctnerf import compose_update, exact_rotations

    P = exact_rotations(compose_update(state["poses"]["base"], state["poses"]["xi"]).detach().double().numpy())
    P[sorted(state.get("deferred", {}))] = np.nan
    return P


def evaluate(out: Path, scene, align: str = "sim3", test_init: str = "run", iters: int = 100,
             max_train_views: int = 8, state: dict | None = None, lr: float = 3e-3,
             frames: str = "registered") -> dict:
    """The eval JSON of run folder ``out`` against ``scene`` (loaded as the run loaded it; see the module doc).

    ``state``: the run's checkpoint (image metrics need its field; without one only pose errors are given).
    ``frames``: "registered" (the frames in transforms.json, those that passed the run's registration check) or
    "all" (every frame's pose from the checkpoint, as papers' tables count them: a baseline is judged on all).
    A run with fewer than 3 frames to align is reported as failed (``"failed"``: why), with no errors.
    """
    est, meta = read_estimate(out, scene.names)
    if frames == "all":
        if state is None:
            raise ValueError("frames='all' needs the run's checkpoint.pt")
        est = checkpoint_poses(state)
    train = meta.get("train")
    test = [i for i in meta.get("test", []) if np.isfinite(est[i]).all()]
    res: dict = {"run": str(out), "method": meta.get("method"), "preset": meta.get("preset"), "frames": frames}
    sim = None
    if scene.c2w is not None:
        try:
            pr = pose_report(est, scene.c2w, scene.names, align, train)
        except ValueError as e:
            n = int(np.isfinite(est.reshape(len(est), -1)).all(1).sum())
            res.update(n_frames=len(scene), registered=n, align=align, rot_err_deg_mean=None,
                       rot_err_deg_median=None, trans_err_mean=None, trans_err_rel_mean=None,
                       trans_err_w2c_mean=None, per_frame=[], test=None, train_views=None,
                       depth_rel_err_median=None, failed=f"the run failed: {e} (its report.json says why)")
            return res
        sim = pr.pop("sim3")
        res.update(pr)
    else:
        res.update(n_frames=len(scene), registered=int(np.isfinite(est[:, 0, 0]).sum()), align=None,
                   note="no ground-truth poses in DATA: no pose errors")
    res["test"], res["train_views"] = None, None
    if state is None:
        res["images_note"] = "no checkpoint.pt in the run folder: no image metrics"
        return res
    opt = restore(state, scene.images, scene.Ks)
    lp, lp_note = lpips_fn()
    if lp_note:
        res["lpips_note"] = lp_note
    if test:
        t = view_metrics(opt, scene, test, sim, test_init, iters, True, lp, lr)
        res["test"] = dict(t, init=test_init, iterations=iters, lr=lr)
        if scene.c2w is not None:  # the test poses after test-time optimisation, same alignment
            P = opt.poses().detach().double().numpy()
            e = pose_errors(P[test], scene.c2w[test], align=sim)
            res["test"]["rot_err_deg_mean"] = float(e["rot_deg"].mean())
        res["depth_rel_err_median"] = t["depth_rel_err_median"]
    else:
        res["test_note"] = "the run held out no frames (--test-every 0): the image metrics are of training views"
        reg = [i for i in range(len(scene)) if np.isfinite(est[i]).all()]
        pick = [reg[int(round(k))] for k in np.linspace(0, len(reg) - 1, min(max_train_views, len(reg)))]
        t = view_metrics(opt, scene, sorted(set(pick)), sim, optimise=False, lp=lp)
        res["train_views"] = t
        res["depth_rel_err_median"] = t["depth_rel_err_median"]
    return res


def summary_line(r: dict) -> str:
    """One line of numbers for a terminal."""
    if r.get("failed"):
        return f"{r['registered']}/{r['n_frames']} frames: {r['failed']}"
    parts = [f"{r['registered']}/{r['n_frames']} frames"]
    if r.get("rot_err_deg_mean") is not None:
        parts += [f"rotation {r['rot_err_deg_mean']:.3f} deg (median {r['rot_err_deg_median']:.3f})",
                  f"centre {r['trans_err_mean']:.4g} ({100 * r['trans_err_rel_mean']:.2f} % of extent)",
                  f"w2c t {r['trans_err_w2c_mean']:.4g} [{r['align']}"
                  + (f", rotation fixed to +- {r['align_rot_sd_deg']:.3f} deg]" if r.get("align_rot_sd_deg") is not None
                     else "]")]
    for key, label in (("test", "test"), ("train_views", "train views")):
        t = r.get(key)
        if t:
            extra = f" (before test-time optimisation {t['psnr_before']:.2f})" if t.get("psnr_before") else ""
            lpv = f", LPIPS {t['lpips']:.3f}" if t.get("lpips") is not None else ""
            parts.append(f"{label}: PSNR {t['psnr']:.2f}{extra}, SSIM {t['ssim']:.3f}{lpv} on {t['n']} views")
    return "; ".join(parts)


# --------------------------------------------------------------------------------------------- table, exports


def results_table(rows: list) -> tuple[str, str]:
    """The paper's layout: one row per run; ΔR (deg), ΔT (centre, GT units), PSNR, SSIM, LPIPS.

    rows: eval dicts with a "label".  -> (markdown, csv).
    """
    def img(r, k):
        t = r.get("test") or r.get("train_views") or {}
        return t.get(k)

    def f(v, fmt):
        return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)

    md = ["| run | registered | ΔR (°) | ΔT (centre) | ΔT (% extent) | PSNR | SSIM | LPIPS | views |",
          "|---|---|---|---|---|---|---|---|---|"]
    csv = ["run,registered,n_frames,rot_err_deg,trans_err,trans_err_rel,psnr,ssim,lpips,views"]
    for r in rows:
        views = "test" if r.get("test") else ("train" if r.get("train_views") else "")
        md.append(f"| {r['label']} | {r['registered']}/{r['n_frames']} | {f(r.get('rot_err_deg_mean'), '{:.3f}')} | "
                  f"{f(r.get('trans_err_mean'), '{:.4f}')} | "
                  f"{f(None if r.get('trans_err_rel_mean') is None else 100 * r['trans_err_rel_mean'], '{:.2f}')} | "
                  f"{f(img(r, 'psnr'), '{:.2f}')} | {f(img(r, 'ssim'), '{:.3f}')} | {f(img(r, 'lpips'), '{:.3f}')} | "
                  f"{views} |")
        csv.append(",".join(str(v) for v in (
            r["label"], r["registered"], r["n_frames"], r.get("rot_err_deg_mean"), r.get("trans_err_mean"),
            r.get("trans_err_rel_mean"), img(r, "psnr"), img(r, "ssim"), img(r, "lpips"), views)))
    return "\n".join(md) + "\n", "\n".join(csv) + "\n"


def read_run_cameras(out: Path):
    """(names, Ks [M,3,3], c2w [M,4,4] OpenCV, size, file_paths) of the frames a run wrote to transforms.json."""
    from data_tools.readers import _intrinsics_from_json
    from data_tools.scene import gl_to_cv

    path = Path(out) / "transforms.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no transforms.json (is this a ctnerf-lite run folder?)")
    meta = json.loads(path.read_text())
    size = (int(meta["w"]), int(meta["h"]))
    names, Ks, c2w, fps = [], [], [], []
    for fr in meta["frames"]:
        K, _ = _intrinsics_from_json(meta, fr, size, path)
        names.append(Path(fr["file_path"]).stem)
        Ks.append(K)
        c2w.append(gl_to_cv(np.asarray(fr["transform_matrix"], np.float64)))
        fps.append(fr["file_path"])
    return names, np.stack(Ks), np.stack(c2w), size, fps


def export(out: Path, fmt: str, to: Path) -> Path:
    """Write a run's registered cameras as ``nerfstudio`` (transforms.json), ``colmap`` (text model: cameras.txt,
    images.txt, empty points3D.txt) or ``tum`` (trajectory.tum: t tx ty tz qx qy qz qw, c2w).  -> the path."""
    from data_tools.writers import save_colmap_text, save_transforms, save_tum

    names, Ks, c2w, size, fps = read_run_cameras(out)
    to = Path(to)
    to.mkdir(parents=True, exist_ok=True)
    if fmt == "nerfstudio":
        return save_transforms(to / "transforms.json", names, Ks, c2w, size, file_paths=fps)
    if fmt == "colmap":
        return save_colmap_text(to, names, Ks, c2w, size, file_paths=fps)
    if fmt == "tum":
        return save_tum(to / "trajectory.tum", c2w)
    raise ValueError(f"--format must be nerfstudio, colmap or tum, got {fmt!r}")


# --------------------------------------------------------------------------------------------- interpolated path


def interpolate_path(c2w: np.ndarray, n_between: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A smooth camera path through poses c2w [N,4,4] (in order): a cubic spline on the centres and spherical
    linear interpolation (slerp) of the rotations, with ``n_between`` views between consecutive poses (paper Fig. 5:
    where poses are wrong, the views between frames break).  -> (path [M,4,4], its parameter t [M] in frame units,
    integers at the input poses)."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    c2w = np.asarray(c2w, np.float64)
    n = len(c2w)
    if n < 2:
        raise ValueError("interpolate_path needs at least 2 poses")
    k = np.arange(n, dtype=np.float64)
    t = np.linspace(0, n - 1, (n - 1) * (n_between + 1) + 1)
    C = CubicSpline(k, c2w[:, :3, 3], bc_type="natural")(t) if n > 2 else \
        (c2w[0, :3, 3] + np.outer(t, c2w[1, :3, 3] - c2w[0, :3, 3]))
    R = Slerp(k, Rotation.from_matrix(c2w[:, :3, :3]))(t).as_matrix()
    path = np.repeat(np.eye(4)[None], len(t), 0)
    path[:, :3, :3], path[:, :3, 3] = R, C
    return path, t


def render_path(opt: Optimiser, path: np.ndarray, K: np.ndarray, size) -> np.ndarray:
    """Render the finished field along ``path`` [M,4,4] with intrinsics K [3,3].  -> RGB [M,H,W,3] in [0,1]."""
    W, H = size
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32)
    out = []
    with torch.no_grad():
        for P in path:
            r = render_image(opt.field, torch.as_tensor(P, dtype=torch.float32), Kt, W, H, opt.box, opt.near, opt.far,
                             opt.cfg.n_samples, None, white_bg=opt.cfg.white_bg)
            out.append(r["rgb"].clamp(0, 1).numpy())
    return np.stack(out)
