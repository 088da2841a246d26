"""The one scene structure every reader returns, and the axis conventions in one place.

Inside ctnerf-lite a camera pose is a camera-to-world 4x4 ``c2w`` in **OpenCV camera axes**
(x right, y down, z forward); pixel centres are at +0.5; intrinsics are a pinhole ``K`` per frame (``Scene.Ks``).
The conversions from the other conventions live here and nowhere else.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# ----------------------------------------------------------------------------- conventions

#: OpenGL / Blender / nerfstudio camera axes (x right, y up, z back) -> OpenCV axes: flip y and z.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def gl_to_cv(c2w_gl: np.ndarray) -> np.ndarray:
    """c2w [...,4,4] with OpenGL camera axes -> c2w with OpenCV camera axes."""
    return np.asarray(c2w_gl, np.float64) @ GL_TO_CV


def cv_to_gl(c2w_cv: np.ndarray) -> np.ndarray:
    """c2w [...,4,4] with OpenCV camera axes -> OpenGL camera axes (its own inverse)."""
    return np.asarray(c2w_cv, np.float64) @ GL_TO_CV


def llff_to_cv(poses_3x4: np.ndarray) -> np.ndarray:
    """LLFF c2w [N,3,4] with camera axes [down, right, back] -> c2w [N,4,4] OpenCV axes."""
    R = poses_3x4[:, :, :3]
    out = np.tile(np.eye(4), (len(poses_3x4), 1, 1))
    out[:, :3, 0] = R[:, :, 1]   # right
    out[:, :3, 1] = R[:, :, 0]   # down
    out[:, :3, 2] = -R[:, :, 2]  # forward = -back
    out[:, :3, 3] = poses_3x4[:, :, 3]
    return out


def w2c_to_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World-to-camera (x_cam = R x_world + t; COLMAP, Middlebury, OpenCV) -> c2w [4,4]."""
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return c2w


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation [3,3] -> unit quaternion (w, x, y, z), w >= 0 (COLMAP's and TUM's convention), by kornia."""
    import torch
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    q = rotation_matrix_to_quaternion(torch.as_tensor(np.asarray(R, np.float64))).numpy()
    return -q if q[0] < 0 else q


def qvec_to_rotmat(q) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised first -> rotation [3,3], by kornia."""
    import torch
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q = np.asarray(q, np.float64)
    return quaternion_to_rotation_matrix(torch.as_tensor(q / np.linalg.norm(q))).numpy()


def natural_key(s: str):
    """Sort key so that 'img2' < 'img10'."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", s)]


# ----------------------------------------------------------------------------- the scene


class SceneError(ValueError):
    """Bad input data: the message names the file and the problem."""


@dataclass
class Scene:
    """An ordered image sequence with a pinhole camera per frame and, when the folder has them, poses.

    ``Ks`` is always [N,3,3] (a [3,3] given to the constructor is shared by every frame); ``K`` is the one
    [3,3] matrix when every frame shares it, else None.
    """

    images: np.ndarray  #: float32 [N, H, W, 3] in [0, 1]
    Ks: np.ndarray  #: float64 [N, 3, 3] pinhole intrinsics per frame (pixel centres at +0.5)
    c2w: np.ndarray | None  #: float64 [N, 4, 4] camera-to-world, OpenCV axes; None without poses
    names: list[str]  #: image file stems in sequence order (natural sort)
    file_paths: list[str]  #: each image's path as written in the input (relative to ``root``)
    root: Path | None = None  #: folder the scene was read from
    depth: np.ndarray | None = None  #: float32 [N, H, W] z-depth along the optical axis, or None
    bounds: tuple[float, float] | None = None  #: (near, far) z range when the data states one
    format: str = "memory"  #: which reader produced it
    meta: dict = field(default_factory=dict)  #: anything else the reader found

    def __post_init__(self):
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise SceneError(f"images must be [N,H,W,3], got {self.images.shape}")
        Ks = np.asarray(self.Ks, np.float64)
        self.Ks = np.repeat(Ks[None], n, 0) if Ks.shape == (3, 3) else Ks.copy()
        if self.Ks.shape != (n, 3, 3):
            raise SceneError(f"intrinsics must be [3,3] or [{n},3,3], got {Ks.shape}")
        f = self.Ks[:, [0, 1], [0, 1]]
        if not (np.isfinite(self.Ks).all() and (f > 0).all()):
            bad = int(np.flatnonzero(~(np.isfinite(self.Ks).all((1, 2)) & (f > 0).all(1)))[0])
            name = self.names[bad] if bad < len(self.names) else bad
            raise SceneError(f"{self.meta.get('source', 'scene')}: frame {name} has invalid intrinsics (focal "
                             f"lengths must be finite and > 0): {self.Ks[bad].tolist()}")
        if len(self.names) != n or len(self.file_paths) != n:
            raise SceneError("names / file_paths do not match the number of images")
        if self.c2w is not None and self.c2w.shape != (n, 4, 4):
            raise SceneError(f"c2w must be [{n},4,4], got {self.c2w.shape}")
        if self.depth is not None and self.depth.shape != self.images.shape[:3]:
            raise SceneError(f"depth must be {self.images.shape[:3]}, got {self.depth.shape}")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def K(self) -> np.ndarray | None:
        """The shared [3,3] intrinsics when every frame has the same, else None (use ``Ks``)."""
        return self.Ks[0] if np.allclose(self.Ks, self.Ks[0], rtol=1e-9, atol=1e-9) else None

    @property
    def shared_K(self) -> bool:
        """True when every frame has the same intrinsics."""
        return self.K is not None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    def subset(self, idx) -> "Scene":
        """A new Scene with the frames ``idx`` (a slice or a list of indices)."""
        idx = list(range(len(self)))[idx] if isinstance(idx, slice) else list(idx)
        return Scene(self.images[idx], self.Ks[idx], None if self.c2w is None else self.c2w[idx],
                     [self.names[i] for i in idx], [self.file_paths[i] for i in idx], self.root,
                     None if self.depth is None else self.depth[idx], self.bounds, self.format, dict(self.meta))

    def resized(self, width: int | None = None, downscale: float | None = None) -> "Scene":
        """Resize every image (INTER_AREA) and adjust K exactly; depth is area-averaged."""
        import cv2

        W, H = self.size
        if downscale is not None and width is not None:
            raise SceneError("give either width or downscale, not both")
        if width is None and (downscale is None or downscale == 1):
            return self
        if width is not None and int(width) < 8:
            raise SceneError(f"width must be at least 8 pixels, got {width}")
        if downscale is not None and not downscale > 0:
            raise SceneError(f"downscale must be > 0, got {downscale}")
        w = int(width) if width is not None else int(round(W / downscale))
        h = int(round(H * w / W))
        sx, sy = w / W, h / H
        imgs = np.empty((len(self), h, w, 3), np.float32)  # [N,h,w,3], filled in place (no per-image list)
        for k, im in enumerate(self.images):
            imgs[k] = cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)
        dep = None
        if self.depth is not None:
            dep = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_AREA) for d in self.depth])
        Ks = self.Ks.copy()
        Ks[:, 0] *= sx  # continuous (+0.5) pixel coordinates scale exactly
        Ks[:, 1] *= sy
        return Scene(imgs, Ks, self.c2w, self.names, self.file_paths, self.root, dep,
                     self.bounds, self.format, dict(self.meta))

    def describe(self) -> str:
        """A few lines for humans (used by ``ctnerf-lite info``)."""
        W, H = self.size
        K = self.Ks[0]
        kline = f"fx={K[0, 0]:.3f} fy={K[1, 1]:.3f} cx={K[0, 2]:.3f} cy={K[1, 2]:.3f}"
        if not self.shared_K:
            f = self.Ks[:, 0, 0]
            kline = f"per frame ({len(self)}); fx {f.min():.3f} .. {f.max():.3f}; frame 0: " + kline
        if self.meta.get("intrinsics_from") == "exif_focal_35mm":
            kline += f" (from the EXIF 35 mm focal length: {self.meta['fov_deg']:.1f} deg horizontal field of view)"
        lines = [f"format   : {self.format}", f"frames   : {len(self)}", f"size     : {W}x{H}",
                 f"K        : {kline}",
                 f"poses    : {'yes (OpenCV c2w)' if self.c2w is not None else 'no'}",
                 f"depth    : {'yes' if self.depth is not None else 'no'}"]
        if self.bounds is not None:
            lines.append(f"bounds   : near={self.bounds[0]:.3f} far={self.bounds[1]:.3f}")
        if self.meta.get("video"):
            v = self.meta["video"]
            lines.append(f"video    : cut from {v['video']}, one frame of every {v['every']} (frames.json)")
        if self.c2w is not None:
            C = self.c2w[:, :3, 3]
            lines.append(f"extent   : {np.linalg.norm(C.max(0) - C.min(0)):.3f} (camera-centre bbox diagonal)")
        return "\n".join(lines)
