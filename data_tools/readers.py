"""Readers: every supported folder layout -> :class:`Scene` (OpenCV axes, float images).

Detected from the folder, in this order:

==============================  ======================================================
``transforms.json``             nerfstudio / instant-ngp / Blender (one file)
``transforms_train.json`` ...   Blender NeRF-synthetic splits (``split=`` picks one)
``cams_meta.npy``               Free-Dataset (F2-NeRF): c2w 3x4 (NeRF axes), K, k1 k2 p1 p2, near, far
``poses_bounds.npy``            LLFF (with ``images`` or ``images_N``)
``*_par.txt``                   Middlebury multi-view (x = K [R|t] X)
``cameras.npz`` (+ ``image/``)   IDR / NeuS / VolSDF: ``world_mat_i`` = K [R|t], ``scale_mat_i``
``sparse/0``, ``sparse``        COLMAP model, text or binary (``cameras``, ``images``)
a folder of images              no poses; K from ``fov_deg=`` or the EXIF 35 mm focal length

Every reader returns per-frame intrinsics (``Scene.Ks``); frames may differ.
==============================  ======================================================
"""
from __future__ import annotations

import json
import math
import struct
import warnings
from pathlib import Path

import numpy as np

from .scene import Scene, SceneError, gl_to_cv, llff_to_cv, natural_key, qvec_to_rotmat, w2c_to_c2w

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".bmp", ".tif", ".tiff")


# ----------------------------------------------------------------------------- images


def read_image(path) -> np.ndarray:
    """One image -> float32 [H, W, 3] in [0, 1]; RGBA is composited on white."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: image file is missing")
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise SceneError(f"{path}: cannot be read as an image (corrupt or unsupported format)")
    scale = 65535.0 if im.dtype == np.uint16 else 255.0
    im = im.astype(np.float32) / scale
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    if im.shape[2] == 4:
        rgb, a = im[..., [2, 1, 0]], im[..., 3:4]
        return rgb * a + (1.0 - a)
    return np.ascontiguousarray(im[..., [2, 1, 0]])


def read_images(paths, K=None, dist=None) -> np.ndarray:
    """Read a list of images of one size -> float32 [N,H,W,3]; undistorts when ``dist`` is non-zero.

    K [3,3] or [N,3,3] and dist [4] or [N,4] (k1 k2 p1 p2): one camera or one per image.
    """
    import cv2

    if not paths:
        raise SceneError("no images to read")
    n = len(paths)
    Ks = None if K is None else np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    dists = None if dist is None else np.broadcast_to(np.asarray(dist, np.float64), (n, 4))
    out, first = None, None  # filled in place: one copy of the images in memory, never three
    for k, p in enumerate(paths):
        im = read_image(p)
        if first is None:
            first = (im.shape, p)
            out = np.empty((n, *im.shape), np.float32)  # [N,H,W,3]
        elif im.shape != first[0]:
            raise SceneError(f"{p}: image size {im.shape[1]}x{im.shape[0]} differs from "
                             f"{first[0][1]}x{first[0][0]} of {first[1]} (mixed image sizes)")
        if dists is not None and np.any(np.abs(dists[k]) > 0):
            Kcv = Ks[k].copy()
            Kcv[:2, 2] -= 0.5  # OpenCV's pixel centres are at integers; ours (and COLMAP's) at +0.5
            im = cv2.undistort(im, Kcv, np.ascontiguousarray(dists[k]), newCameraMatrix=Kcv)
        out[k] = im
    return out


def _resolve_image(root: Path, fp: str) -> Path | None:
    p = (root / fp)
    if p.is_file():
        return p
    if p.suffix.lower() not in (e.lower() for e in IMAGE_EXTS):
        for ext in (".png", ".jpg", ".jpeg", ".JPG", ".PNG"):
            if p.with_name(p.name + ext).is_file():
                return p.with_name(p.name + ext)
    return None


def _list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix in IMAGE_EXTS), key=lambda p: natural_key(p.name))


# ----------------------------------------------------------------------------- transforms.json


def _intrinsics_from_json(meta: dict, fr: dict, size, src: Path):
    """K [3,3] and distortion [4] from nerfstudio / instant-ngp / Blender keys (frame keys win)."""
    get = lambda k: fr.get(k, meta.get(k))  # noqa: E731
    w, h = size
    if get("fl_x") is not None:
        fx = float(get("fl_x"))
        fy = float(get("fl_y") if get("fl_y") is not None else fx)
        cx = float(get("cx") if get("cx") is not None else w / 2)
        cy = float(get("cy") if get("cy") is not None else h / 2)
    elif get("camera_angle_x") is not None:
        fx = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
        fy = 0.5 * h / math.tan(0.5 * float(get("camera_angle_y"))) if get("camera_angle_y") is not None else fx
        cx, cy = w / 2, h / 2
    else:
        raise SceneError(f"{src}: no intrinsics (needs fl_x/fl_y/cx/cy or camera_angle_x)")
    if get("w") is not None and int(get("w")) != w:  # intrinsics stated for another resolution
        s = w / float(get("w"))
        fx, fy, cx, cy = fx * s, fy * s, cx * s, cy * (h / float(get("h") or h))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.array([float(get(k) or 0.0) for k in ("k1", "k2", "p1", "p2")])
    return K, dist


def read_transforms_json(path: Path) -> Scene:
    """nerfstudio / instant-ngp / Blender ``transforms*.json`` -> Scene."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise SceneError(f"{path}: expected a JSON object with 'frames', got {type(meta).__name__}")
    frames = meta.get("frames")
    if not frames:
        raise SceneError(f"{path}: no 'frames' listed")
    if not isinstance(frames, list) or not all(isinstance(fr, dict) for fr in frames):
        raise SceneError(f"{path}: 'frames' must be a list of objects")
    root = path.parent
    found, missing = [], []
    for fr in frames:
        if "file_path" not in fr:
            raise SceneError(f"{path}: a frame has no 'file_path'")
        p = _resolve_image(root, fr["file_path"])
        if p is None:
            missing.append(str(fr["file_path"]))
        else:
            found.append((p, fr))
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        warnings.warn(f"{path}: {len(missing)} of {len(frames)} frames skipped (image file missing: "
                      f"{', '.join(missing[:3])}{more})", stacklevel=3)
    if not found:
        raise SceneError(f"{path}: none of the {len(frames)} listed image files exists")
    found.sort(key=lambda pf: natural_key(Path(pf[1]["file_path"]).name))
    first = read_image(found[0][0])
    size = (first.shape[1], first.shape[0])
    try:
        cams = [_intrinsics_from_json(meta, fr, size, path) for _, fr in found]
    except (TypeError, ValueError) as e:
        raise SceneError(f"{path}: intrinsics are not numbers ({e})") from None
    Ks, dists = np.stack([c[0] for c in cams]), np.stack([c[1] for c in cams])  # per frame
    images = read_images([p for p, _ in found], Ks, dists)
    c2w = None
    if all("transform_matrix" in fr for _, fr in found):
        c2w = gl_to_cv(np.array([fr["transform_matrix"] for _, fr in found], np.float64))
    depth = None
    if all("depth_file_path" in fr for _, fr in found):
        scale = float(meta.get("depth_unit_scale_factor", 1.0))
        depth = np.stack([_read_depth(root / fr["depth_file_path"], scale) for _, fr in found])
    return Scene(images, Ks, c2w, [p.stem for p, _ in found], [fr["file_path"] for _, fr in found], root, depth,
                 None, "nerfstudio" if "fl_x" in meta or "fl_x" in found[0][1] else "blender/instant-ngp",
                 {"source": str(path)})


def _read_depth(p: Path, scale: float) -> np.ndarray:
    import cv2

    if not p.is_file():
        raise SceneError(f"{p}: depth file is missing")
    if p.suffix == ".npy":
        return np.load(p).astype(np.float32)
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise SceneError(f"{p}: cannot be read as a depth image")
    return d.astype(np.float32) * scale


# ----------------------------------------------------------------------------- COLMAP

_COLMAP_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                  4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                  8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}


def _colmap_K(model: str, prm, src) -> tuple[np.ndarray, np.ndarray]:
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = prm[:3]
        fx = fy = f
        k = list(prm[3:5]) + [0.0] * (2 - len(prm[3:5]))
        dist = np.array([k[0], k[1], 0.0, 0.0])
    elif model in ("PINHOLE", "OPENCV"):
        fx, fy, cx, cy = prm[:4]
        dist = np.array(list(prm[4:8]) + [0.0] * (4 - len(prm[4:8])))
    else:
        raise SceneError(f"{src}: COLMAP camera model {model} is not supported (use PINHOLE/OPENCV/RADIAL)")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), dist


def read_colmap_cameras(folder: Path) -> dict:
    """cameras.bin or cameras.txt -> {camera_id: (model, width, height, params)}."""
    cams = {}
    if (folder / "cameras.bin").is_file():
        with open(folder / "cameras.bin", "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            for _ in range(n):
                cid, mid, w, h = struct.unpack("<iiQQ", f.read(24))
                name, npar = _COLMAP_MODELS[mid]
                cams[cid] = (name, w, h, struct.unpack(f"<{npar}d", f.read(8 * npar)))
    elif (folder / "cameras.txt").is_file():
        for line in (folder / "cameras.txt").read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                t = line.split()
                cams[int(t[0])] = (t[1], int(t[2]), int(t[3]), tuple(float(v) for v in t[4:]))
    else:
        raise SceneError(f"{folder}: no cameras.bin or cameras.txt")
    return cams


def read_colmap_images(folder: Path) -> list:
    """images.bin or images.txt -> [(name, qvec, tvec, camera_id)]."""
    out = []
    if (folder / "images.bin").is_file():
        with open(folder / "images.bin", "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            for _ in range(n):
                vals = struct.unpack("<i7di", f.read(64))
                name = b""
                while (c := f.read(1)) != b"\x00":
                    name += c
                (npts,) = struct.unpack("<Q", f.read(8))
                f.seek(24 * npts, 1)
                out.append((name.decode(), np.array(vals[1:5]), np.array(vals[5:8]), vals[8]))
    elif (folder / "images.txt").is_file():
        lines = [ln for ln in (folder / "images.txt").read_text().splitlines() if not ln.startswith("#")]
        for ln in lines[::2]:
            t = ln.split()
            if len(t) >= 10:
                out.append((t[9], np.array([float(v) for v in t[1:5]]), np.array([float(v) for v in t[5:8]]),
                            int(t[8])))
    else:
        raise SceneError(f"{folder}: no images.bin or images.txt (a COLMAP model needs both cameras and images)")
    return out


def read_colmap(model_dir: Path, images_dir: Path | None = None) -> Scene:
    """A COLMAP sparse model (text or binary) + its images folder -> Scene."""
    model_dir = Path(model_dir)
    cams = read_colmap_cameras(model_dir)
    ims = read_colmap_images(model_dir)
    if images_dir is None:
        root = model_dir.parent.parent if model_dir.parent.name == "sparse" else model_dir.parent
        images_dir = root / "images"
    ims.sort(key=lambda r: natural_key(r[0]))
    present = [r for r in ims if (images_dir / r[0]).is_file()]
    if len(present) < len(ims):
        warnings.warn(f"{model_dir}: {len(ims) - len(present)} of {len(ims)} images skipped (file missing in "
                      f"{images_dir})", stacklevel=3)
    if not present:
        raise SceneError(f"{images_dir}: none of the {len(ims)} images of the COLMAP model exists")
    missing = {r[3] for r in present} - set(cams)
    if missing:
        raise SceneError(f"{model_dir}: images refer to camera id(s) {sorted(missing)} that cameras.* lacks")
    cam_K = {cid: _colmap_K(m, prm, model_dir) for cid, (m, _w, _h, prm) in cams.items()}
    Ks = np.stack([cam_K[r[3]][0] for r in present])  # [N,3,3]: one camera per image, shared or not
    dists = np.stack([cam_K[r[3]][1] for r in present])
    images = read_images([images_dir / r[0] for r in present], Ks, dists)
    c2w = np.stack([w2c_to_c2w(qvec_to_rotmat(q), t) for _, q, t, _ in present])
    return Scene(images, Ks, c2w, [Path(r[0]).stem for r in present], [r[0] for r in present],
                 images_dir.parent, None, None, "colmap", {"source": str(model_dir)})


# ----------------------------------------------------------------------------- LLFF, Middlebury, Free


def read_llff(root: Path) -> Scene:
    """LLFF ``poses_bounds.npy`` + the first of images, images_2, images_4, images_8 that exists."""
    pb = np.load(root / "poses_bounds.npy")
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise SceneError(f"{root / 'poses_bounds.npy'}: expected N x 17, got {pb.shape}")
    folders = [root / "images"] + sorted(root.glob("images_*"), key=lambda p: natural_key(p.name))
    folder = next((f for f in folders if f.is_dir() and _list_images(f)), None)
    if folder is None:
        raise SceneError(f"{root}: poses_bounds.npy but no images/ or images_N/ folder")
    files = _list_images(folder)
    if len(files) != len(pb):
        raise SceneError(f"{folder}: {len(files)} images but poses_bounds.npy has {len(pb)} poses")
    poses = pb[:, :15].reshape(-1, 3, 5)
    H, W, f = poses[0, :, 4]
    images = read_images(files)
    h, w = images.shape[1:3]
    s = w / W
    K = np.array([[f * s, 0, w / 2], [0, f * (h / H), h / 2], [0, 0, 1.0]])
    bds = pb[:, 15:17]
    return Scene(images, K, llff_to_cv(poses[:, :, :4]), [p.stem for p in files],
                 [str(p.relative_to(root)) for p in files], root, None,
                 (float(bds.min()), float(bds.max())), "llff", {"source": str(root / "poses_bounds.npy")})


def read_middlebury(par: Path) -> Scene:
    """Middlebury ``*_par.txt``: ``name k11..k33 r11..r33 t1 t2 t3`` per line (x = K [R|t] X).

    Keeps the listed images that exist, in natural order.  K is taken as given.
    """
    root = par.parent
    rows = []
    for ln in par.read_text().splitlines()[1:]:
        t = ln.split()
        if len(t) == 22 and (root / t[0]).is_file():
            rows.append(t)
    if not rows:
        raise SceneError(f"{par}: none of the listed images exists in {root}")
    rows.sort(key=lambda t: natural_key(t[0]))
    vals = np.array([[float(v) for v in t[1:]] for t in rows])
    Ks, Rs, ts = vals[:, :9].reshape(-1, 3, 3), vals[:, 9:18].reshape(-1, 3, 3), vals[:, 18:21]
    images = read_images([root / t[0] for t in rows])
    c2w = np.stack([w2c_to_c2w(R, t) for R, t in zip(Rs, ts)])
    return Scene(images, Ks, c2w, [Path(t[0]).stem for t in rows], [t[0] for t in rows], root,
                 None, None, "middlebury", {"source": str(par)})


def read_free(root: Path) -> Scene:
    """Free-Dataset (F2-NeRF) ``cams_meta.npy`` (N x 27) + ``images/``."""
    meta = np.load(root / "cams_meta.npy")
    if meta.ndim != 2 or meta.shape[1] != 27:
        raise SceneError(f"{root / 'cams_meta.npy'}: expected N x 27, got {meta.shape}")
    files = _list_images(root / "images") if (root / "images").is_dir() else []
    if len(files) != len(meta):
        raise SceneError(f"{root / 'images'}: {len(files)} images but cams_meta.npy has {len(meta)} cameras")
    c2w_gl = np.tile(np.eye(4), (len(meta), 1, 1))
    c2w_gl[:, :3, :4] = meta[:, :12].reshape(-1, 3, 4)
    Ks, dist = meta[:, 12:21].reshape(-1, 3, 3), meta[:, 21:25]
    images = read_images(files, Ks, dist)
    bds = meta[:, 25:27]
    return Scene(images, Ks, gl_to_cv(c2w_gl), [p.stem for p in files],
                 [str(p.relative_to(root)) for p in files], root, None, (float(bds.min()), float(bds.max())),
                 "free", {"source": str(root / "cams_meta.npy")})


def decompose_projection(P: np.ndarray):
    """A 3x4 (or 4x4) projection x ~ K [R|t] X -> (K [3,3] with K[2,2] = 1 and a positive diagonal, c2w [4,4]).

    P is defined up to scale, sign included: a negative scale is removed first (det of its left 3x3 must be > 0
    for a camera in front), then OpenCV's RQ decomposition gives K and R, and the signs of K's columns are moved
    into R.  The centre is the null vector of P: C = -M^-1 p4.
    """
    import cv2

    P = np.asarray(P, np.float64)[:3, :4]
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-300 or not np.isfinite(P).all():
        raise ValueError("degenerate projection matrix")
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    K, R = cv2.decomposeProjectionMatrix(P)[:2]
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R  # K D D R = K R, with K's diagonal now positive
    K = K / K[2, 2]
    C = -np.linalg.solve(M, P[:, 3])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, C
    return K, c2w


def read_idr(root: Path) -> Scene:
    """IDR / NeuS / VolSDF: ``cameras.npz`` (or ``cameras_sphere.npz``) + ``image/`` (or ``images/``).

    ``world_mat_i`` = K [R|t] (world -> pixels) per view i, decomposed into a per-frame K and an OpenCV c2w in
    the dataset's world units.  These datasets cast rays through integer pixel coordinates (pixel centres at
    0, 1, ...), so the principal point moves by +0.5 into this package's convention.  ``scale_mat_i`` (unit
    sphere around the object -> world) is kept in ``meta['bounding_sphere']`` as (centre [3], radius): it comes
    from ground truth, so it is for reports only, never for training.
    """
    cam_file = next((root / n for n in ("cameras.npz", "cameras_sphere.npz") if (root / n).is_file()), None)
    if cam_file is None:
        raise SceneError(f"{root}: no cameras.npz or cameras_sphere.npz")
    try:
        cams = dict(np.load(cam_file))
    except Exception as e:  # a truncated or foreign file
        raise SceneError(f"{cam_file}: cannot be read as an npz archive ({e})") from None
    ids = sorted(int(k[len("world_mat_"):]) for k in cams if k.startswith("world_mat_") and "inv" not in k)
    if not ids:
        raise SceneError(f"{cam_file}: no world_mat_i entries")
    folder = next((root / n for n in ("image", "images") if (root / n).is_dir()), None)
    if folder is None:
        raise SceneError(f"{root}: no image/ or images/ folder beside {cam_file.name}")
    files = _list_images(folder)
    if len(files) != len(ids):
        raise SceneError(f"{folder}: {len(files)} images but {cam_file.name} has {len(ids)} world_mat entries")
    Ks, c2ws = [], []
    for i in ids:
        try:
            K, c2w = decompose_projection(cams[f"world_mat_{i}"])
        except ValueError as e:
            raise SceneError(f"{cam_file}: world_mat_{i}: {e}") from None
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        Ks.append(K)
        c2ws.append(c2w)
    meta = {"source": str(cam_file)}
    if f"scale_mat_{ids[0]}" in cams:
        S = np.asarray(cams[f"scale_mat_{ids[0]}"], np.float64)
        meta["bounding_sphere"] = (S[:3, 3].tolist(), float(S[0, 0]))
    images = read_images(files)
    return Scene(images, np.stack(Ks), np.stack(c2ws), [p.stem for p in files],
                 [str(p.relative_to(root)) for p in files], root, None, None, "idr", meta)


EXIF_IFD, EXIF_FOCAL_35MM = 0x8769, 0xA405  # the Exif sub-IFD and its FocalLengthIn35mmFilm tag (mm)


def exif_focal_35mm(path) -> float | None:
    """An image's 35 mm-equivalent focal length in mm from its EXIF (phones and most cameras write it), or None
    where the file has none (PNG, frames cut from a video)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            v = im.getexif().get_ifd(EXIF_IFD).get(EXIF_FOCAL_35MM)
    except (OSError, ValueError, SyntaxError):
        return None
    return float(v) if v else None


def read_image_folder(folder: Path, fov_deg: float | None) -> Scene:
    """A plain folder of images (no poses).  K from ``fov_deg`` (horizontal field of view) or, without it, from
    the images' EXIF 35 mm-equivalent focal length (the 36 mm side of that frame is the image's long side, as
    COLMAP and nerfstudio read it), which every image must then carry, with one value."""
    files = _list_images(folder)
    images = read_images(files)
    h, w = images.shape[1:3]
    source = "fov_deg"
    if fov_deg is None:
        f35 = {p.name: exif_focal_35mm(p) for p in files}
        values = set(f35.values())
        if None in values:
            raise SceneError(f"{folder}: a plain image folder has no intrinsics and "
                             f"{next(n for n, v in f35.items() if v is None)} has no EXIF 35 mm focal length; give "
                             f"the horizontal field of view (--fov-deg on the command line, fov_deg= in Python)")
        if len(values) > 1:
            mm = ", ".join(f"{v:g}" for v in sorted(values))
            raise SceneError(f"{folder}: the images' EXIF 35 mm focal lengths differ ({mm} mm: a zoom changed); one "
                             f"camera is assumed, give --fov-deg (fov_deg= in Python) to override")
        f = values.pop() / 36.0 * max(w, h)
        fov_deg, source = math.degrees(2 * math.atan(0.5 * w / f)), "exif_focal_35mm"
    f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return Scene(images, K, None, [p.stem for p in files], [p.name for p in files], folder, None, None,
                 "images", {"fov_deg": fov_deg, "intrinsics_from": source})


# ----------------------------------------------------------------------------- entry point


def detect_format(path) -> str:
    """Name of the layout found in ``path`` (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise SceneError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix == ".json":
            return "transforms"
        if path.name.endswith("_par.txt"):
            return "middlebury"
        from .video import is_video

        if is_video(path):
            raise SceneError(f"{path}: a video; cut it into frames first (ctnerf-lite frames {path} FOLDER, or "
                             f"data_tools.video.extract_frames), then run on FOLDER")
        raise SceneError(f"{path}: not a scene folder or a known file")
    if (path / "transforms.json").is_file():
        return "transforms"
    if any((path / f"transforms_{s}.json").is_file() for s in ("train", "val", "test")):
        return "blender"
    if (path / "cams_meta.npy").is_file():
        return "free"
    if (path / "cameras.npz").is_file() or (path / "cameras_sphere.npz").is_file():
        return "idr"
    if (path / "poses_bounds.npy").is_file():
        return "llff"
    if list(path.glob("*_par.txt")):
        return "middlebury"
    for d in (path / "sparse" / "0", path / "sparse", path):
        if any((d / f"images.{e}").is_file() for e in ("bin", "txt")):
            return "colmap"
    if (path / "images").is_dir() or _list_images(path):
        return "images"
    raise SceneError(f"{path}: no known scene layout (transforms.json, poses_bounds.npy, cams_meta.npy, cameras.npz, "
                     f"*_par.txt, COLMAP sparse/ or images)")


def load_scene(path, *, downscale: float | None = 1, width: int | None = None, split: str = "train",
               fov_deg: float | None = None) -> Scene:
    """Read any supported folder -> :class:`Scene` (OpenCV c2w, float32 images in [0,1]).

    ``downscale`` divides the resolution, or ``width`` sets it (K adjusted exactly);
    ``split`` picks a Blender split; ``fov_deg`` gives K for a plain image folder.
    """
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "transforms":
        scene = read_transforms_json(path if path.is_file() else path / "transforms.json")
    elif fmt == "blender":
        f = path / f"transforms_{split}.json"
        if not f.is_file():
            raise SceneError(f"{f}: split '{split}' not found")
        scene = read_transforms_json(f)
        scene.format = "blender"
    elif fmt == "free":
        scene = read_free(path)
    elif fmt == "llff":
        scene = read_llff(path)
    elif fmt == "idr":
        scene = read_idr(path)
    elif fmt == "middlebury":
        scene = read_middlebury(path if path.is_file() else sorted(path.glob("*_par.txt"))[0])
    elif fmt == "colmap":
        d = next(d for d in (path / "sparse" / "0", path / "sparse", path)
                 if any((d / f"images.{e}").is_file() for e in ("bin", "txt")))
        scene = read_colmap(d)
    else:
        scene = read_image_folder(path / "images" if (path / "images").is_dir() else path, fov_deg)
    from .video import frames_record

    video = frames_record(scene)  # frames cut from a video by `ctnerf-lite frames`: which source frame each is
    if video is not None:
        scene.meta["video"] = video
    return scene.resized(width=width, downscale=None if width is not None else downscale)
