"""Writers: nerfstudio ``transforms.json`` (the interchange format), COLMAP text, TUM."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .scene import cv_to_gl, rotmat_to_qvec


def save_transforms(path, names, K, c2w, size, *, file_paths=None, depth_paths=None, extra=None) -> Path:
    """Write a nerfstudio ``transforms.json``.

    names [N] (image stems), K [3,3] (shared) or [N,3,3] (written per frame, as nerfstudio allows), c2w [N,4,4]
    in OpenCV axes (converted to OpenGL here), size (width, height).  ``file_paths`` default to
    ``images/<name>.png``.  The result opens in nerfstudio, instant-ngp and gsplat.
    """
    path = Path(path)
    c2w = np.asarray(c2w, np.float64)
    if len(c2w) != len(names):
        raise ValueError(f"{path}: {len(names)} names but {len(c2w)} poses")
    Ks = _per_frame(K, len(names)) if len(names) else np.zeros((0, 3, 3))
    shared = bool(len(Ks)) and bool(np.allclose(Ks, Ks[0], rtol=1e-12, atol=1e-12))
    file_paths = file_paths or [f"images/{n}.png" for n in names]
    w, h = size

    def intr(Kf):
        return {"fl_x": float(Kf[0, 0]), "fl_y": float(Kf[1, 1]), "cx": float(Kf[0, 2]), "cy": float(Kf[1, 2])}

    out = {"camera_model": "OPENCV", **(intr(Ks[0]) if shared else {}), "w": int(w), "h": int(h),
           "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": []}
    gl = cv_to_gl(c2w)
    for i, fp in enumerate(file_paths):
        fr = {"file_path": fp, **({} if shared else intr(Ks[i])),
              "transform_matrix": [[float(v) for v in row] for row in gl[i]]}
        if depth_paths is not None:
            fr["depth_file_path"] = depth_paths[i]
        out["frames"].append(fr)
    if extra:
        out.update(extra)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    return path


def _per_frame(K, n: int) -> np.ndarray:
    """K [3,3] or [n,3,3] -> [n,3,3]."""
    K = np.asarray(K, np.float64)
    Ks = np.repeat(K[None], n, 0) if K.shape == (3, 3) else K
    if Ks.shape != (n, 3, 3):
        raise ValueError(f"K must be [3,3] or [{n},3,3], got {K.shape}")
    return Ks


def save_colmap_text(folder, names, K, c2w, size, file_paths=None) -> Path:
    """Write a COLMAP text model (cameras.txt, images.txt, empty points3D.txt): one PINHOLE camera per distinct
    K (K [3,3] shared or [N,3,3] per frame)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    Ks = _per_frame(K, len(names))
    cams, cam_of = [], []
    for Kf in Ks:
        j = next((j for j, Kc in enumerate(cams) if np.allclose(Kc, Kf, rtol=1e-12, atol=1e-12)), None)
        if j is None:
            cams.append(Kf)
            j = len(cams) - 1
        cam_of.append(j + 1)
    (folder / "cameras.txt").write_text("# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n" + "".join(
        f"{j + 1} PINHOLE {int(w)} {int(h)} " + " ".join(repr(float(v)) for v in (Kc[0, 0], Kc[1, 1], Kc[0, 2],
                                                                                   Kc[1, 2])) + "\n"
        for j, Kc in enumerate(cams)))
    file_paths = file_paths or [f"{n}.png" for n in names]
    lines = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# (empty line of 2D points)"]
    for i, (P, fp) in enumerate(zip(np.asarray(c2w, np.float64), file_paths)):
        R = P[:3, :3].T
        t = -R @ P[:3, 3]
        q = rotmat_to_qvec(R)
        lines.append(f"{i + 1} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)} {cam_of[i]} "
                     f"{Path(fp).name}")
        lines.append("")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# POINT3D_ID X Y Z R G B ERROR TRACK[]\n")
    return folder


def save_tum(path, c2w, timestamps=None) -> Path:
    """Write a TUM trajectory: ``t tx ty tz qx qy qz qw`` per line (camera centres, c2w rotation)."""
    path = Path(path)
    c2w = np.asarray(c2w, np.float64)
    ts = np.arange(len(c2w), dtype=float) if timestamps is None else timestamps
    rows = []
    for t, P in zip(ts, c2w):
        w, x, y, z = rotmat_to_qvec(P[:3, :3])
        rows.append(" ".join(f"{v:.9f}" for v in (t, *P[:3, 3], x, y, z, w)))
    path.write_text("\n".join(rows) + "\n")
    return path
