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


# ------------------------------------------------------------------------------------------ evaluation figures


def plot_aligned_cameras(est_aligned: np.ndarray, gt: np.ndarray, K, size, path=None, title=None, ax=None):
    """Estimated (after alignment, orange) vs ground-truth (blue) frustums with a red line from each true centre to
    its estimate (the paper's Fig. 1, bottom).  est_aligned, gt [N,4,4]; NaN rows skipped; ``ax``: a 3D Axes to
    draw into (default: a new figure).  -> the Figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    ok = np.isfinite(est_aligned.reshape(len(est_aligned), -1)).all(1)
    if ax is None:
        fig = plt.figure(figsize=(6, 5.5))
        ax = fig.add_subplot(projection="3d")
    fig = ax.figure
    plot_cameras_matplotlib({"ground truth": (gt[ok], "tab:blue"), "estimated (aligned)": (est_aligned[ok],
                                                                                          "tab:orange")},
                            K, size, ax=ax, title=title)
    for a, b in zip(gt[ok, :3, 3], est_aligned[ok, :3, 3]):
        ax.plot(*np.stack([a, b]).T, color="red", lw=1.2)
    if path:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    return fig


def plot_per_frame_errors(per_frame: list, path=None, title=None):
    """Rotation (degrees) and camera-centre error per frame (``eval``'s per_frame records).  -> the Figure."""
    import matplotlib.pyplot as plt

    names = [r["name"] for r in per_frame]
    rot = [np.nan if r["rot_err_deg"] is None else r["rot_err_deg"] for r in per_frame]
    tr = [np.nan if r["trans_err"] is None else r["trans_err"] for r in per_frame]
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4), sharex=True)
    a.bar(range(len(rot)), rot, color="tab:orange")
    a.set_ylabel("rotation err. (°)")
    b.bar(range(len(tr)), tr, color="tab:blue")
    b.set_ylabel("centre err. (GT units)")
    b.set_xticks(range(len(names)), names if len(names) <= 16 else [n if k % 4 == 0 else "" for k, n in
                                                                   enumerate(names)], rotation=60, fontsize=7)
    if title:
        a.set_title(title)
    fig.tight_layout()
    if path:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    return fig


def save_gif(frames: np.ndarray, path, fps: int = 8):
    """Frames [M,H,W,3] in [0,1] -> an animated GIF (Pillow), looping."""
    from PIL import Image

    ims = [Image.fromarray(np.round(np.clip(f, 0, 1) * 255).astype(np.uint8)) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
    return path


def eval_figures(out, scene, report: dict, state: dict | None, n_between: int = 3) -> list:
    """The evaluation's pictures in OUT/figures: cameras.png (aligned frustums with error lines), errors.png (per
    frame), renders.png (input | rendered | rendered depth for a few frames), path_strip.png and path.gif (the
    interpolated-path check).  -> the paths written."""
    from pathlib import Path

    import torch

    from .evaluation import interpolate_path, pose_report, read_estimate, render_path, restore

    out = Path(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    written = []
    est, meta = read_estimate(out, scene.names)
    ok = np.flatnonzero(np.isfinite(est.reshape(len(est), -1)).all(1))
    K = scene.Ks[0]
    if scene.c2w is not None and len(ok) >= 3:
        sim = pose_report(est, scene.c2w, scene.names, report.get("align") or "sim3", meta.get("train"))["sim3"]
        al = np.full_like(est, np.nan)
        al[ok] = sim.apply_c2w(est[ok])
        rot = report.get("rot_err_deg_mean")
        title = f"{len(ok)}/{len(est)} frames, mean rotation error {rot:.2f}°" if rot is not None else None
        plot_aligned_cameras(al, scene.c2w, K, scene.size, fig_dir / "cameras.png", title)
        plot_per_frame_errors(report["per_frame"], fig_dir / "errors.png")
        written += [fig_dir / "cameras.png", fig_dir / "errors.png"]
    if state is None:
        return written
    import matplotlib.pyplot as plt

    opt = restore(state, scene.images, scene.Ks)
    pick = [int(ok[int(round(k))]) for k in np.linspace(0, len(ok) - 1, min(4, len(ok)))]
    fig, axes = plt.subplots(len(pick), 3, figsize=(7.5, 2.0 * len(pick)), squeeze=False)
    W, H = scene.size
    from .ctnerf import render_image

    for row, i in zip(axes, pick):
        with torch.no_grad():
            r = render_image(opt.field, torch.as_tensor(est[i], dtype=torch.float32), opt.Ks[i], W, H, opt.box,
                             opt.near, opt.far, opt.cfg.n_samples, None, white_bg=opt.cfg.white_bg)
        show_image(scene.images[i], row[0], f"input {scene.names[i]}")
        show_image(r["rgb"].clamp(0, 1).numpy(), row[1], "rendered")
        row[2].imshow(r["depth"].numpy(), cmap="magma")
        row[2].set_axis_off()
        row[2].set_title("rendered depth", fontsize=9)
    fig.tight_layout()
    fig.savefig(fig_dir / "renders.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    written.append(fig_dir / "renders.png")
    train = [i for i in ok if i in set(meta.get("train", ok))]
    path, t = interpolate_path(est[train], n_between)
    views = render_path(opt, path, K, scene.size)
    mid = [k for k in range(len(t)) if t[k] != round(t[k])]  # the views between frames
    strip = [views[k] for k in mid[:: max(1, len(mid) // 8)][:8]]
    contact_sheet(np.stack(strip), cols=len(strip), labels=[f"t={t[k]:.2f}" for k in mid[:: max(1, len(mid) // 8)][:8]],
                  path=fig_dir / "path_strip.png")
    save_gif(views, fig_dir / "path.gif")
    written += [fig_dir / "path_strip.png", fig_dir / "path.gif"]
    plt.close("all")
    return written
