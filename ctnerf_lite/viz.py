"""Figures: contact sheets, camera frustums (pyvista offscreen, or matplotlib), renders, errors."""
from __future__ import annotations

import os

import numpy as np


def contact_sheet(images: np.ndarray, cols: int = 6, labels=None, path=None) -> np.ndarray:
    """Tile images [N,H,W,3] (float in [0,1]) into one uint8 image; written to ``path`` as PNG when given."""
    import cv2

    n, h, w = images.shape[:3]
    rows = -(-n // cols)
    sheet = np.ones((rows * h, cols * w, 3), np.float32)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
    u8 = np.round(np.clip(sheet, 0, 1) * 255).astype(np.uint8)
    if labels is not None:
        for i, lab in enumerate(labels):
            r, c = divmod(i, cols)
            cv2.putText(u8, str(lab), (c * w + 3, r * h + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                        cv2.LINE_AA)
    if path is not None:
        cv2.imwrite(str(path), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR))
    return u8


def frustum_lines(c2w: np.ndarray, K: np.ndarray, size, scale: float = 0.3) -> np.ndarray:
    """Line segments of camera frustums.  c2w [N,4,4] -> [N, 8, 2, 3] (4 edges to the corners, 4 around)."""
    w, h = size
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float) @ np.linalg.inv(K).T * scale  # [4,3]
    segs = []
    for P in np.asarray(c2w):
        cw = corners @ P[:3, :3].T + P[:3, 3]
        c = P[:3, 3]
        segs.append([[c, cw[k]] for k in range(4)] + [[cw[k], cw[(k + 1) % 4]] for k in range(4)])
    return np.array(segs)


def _auto_scale(c2w_sets) -> float:
    C = np.concatenate([np.asarray(c)[:, :3, 3] for c in c2w_sets])
    ext = np.linalg.norm(C.max(0) - C.min(0))
    return 0.08 * ext if ext > 0 else 0.3


def plot_cameras_matplotlib(cams: dict, K, size, scale=None, ax=None, title=None):
    """Frustums with matplotlib 3D.  cams: {label: (c2w [N,4,4], colour)} -> the Axes."""
    import matplotlib.pyplot as plt

    if ax is None:
        ax = plt.figure(figsize=(5, 5)).add_subplot(projection="3d")
    scale = scale or _auto_scale([c for c, _ in cams.values()])
    for label, (c2w, colour) in cams.items():
        segs = frustum_lines(c2w, K, size, scale)
        for k, s in enumerate(segs.reshape(-1, 2, 3)):
            ax.plot(*s.T, color=colour, lw=0.8, label=label if k == 0 else None)
        C = np.asarray(c2w)[:, :3, 3]
        ax.plot(*C.T, color=colour, lw=1.5, alpha=0.6)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    try:
        ax.set_box_aspect((1, 1, 1))
    except Exception:  # pragma: no cover - old matplotlib
        pass
    if title:
        ax.set_title(title)
    return ax


def plot_cameras_pyvista(cams: dict, K, size, scale=None, window=(600, 500), path=None) -> np.ndarray:
    """Frustums rendered offscreen with pyvista (EGL works headless).  -> screenshot uint8 [h,w,3]."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    scale = scale or _auto_scale([c for c, _ in cams.values()])
    pl = pv.Plotter(off_screen=True, window_size=window)
    pl.set_background("white")
    for label, (c2w, colour) in cams.items():
        segs = frustum_lines(c2w, K, size, scale).reshape(-1, 2, 3)
        pts = segs.reshape(-1, 3)
        lines = np.hstack([[2, 2 * i, 2 * i + 1] for i in range(len(segs))])
        pl.add_mesh(pv.PolyData(pts, lines=lines), color=colour, line_width=2, label=label)
        C = np.asarray(c2w)[:, :3, 3]
        pl.add_mesh(pv.lines_from_points(C), color=colour, line_width=3, opacity=0.5)
    pl.add_legend(bcolor="white", size=(0.25, 0.12))
    pl.add_axes()
    pl.camera_position = "iso"
    img = pl.screenshot(str(path) if path else None, return_img=True)
    pl.close()
    return img


def plot_cameras(cams: dict, K, size, backend: str = "auto", **kw):
    """Frustum plot with pyvista offscreen, falling back to matplotlib (with a printed note) when VTK can't render."""
    if backend in ("auto", "pyvista"):
        try:
            return plot_cameras_pyvista(cams, K, size, **kw)
        except Exception as e:  # no OpenGL here
            if backend == "pyvista":
                raise
            print(f"pyvista could not render offscreen ({type(e).__name__}: {e}); using matplotlib")
    kw.pop("window", None)
    kw.pop("path", None)
    return plot_cameras_matplotlib(cams, K, size, **kw)


def show_image(img, ax=None, title=None):
    """imshow without axes."""
    import matplotlib.pyplot as plt

    ax = ax or plt.gca()
    ax.imshow(np.asarray(img))
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def draw_matches(img1, img2, q, p, conf=None, n: int = 80, seed: int = 0, ax=None):
    """Side-by-side images with n random matches drawn as lines (colour = confidence)."""
    import matplotlib.pyplot as plt

    a, b = np.asarray(img1), np.asarray(img2)
    ax = ax or plt.gca()
    ax.imshow(np.concatenate([a, b], 1))
    idx = np.random.default_rng(seed).choice(len(q), min(n, len(q)), replace=False) if len(q) else []
    cmap = plt.get_cmap("viridis")
    w = a.shape[1]
    for i in idx:
        c = cmap(float(conf[i])) if conf is not None else "yellow"
        ax.plot([q[i, 0] - 0.5, p[i, 0] - 0.5 + w], [q[i, 1] - 0.5, p[i, 1] - 0.5], color=c, lw=0.7)
    ax.set_axis_off()
    return ax
