"""COLMAP (pycolmap) on the same images and intrinsics as a ctnerf-lite run: the suite's reference column.

    python benchmarks/colmap_baseline.py DATA [--width W | --downscale N] [--max-frames N] [--out DIR]

pycolmap is optional (the ``bench`` extra).  Intrinsics are the scene's own (PINHOLE per frame, held fixed
in bundle adjustment), so COLMAP and ctnerf-lite solve the same problem: poses from pixels.  Features: SIFT
(COLMAP's defaults), exhaustive matching, incremental mapping; the largest model is evaluated.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def available() -> bool:
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        return False
    return True


def run_colmap(scene, workdir=None, threads: int = 2) -> dict:
    """Reconstruct ``scene`` (a data_tools Scene, images at the resolution to use) with COLMAP.

    -> {"c2w": [N,4,4] with NaN for unregistered frames, "registered": int, "seconds": float}.
    """
    import cv2
    import pycolmap

    pycolmap.logging.minloglevel = 3  # fatal only: the suite prints one table, not COLMAP's log
    tmp = Path(workdir or tempfile.mkdtemp(prefix="colmap_"))
    img_dir, db, sparse = tmp / "images", tmp / "database.db", tmp / "sparse"
    if tmp.exists():
        shutil.rmtree(tmp)
    img_dir.mkdir(parents=True)
    sparse.mkdir()
    names = [f"{i:05d}.png" for i in range(len(scene))]
    for n, im in zip(names, scene.images):
        cv2.imwrite(str(img_dir / n), cv2.cvtColor(np.round(im * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    t0 = time.perf_counter()
    Ks = scene.Ks  # [N,3,3]; COLMAP's pixel centres are at +0.5, as here
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(str(v) for v in (Ks[0, 0, 0], Ks[0, 1, 1], Ks[0, 0, 2], Ks[0, 1, 2]))
    extract = pycolmap.FeatureExtractionOptions()
    extract.num_threads = threads
    extract.use_gpu = False
    mode = pycolmap.CameraMode.SINGLE if scene.shared_K else pycolmap.CameraMode.PER_IMAGE
    pycolmap.extract_features(db, img_dir, camera_mode=mode, reader_options=reader, extraction_options=extract,
                              device=pycolmap.Device.cpu)
    if not scene.shared_K:  # each image its own PINHOLE camera with its own K
        d = pycolmap.Database.open(str(db))
        for img in d.read_all_images():
            K = Ks[names.index(img.name)]
            cam = d.read_camera(img.camera_id)
            cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
            cam.has_prior_focal_length = True
            d.update_camera(cam)
        d.close()
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = threads
    match.use_gpu = False
    pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.num_threads = threads
    opts.random_seed = 0
    models = pycolmap.incremental_mapping(db, img_dir, sparse, options=opts)
    secs = time.perf_counter() - t0
    c2w = np.full((len(scene), 4, 4), np.nan)
    if models:
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        for img in rec.images.values():
            if img.has_pose:
                M = np.eye(4)
                M[:3] = img.cam_from_world().matrix()
                c2w[names.index(img.name)] = np.linalg.inv(M)
    if workdir is None:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"c2w": c2w, "registered": int(np.isfinite(c2w[:, 0, 0]).sum()), "seconds": round(secs, 1)}


def errors(est_c2w: np.ndarray, gt_c2w: np.ndarray, frames=None) -> dict:
    """Sim(3)-aligned errors over the frames with a finite estimate (or ``frames``, a subset of those).

    -> rot_mean, rot_median (degrees), trans_rel (mean centre error / extent of *all* GT centres), n, align_sd (how
    firmly the centres fix the alignment's rotation, degrees: :func:`ctnerf_lite.alignment_rotation_sd_deg`),
    rel_rot_mean (every pair's relative rotation error, no alignment).
    """
    from ctnerf_lite.ctnerf import align_sim3, alignment_rotation_sd_deg, pose_errors, relative_rotation_errors_deg

    ok = np.isfinite(est_c2w.reshape(len(est_c2w), -1)).all(1)
    idx = np.flatnonzero(ok) if frames is None else np.array(sorted(set(frames) & set(np.flatnonzero(ok))), int)
    if len(idx) < 3:
        return {"rot_mean": None, "rot_median": None, "trans_rel": None, "n": int(len(idx)), "align_sd": None,
                "rel_rot_mean": None}
    sim = align_sim3(est_c2w[idx], gt_c2w[idx])
    e = pose_errors(est_c2w[idx], gt_c2w[idx], align=sim)
    C = gt_c2w[:, :3, 3]
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    return {"rot_mean": float(e["rot_deg"].mean()), "rot_median": float(np.median(e["rot_deg"])),
            "trans_rel": float(e["trans"].mean() / extent), "n": int(len(idx)),
            "align_sd": alignment_rotation_sd_deg(est_c2w[idx], gt_c2w[idx], sim),
            "rel_rot_mean": float(relative_rotation_errors_deg(est_c2w[idx], gt_c2w[idx]).mean())}


def main(argv=None) -> int:
    from data_tools import load_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--width", type=int)
    ap.add_argument("--downscale", type=float, default=1)
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--out", help="keep COLMAP's work folder here")
    a = ap.parse_args(argv)
    if not available():
        print("pycolmap is not installed: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    s = load_scene(a.data)
    if a.max_frames:
        s = s.subset(slice(0, a.max_frames))
    s = s.resized(width=a.width, downscale=None if a.width else a.downscale)
    r = run_colmap(s, a.out)
    out = {"frames": len(s), "registered": r["registered"], "seconds": r["seconds"]}
    if s.c2w is not None:
        out.update(errors(r["c2w"], s.c2w))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
